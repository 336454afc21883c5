"""The error of every volume file reader: one base that the loaders (:mod:`.formats`,
:mod:`.dicom`), their registry (:mod:`.volumes`) and the mesh reader (:mod:`.meshes`)
share without importing each other."""

from __future__ import annotations


class VolumeFileError(ValueError):
    """A volume file is missing, unreadable, truncated or not supported."""
