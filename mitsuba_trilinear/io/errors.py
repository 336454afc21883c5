"""The error of every volume file reader: one base that the loaders (:mod:`.formats`,
:mod:`.dicom`), their registry (:mod:`.volumes`) and the mesh reader (:mod:`.meshes`)
share without importing each other."""

from __future__ import annotations


class VolumeFileError(ValueError):
    """A volume file is missing, unreadable, truncated or not supported. The message is one
    line (the readers' own multi-line messages are joined), naming the file first."""

    def __init__(self, message: str = "") -> None:
        super().__init__(" ".join(str(message).split()))
