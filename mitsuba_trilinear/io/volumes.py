"""The registry of volume file loaders, chosen by file-name suffix, and :func:`load`.

Each loader takes a path (and loader options) and returns a
:class:`~mitsuba_trilinear.volume.Volume`; the built-in ones live in
:mod:`.formats` and :mod:`.dicom`. New formats register with
:func:`register_loader`; every error is a :class:`VolumeFileError` naming the file.

=========  ==========================================================
suffix     format
=========  ==========================================================
``.npy``   NumPy array ``[z, y, x]`` (pickles are never loaded)
``.npz``   NumPy archive: its only array, or the one named ``key``
``.raw``   headerless samples: ``dims=(nx, ny, nz)`` and ``dtype``
           required, ``byte_order`` (``"little"``/``"big"``) and
           ``header_bytes`` to skip optional; x varies fastest
``.vol``   Mitsuba's binary grid volume (version 3, float32, 1 channel)
``.nii``,  NIfTI-1/2 through nibabel (extra ``nifti``): the affine gives
``.nii.gz`` spacing and placement, ``scl_slope``/``scl_inter`` are applied,
           4-D files need ``volume=`` (an index; :mod:`.series` reads
           them as time series)
folder,    DICOM through pydicom (extra ``dicom``): a folder holding one
``.dcm``   series of slices, or one multi-frame file; rescaled (Hounsfield
           units for CT), placed by position, orientation and spacing
=========  ==========================================================

Every loader without a placement of its own takes ``spacing`` and ``offset``;
given, they count as the volume's placement (``Volume.placed``), which a scene
shape then uses.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from ..cache import SharedCache, file_identity
from ..volume import Volume
from .dicom import load_dicom
from .errors import VolumeFileError
from .formats import load_nifti, load_npy, load_npz, load_raw, load_vol

Loader = Callable[..., Volume]
_LOADERS: dict[str, Loader] = {}


def register_loader(suffix: str, loader: Loader) -> None:
    """Make ``loader(path, **options)`` handle files ending in ``suffix``."""
    _LOADERS[suffix.lower()] = loader


def supported_suffixes() -> list[str]:
    """The registered suffixes, sorted."""
    return sorted(_LOADERS)


# Volumes loaded and still in use, by file identity and options: shapes that
# name the same file share one Volume (and so one device copy of its samples).
_LOADED: SharedCache[tuple, Volume] = SharedCache()


def _file_key(path: Path, options: dict) -> tuple | None:
    try:
        key_options = tuple(sorted((k, repr(v)) for k, v in options.items()))
        return (*file_identity(path), key_options)
    except (OSError, TypeError):
        return None


def load(path: str | os.PathLike, **options) -> Volume:
    """Load ``path`` with the loader registered for its suffix (a folder: a DICOM series);
    the package exports it as ``mitsuba_trilinear.load_volume``.

    While a Volume loaded from a file is alive, loading the same unchanged
    file with the same options returns that Volume again (its samples are
    read-only), so several shapes of one file keep one copy of the data.
    """
    path = Path(path)
    key = _file_key(path, options)
    if key is None:
        return _load(path, **options)
    return _LOADED.get_or_make(key, lambda: _read_only(_load(path, **options)))


def _read_only(volume: Volume) -> Volume:
    volume.values.flags.writeable = False
    return volume


def _load(path: Path, **options) -> Volume:
    if path.is_dir():  # a DICOM series
        loader = load_dicom
    else:
        name = path.name.lower()
        suffix = next((s for s in sorted(_LOADERS, key=len, reverse=True) if name.endswith(s)), None)
        if suffix is None:
            raise VolumeFileError(
                f"{path}: unsupported volume format; supported suffixes: {', '.join(supported_suffixes())}"
                " (or a DICOM series folder)"
            )
        if not path.is_file():
            raise VolumeFileError(f"{path}: no such file")
        loader = _LOADERS[suffix]
    try:
        return loader(path, **options)
    except VolumeFileError:
        raise
    except TypeError as exc:
        if "unexpected keyword argument" not in str(exc):
            raise
        option = str(exc).split("argument")[-1].strip(" '")
        raise VolumeFileError(f"{path}: this format takes no option {option!r}") from None
    except (OSError, ValueError, EOFError) as exc:
        raise VolumeFileError(f"{path}: {exc}") from None


register_loader(".npy", load_npy)
register_loader(".npz", load_npz)
register_loader(".raw", load_raw)
register_loader(".vol", load_vol)
register_loader(".nii", load_nifti)
register_loader(".nii.gz", load_nifti)
register_loader(".dcm", load_dicom)
