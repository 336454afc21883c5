"""Volume file loaders, chosen by file-name suffix.

Each loader takes a path (and loader options) and returns a
:class:`~mitsuba_trilinear.volume.Volume`. New formats register with
:func:`register_loader`; every error names the file.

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
           4-D files need ``volume=`` (an index)
folder,    DICOM through pydicom (extra ``dicom``): a folder holding one
``.dcm``   series of slices, or one multi-frame file; rescaled (Hounsfield
           units for CT), placed by position, orientation and spacing
=========  ==========================================================

Every loader without a placement of its own takes ``spacing`` and ``offset``.
"""

from __future__ import annotations

import os
import struct
import weakref
from pathlib import Path
from typing import Callable

import numpy as np

from .volume import Volume

Loader = Callable[..., Volume]
_LOADERS: dict[str, Loader] = {}


class VolumeFileError(ValueError):
    """A volume file is missing, unreadable, truncated or not supported."""


def register_loader(suffix: str, loader: Loader) -> None:
    """Make ``loader(path, **options)`` handle files ending in ``suffix``."""
    _LOADERS[suffix.lower()] = loader


def supported_suffixes() -> list[str]:
    return sorted(_LOADERS)


# Volumes loaded and still in use, by file identity and options: shapes that
# name the same file share one Volume (and so one device copy of its samples).
_LOADED: "weakref.WeakValueDictionary[tuple, Volume]" = weakref.WeakValueDictionary()


def _file_key(path: Path, options: dict) -> tuple | None:
    try:
        stat = path.stat()
        key_options = tuple(sorted((k, repr(v)) for k, v in options.items()))
    except (OSError, TypeError):
        return None
    return (str(path.resolve()), stat.st_mtime_ns, stat.st_size, key_options)


def load(path: str | os.PathLike, **options) -> Volume:
    """Load ``path`` with the loader registered for its suffix.

    While a Volume loaded from a file is alive, loading the same unchanged
    file with the same options returns that Volume again (its samples are
    read-only), so several shapes of one file keep one copy of the data.
    """
    path = Path(path)
    key = _file_key(path, options)
    cached = _LOADED.get(key) if key is not None else None
    if cached is not None:
        return cached
    volume = _load(path, **options)
    volume.values.flags.writeable = False
    if key is not None:
        _LOADED[key] = volume
    return volume


def _load(path: Path, **options) -> Volume:
    if path.is_dir():  # a DICOM series
        loader = _load_dicom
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


def _load_npy(path: Path, spacing=(1, 1, 1), offset=(0, 0, 0)) -> Volume:
    try:
        values = np.load(path, allow_pickle=False)
    except ValueError as exc:
        # numpy reports object arrays as "allow_pickle=False"; say what it means
        if "pickle" in str(exc):
            raise VolumeFileError(f"{path}: holds Python objects (pickled data), which are never loaded") from None
        raise VolumeFileError(f"{path}: not a readable .npy file ({exc})") from None
    if isinstance(values, np.lib.npyio.NpzFile):  # np.load sniffs zip archives
        values.close()
        raise VolumeFileError(f"{path}: is an .npz archive, expected a single .npy array")
    return Volume(values, spacing=spacing, offset=offset, source=str(path))


def _load_npz(path: Path, key: str | None = None, spacing=(1, 1, 1), offset=(0, 0, 0)) -> Volume:
    try:
        archive = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise VolumeFileError(f"{path}: not a readable .npz archive ({exc})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise VolumeFileError(f"{path}: is a single .npy array, not an .npz archive")
    with archive:
        names = list(archive.files)
        if key is None:
            if len(names) != 1:
                raise VolumeFileError(f"{path}: holds {len(names)} arrays ({', '.join(names) or 'none'}); "
                                      "choose one with key=")
            key = names[0]
        if key not in names:
            raise VolumeFileError(f"{path}: no array {key!r}; it holds {', '.join(names) or 'none'}")
        try:
            values = archive[key]
        except ValueError as exc:
            if "pickle" in str(exc):
                raise VolumeFileError(f"{path}: array {key!r} holds Python objects (pickled data), "
                                      "which are never loaded") from None
            raise
    return Volume(values, spacing=spacing, offset=offset, source=f"{path}[{key}]")


def parse_dims(text: str) -> tuple[int, int, int]:
    """Raw-data ``dims`` from text: three positive integers ``nx, ny, nz`` separated by
    commas, spaces or ``x`` (``"256,256,128"``, ``"256 256 128"``, ``"256x256x128"``)."""
    parts = str(text).replace(",", " ").replace("x", " ").split()
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise ValueError(f"dims: expected three integers 'nx, ny, nz', got {text!r}")
    return tuple(int(p) for p in parts)  # type: ignore[return-value]


def _load_raw(path: Path, dims=None, dtype=None, byte_order: str = "little", header_bytes: int = 0,
              spacing=(1, 1, 1), offset=(0, 0, 0)) -> Volume:
    """Headerless samples, x fastest: ``dims = (nx, ny, nz)``, ``dtype`` a NumPy type name."""
    if dims is None or dtype is None:
        raise VolumeFileError(f"{path}: raw data needs dims=(nx, ny, nz) and dtype= (e.g. 'uint16')")
    try:
        nx, ny, nz = (int(n) for n in dims)
    except (TypeError, ValueError):
        raise VolumeFileError(f"{path}: dims: expected three integers (nx, ny, nz), got {dims!r}") from None
    if min(nx, ny, nz) < 2:
        raise VolumeFileError(f"{path}: dims {nx}x{ny}x{nz}, expected at least 2 samples per axis")
    try:
        kind = np.dtype(dtype)
    except TypeError:
        raise VolumeFileError(f"{path}: dtype: not a NumPy type name: {dtype!r}") from None
    if kind.kind not in "iuf":
        raise VolumeFileError(f"{path}: dtype: expected an integer or float type, got {kind}")
    if byte_order not in ("little", "big"):
        raise VolumeFileError(f"{path}: byte_order: expected 'little' or 'big', got {byte_order!r}")
    if isinstance(header_bytes, bool) or int(header_bytes) != header_bytes or header_bytes < 0:
        raise VolumeFileError(f"{path}: header_bytes: expected an integer >= 0, got {header_bytes!r}")
    kind = kind.newbyteorder("<" if byte_order == "little" else ">")
    expected = int(header_bytes) + nx * ny * nz * kind.itemsize
    size = path.stat().st_size
    if size != expected:
        raise VolumeFileError(f"{path}: {size} bytes, expected {expected} for {nx}x{ny}x{nz} {kind.name} "
                              f"samples after {int(header_bytes)} header bytes")
    values = np.fromfile(path, dtype=kind, count=nx * ny * nz, offset=int(header_bytes)).reshape(nz, ny, nx)
    return Volume(values.astype(kind.newbyteorder("="), copy=False), spacing=spacing, offset=offset, source=str(path))


def _from_affine(path: Path, data: np.ndarray, affine: np.ndarray) -> Volume:
    """A Volume from voxels ``data[i, j, k]`` placed at world ``affine @ (i, j, k, 1)``.

    Axis-aligned affines (a scale per axis, with flips and axis swaps) become
    spacing and offset: axes are permuted and flipped so that spacing is
    positive and ``values[z, y, x]`` follows world z, y, x. Oblique (rotated
    or sheared) affines keep the voxel order and become an orientation.
    """
    linear = affine[:3, :3]
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(linear)) <= 1e-12 * max(np.abs(linear).max(), 1e-300) ** 3:
        raise VolumeFileError(f"{path}: degenerate voxel-to-world affine {linear.tolist()}")
    # world axis of each voxel axis: the one nonzero entry of each column
    world_axis = np.argmax(np.abs(linear), axis=0)
    scale = linear[world_axis, np.arange(3)]
    off_axis = linear.copy()
    off_axis[world_axis, np.arange(3)] = 0.0
    origin = affine[:3, 3].astype(np.float64).copy()
    if sorted(world_axis) != [0, 1, 2] or np.any(np.abs(off_axis) > 1e-6 * np.abs(scale).max()):
        spacing = np.linalg.norm(linear, axis=0)
        return Volume(np.ascontiguousarray(np.transpose(data, (2, 1, 0))), spacing=tuple(spacing), offset=tuple(origin),
                      orientation=linear / spacing, source=str(path), placed=True)
    for axis in range(3):  # flip axes with negative steps
        if scale[axis] < 0:
            data = np.flip(data, axis=axis)
            origin[world_axis[axis]] += (data.shape[axis] - 1) * scale[axis]
    spacing = np.abs(scale)
    order = np.argsort(world_axis)  # the voxel axis along world x, y, z
    values = np.ascontiguousarray(np.transpose(data, tuple(order[::-1])))  # [z, y, x]
    return Volume(values, spacing=tuple(spacing[order]), offset=tuple(origin), source=str(path), placed=True)


def _load_nifti(path: Path, volume: int | None = None) -> Volume:
    """NIfTI through nibabel; voxel ``(i, j, k)`` sits at ``affine @ (i, j, k, 1)`` (:func:`_from_affine`)."""
    try:
        import nibabel
    except ImportError:
        raise VolumeFileError(f"{path}: reading NIfTI needs nibabel: pip install \"mitsuba-trilinear[nifti]\"") from None
    try:
        img = nibabel.load(str(path))
    except Exception as exc:  # noqa: BLE001 (nibabel raises many kinds on bad files)
        raise VolumeFileError(f"{path}: not a readable NIfTI file ({exc})") from None
    shape = tuple(img.shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) == 4:
        if volume is None:
            raise VolumeFileError(f"{path}: 4-D file with {shape[3]} volumes; choose one with volume= (0..{shape[3] - 1})")
        if isinstance(volume, bool) or int(volume) != volume or not 0 <= volume < shape[3]:
            raise VolumeFileError(f"{path}: volume: expected an index in 0..{shape[3] - 1}, got {volume!r}")
    elif len(shape) != 3:
        raise VolumeFileError(f"{path}: {len(shape)}-D data of shape {shape}, expected 3-D (or 4-D with volume=)")
    elif volume is not None:
        raise VolumeFileError(f"{path}: volume={volume!r} given, but the file holds a single 3-D volume")
    wide = np.dtype(img.get_data_dtype()).itemsize > 2
    try:
        data = np.asarray(img.dataobj[..., int(volume)] if len(shape) == 4 else img.dataobj).reshape(shape[:3])
    except Exception as exc:  # noqa: BLE001 (truncated or compressed-stream errors)
        raise VolumeFileError(f"{path}: cannot read the data ({exc})") from None
    # nibabel's array proxy has applied scl_slope / scl_inter already
    data = data.astype(np.float64 if wide or data.dtype == np.float64 else np.float32, copy=False)
    return _from_affine(path, data, np.asarray(img.affine, dtype=np.float64))


def _pydicom(path: Path):
    try:
        import pydicom
    except ImportError:
        raise VolumeFileError(f"{path}: reading DICOM needs pydicom: pip install \"mitsuba-trilinear[dicom]\"") from None
    return pydicom


def _rescaled(ds, pixels: np.ndarray) -> np.ndarray:
    """Stored values to physical ones: RescaleSlope/Intercept (CT: Hounsfield units), or
    DoseGridScaling for RT dose."""
    slope = float(getattr(ds, "RescaleSlope", getattr(ds, "DoseGridScaling", 1.0)) or 1.0)
    intercept = float(getattr(ds, "RescaleIntercept", 0.0) or 0.0)
    return pixels.astype(np.float64) * slope + intercept


def _dicom_axes(path: Path, ds) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Row and column directions, slice normal and (row, column) pixel spacing of a slice."""
    try:
        orient = np.array([float(x) for x in ds.ImageOrientationPatient])
        spacing = np.array([float(x) for x in ds.PixelSpacing])
    except AttributeError as exc:
        raise VolumeFileError(f"{path}: DICOM image without {exc.args[0].split()[-1]}") from None
    row, col = orient[:3], orient[3:]
    return row, col, np.cross(row, col), spacing


def _load_dicom(path: Path) -> Volume:
    """A folder holding one DICOM series of slices, or one multi-frame DICOM file.

    Slices are sorted by their position along the slice normal; their spacing
    must be uniform (a gap means missing slices). Voxel ``(i, j, k)`` = (column,
    row, slice) then goes through :func:`_from_affine`.
    """
    pydicom = _pydicom(path)
    if path.is_dir():
        slices = []
        for f in sorted(p for p in path.iterdir() if p.is_file()):
            try:
                ds = pydicom.dcmread(str(f))
            except Exception:  # noqa: BLE001 (not DICOM: other files in the folder)
                continue
            if "PixelData" in ds:
                slices.append((f, ds))
        if not slices:
            raise VolumeFileError(f"{path}: no DICOM images in this folder")
        series = sorted({str(getattr(ds, "SeriesInstanceUID", "")) for _, ds in slices})
        if len(series) > 1:
            raise VolumeFileError(f"{path}: holds {len(series)} DICOM series; put each series in a folder of its own")
        if len(slices) < 2:
            raise VolumeFileError(f"{path}: a single DICOM slice; a volume needs at least 2")
        row, col, normal, pixel = _dicom_axes(slices[0][0], slices[0][1])
        where = []
        for f, ds in slices:
            if "ImagePositionPatient" not in ds:
                raise VolumeFileError(f"{f}: DICOM slice without ImagePositionPatient")
            where.append(float(np.dot([float(x) for x in ds.ImagePositionPatient], normal)))
        order = np.argsort(where)
        slices = [slices[i] for i in order]
        steps = np.diff(np.sort(where))
        if np.any(steps <= 1e-6):
            raise VolumeFileError(f"{path}: two slices at the same position")
        if np.max(np.abs(steps - np.median(steps))) > 1e-3 * max(1.0, np.median(steps)):
            raise VolumeFileError(f"{path}: uneven slice spacing ({steps.min():g} to {steps.max():g} mm): "
                                  "missing slices?")
        shape = {(int(ds.Rows), int(ds.Columns)) for _, ds in slices}
        if len(shape) > 1:
            raise VolumeFileError(f"{path}: slices of different sizes {sorted(shape)}")
        first = slices[0][1]
        data = np.stack([_rescaled(ds, ds.pixel_array).T for _, ds in slices], axis=2)  # [column, row, slice]
        step = float(np.median(steps))
    else:
        first = pydicom.dcmread(str(path))
        frames = int(getattr(first, "NumberOfFrames", 1) or 1)
        if "PixelData" not in first or frames < 2:
            raise VolumeFileError(f"{path}: not a multi-frame DICOM volume; for a series, give its folder")
        offsets = getattr(first, "GridFrameOffsetVector", None)
        if offsets is None or len(offsets) != frames:
            raise VolumeFileError(f"{path}: multi-frame file without a GridFrameOffsetVector for its {frames} frames")
        steps = np.diff([float(x) for x in offsets])
        if np.any(steps <= 0) or np.max(np.abs(steps - steps[0])) > 1e-3 * max(1.0, abs(steps[0])):
            raise VolumeFileError(f"{path}: uneven frame offsets")
        row, col, normal, pixel = _dicom_axes(path, first)
        data = np.transpose(_rescaled(first, first.pixel_array), (2, 1, 0))  # frames, rows, cols -> [col, row, frame]
        step = float(steps[0])
    affine = np.eye(4)
    affine[:3, 0] = row * pixel[1]  # along a row: the next column
    affine[:3, 1] = col * pixel[0]  # down a column: the next row
    affine[:3, 2] = normal * step
    affine[:3, 3] = [float(x) for x in first.ImagePositionPatient]
    return _from_affine(path, data, affine)


_VOL_HEADER = struct.Struct("<3sB i 3i i 6f")


def _load_vol(path: Path) -> Volume:
    """Mitsuba grid volume: header, then float32 data ``((z*ny + y)*nx + x)*channels + c``.

    The bounding box in the header becomes the placement (offset and spacing).
    """
    raw = path.read_bytes()
    if len(raw) < _VOL_HEADER.size:
        raise VolumeFileError(f"{path}: truncated header ({len(raw)} bytes, expected {_VOL_HEADER.size})")
    magic, version, encoding, nx, ny, nz, channels, *bbox = _VOL_HEADER.unpack_from(raw)
    if magic != b"VOL":
        raise VolumeFileError(f"{path}: not a Mitsuba .vol file (magic {magic!r}, expected b'VOL')")
    if version != 3:
        raise VolumeFileError(f"{path}: .vol version {version}, only version 3 is supported")
    if encoding != 1:
        raise VolumeFileError(f"{path}: .vol encoding {encoding}, only 1 (float32) is supported")
    if channels != 1:
        raise VolumeFileError(f"{path}: .vol has {channels} channels, expected 1 (a scalar volume)")
    if min(nx, ny, nz) < 2:
        raise VolumeFileError(f"{path}: resolution {nx}x{ny}x{nz}, expected at least 2 samples per axis")
    count = nx * ny * nz
    expected = _VOL_HEADER.size + 4 * count
    if len(raw) < expected:
        raise VolumeFileError(f"{path}: truncated data ({len(raw)} bytes, expected {expected} for {nx}x{ny}x{nz})")
    values = np.frombuffer(raw, dtype="<f4", count=count, offset=_VOL_HEADER.size).reshape(nz, ny, nx)
    lo, hi = np.array(bbox[:3]), np.array(bbox[3:])
    if not (np.all(np.isfinite(bbox)) and np.all(hi > lo)):
        raise VolumeFileError(f"{path}: invalid bounding box {tuple(bbox)}")
    spacing = (hi - lo) / (np.array([nx, ny, nz]) - 1)
    return Volume(values, spacing=spacing, offset=lo, source=str(path))


def write_vol(path: str | os.PathLike, volume: Volume) -> None:
    """Write ``volume`` as a Mitsuba .vol file (float32, 1 channel), atomically."""
    from .output import atomic_write_bytes

    nz, ny, nx = volume.shape
    lo = np.array(volume.offset)
    hi = lo + np.array(volume.extent)
    header = _VOL_HEADER.pack(b"VOL", 3, 1, nx, ny, nz, 1, *lo, *hi)
    atomic_write_bytes(path, header + volume.values.astype("<f4").tobytes())


register_loader(".npy", _load_npy)
register_loader(".npz", _load_npz)
register_loader(".raw", _load_raw)
register_loader(".vol", _load_vol)
register_loader(".nii", _load_nifti)
register_loader(".nii.gz", _load_nifti)
register_loader(".dcm", _load_dicom)
