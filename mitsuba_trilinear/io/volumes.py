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

Every loader without a placement of its own takes ``spacing`` and ``offset``;
given, they count as the volume's placement (``Volume.placed``), which a scene
shape then uses.
"""

from __future__ import annotations

import os
import struct
import threading
import weakref
from pathlib import Path
from typing import Callable

import numpy as np

from ..volume import Volume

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
_LOADING = threading.Lock()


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
    if key is None:
        return _load(path, **options)
    volume = _LOADED.get(key)
    if volume is None:
        # Mitsuba builds a scene's shapes in parallel: two of one file may both
        # read it, but the first Volume stored is the one both get.
        made = _load(path, **options)
        made.values.flags.writeable = False
        with _LOADING:
            volume = _LOADED.setdefault(key, made)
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


def _given(spacing, offset) -> dict:
    """Volume arguments for a placement the caller gave (a file without one of its own)."""
    return {"spacing": (1, 1, 1) if spacing is None else spacing, "offset": (0, 0, 0) if offset is None else offset,
            "placed": spacing is not None or offset is not None}


def _load_npy(path: Path, spacing=None, offset=None) -> Volume:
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
    return Volume(values, source=str(path), **_given(spacing, offset))


def _load_npz(path: Path, key: str | None = None, spacing=None, offset=None) -> Volume:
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
    return Volume(values, source=f"{path}[{key}]", **_given(spacing, offset))


def parse_dims(text: str) -> tuple[int, int, int]:
    """Raw-data ``dims`` from text: three positive integers ``nx, ny, nz`` separated by
    commas, spaces or ``x`` (``"256,256,128"``, ``"256 256 128"``, ``"256x256x128"``)."""
    parts = str(text).replace(",", " ").replace("x", " ").split()
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise ValueError(f"dims: expected three integers 'nx, ny, nz', got {text!r}")
    return tuple(int(p) for p in parts)  # type: ignore[return-value]


def _load_raw(path: Path, dims=None, dtype=None, byte_order: str = "little", header_bytes: int = 0,
              spacing=None, offset=None) -> Volume:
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
    return Volume(values.astype(kind.newbyteorder("="), copy=False), source=str(path), **_given(spacing, offset))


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


class _Plane:
    """One slice of a series, or one frame of a multi-frame file, with its geometry."""

    __slots__ = ("label", "position", "orientation", "pixel_spacing", "pixels", "slope", "intercept")

    def __init__(self, label, position, orientation, pixel_spacing, pixels, slope, intercept):
        self.label = label  # for messages: the slice's file, or "frame 3"
        self.position = position  # ImagePositionPatient: world position of the first pixel
        self.orientation = orientation  # ImageOrientationPatient: row direction, then column direction
        self.pixel_spacing = pixel_spacing  # PixelSpacing: between rows, between columns
        self.pixels = pixels  # stored values [row, column]
        self.slope, self.intercept = slope, intercept


def _numbers(where: str, keyword: str, value, count: int) -> np.ndarray:
    """A DICOM value (``None`` when absent) as ``count`` finite floats, or an error naming it."""
    if value is None or value == "":
        raise VolumeFileError(f"{where}: no {keyword}")
    values = [value] if np.ndim(value) == 0 else list(value)
    try:
        out = np.array([float(x) for x in values], dtype=np.float64)
    except (TypeError, ValueError):
        out = np.empty(0)
    if out.shape != (count,) or not np.all(np.isfinite(out)):
        got = repr(value) if len(values) <= 6 else f"{len(values)} values"
        raise VolumeFileError(f"{where}: {keyword}: expected {count} numbers, got {got}")
    return out


def _rescale(where: str, *sources) -> tuple[float, float]:
    """``(slope, intercept)`` from stored to physical values (CT: Hounsfield units): RescaleSlope
    and RescaleIntercept from the first of ``sources`` that has them, else DoseGridScaling (RT dose)."""
    source = next((s for s in sources if s is not None and s.get("RescaleSlope") not in (None, "")), None)
    try:
        if source is None:
            scaling = next((s.DoseGridScaling for s in sources if s is not None and "DoseGridScaling" in s), None)
            return float(scaling or 1.0), 0.0
        # a slope of 0 would erase the image: files that write one mean "unset"
        return float(source.RescaleSlope or 1.0), float(source.get("RescaleIntercept") or 0.0)
    except (TypeError, ValueError) as exc:
        raise VolumeFileError(f"{where}: unreadable rescale value ({exc})") from None


def _pixels(where, ds) -> np.ndarray:
    """Stored pixel values, ``[row, column]`` or ``[frame, row, column]``."""
    try:
        return ds.pixel_array
    except Exception as exc:  # noqa: BLE001 (pydicom raises many kinds: missing decoder, truncated data)
        raise VolumeFileError(f"{where}: cannot decode the pixel data ({exc})") from None


def _slice(path: Path, ds) -> _Plane:
    """One image of a series: its geometry and rescale are top-level attributes."""
    where = str(path)
    return _Plane(path.name, _numbers(where, "ImagePositionPatient", ds.get("ImagePositionPatient"), 3),
                  _numbers(where, "ImageOrientationPatient", ds.get("ImageOrientationPatient"), 6),
                  _numbers(where, "PixelSpacing", ds.get("PixelSpacing"), 2), _pixels(where, ds), *_rescale(where, ds))


def _group_item(groups, sequence: str):
    """The item of functional group ``sequence`` in ``groups`` (one frame's, or the shared ones), or None."""
    items = groups.get(sequence) if groups is not None else None
    return items[0] if items else None


def _group_value(ds, frame, shared, sequence: str, keyword: str, top_level: bool = True):
    """``keyword`` of functional group ``sequence``: the frame's own, else the shared one, else
    (``top_level``) the dataset's own attribute; None if none has it."""
    for groups in (frame, shared):
        item = _group_item(groups, sequence)
        if item is not None and item.get(keyword) not in (None, ""):
            return item.get(keyword)
    return ds.get(keyword) if top_level else None


def _frame_dimensions(ds, per_frame) -> dict[str, int]:
    """How many distinct values each dimension of the frames takes: those declared in
    DimensionIndexSequence (indexed by each frame's DimensionIndexValues), and StackID and
    TemporalPositionIndex of each frame's FrameContentSequence."""
    from pydicom.datadict import keyword_for_tag

    names = []
    for item in ds.get("DimensionIndexSequence") or []:
        pointer = item.get("DimensionIndexPointer")
        names.append(keyword_for_tag(pointer) or str(pointer) if pointer is not None else "?")
    declared: dict[str, set] = {}
    direct: dict[str, set] = {}
    for groups in per_frame:
        content = _group_item(groups, "FrameContentSequence")
        if content is None:
            continue
        index = content.get("DimensionIndexValues")
        index = [] if index in (None, "") else [index] if isinstance(index, int) else list(index)
        for name, value in zip(names, index):
            declared.setdefault(name, set()).add(value)
        for key in ("StackID", "TemporalPositionIndex"):
            if content.get(key) not in (None, ""):
                direct.setdefault(key, set()).add(str(content.get(key)))
    # a declared dimension and the frame's own attribute count the same thing: take the larger count
    return {name: max(len(declared.get(name, ())), len(direct.get(name, ()))) for name in {*declared, *direct}}


def _frames(path: Path, ds) -> tuple[list[_Plane], str]:
    """The frames of a multi-frame file with their geometry, for :func:`_stack` (with a hint
    for frames at one position).

    Geometry comes from functional groups (enhanced CT and MR, and other objects that have
    them: per frame, else shared, else top level), or else from ImagePositionPatient plus
    GridFrameOffsetVector (RT dose).
    """
    count = int(ds.get("NumberOfFrames") or 1)
    if "PixelData" not in ds or count < 2:
        raise VolumeFileError(f"{path}: not a multi-frame DICOM volume; for a series, give its folder")
    per_frame = ds.get("PerFrameFunctionalGroupsSequence")
    shared = _group_item(ds, "SharedFunctionalGroupsSequence")
    if per_frame is None and ds.get("GridFrameOffsetVector") is None:
        raise VolumeFileError(f"{path}: multi-frame file without frame positions (neither "
                              "PerFrameFunctionalGroupsSequence nor GridFrameOffsetVector)")
    if per_frame is not None and len(per_frame) != count:
        raise VolumeFileError(f"{path}: PerFrameFunctionalGroupsSequence has {len(per_frame)} items for {count} frames")
    if per_frame is None:
        where = str(path)
        orientation = _numbers(where, "ImageOrientationPatient", ds.get("ImageOrientationPatient"), 6)
        spacing = _numbers(where, "PixelSpacing", ds.get("PixelSpacing"), 2)
        first = _numbers(where, "ImagePositionPatient", ds.get("ImagePositionPatient"), 3)
        offsets = _numbers(where, "GridFrameOffsetVector", ds.get("GridFrameOffsetVector"), count)
        # offsets along the normal from the first frame, or (first offset not 0) absolute z
        # of axial frames: relative to the first frame either way
        normal = np.cross(orientation[:3], orientation[3:])
        rescale = _rescale(where, ds)
        planes = [_Plane(f"frame {f + 1}", first + (offsets[f] - offsets[0]) * normal, orientation, spacing,
                         None, *rescale) for f in range(count)]
        hint = ""
    else:
        dimensions = _frame_dimensions(ds, per_frame)
        if dimensions.get("StackID", 0) > 1:
            raise VolumeFileError(f"{path}: holds {dimensions['StackID']} stacks of frames (StackID); a volume is "
                                  "one stack: split the file into one file per stack")
        if dimensions.get("TemporalPositionIndex", 0) > 1:
            raise VolumeFileError(f"{path}: holds {dimensions['TemporalPositionIndex']} temporal positions (a time "
                                  "series); a volume is one time point: split the file, or convert it to 4-D NIfTI "
                                  "(e.g. with dcm2niix) and choose one with volume=")
        planes = []
        for f, groups in enumerate(per_frame):
            where = f"{path}: frame {f + 1} of {count}"
            # no top-level position: one position for all frames is never a volume
            position = _group_value(ds, groups, shared, "PlanePositionSequence", "ImagePositionPatient", False)
            orientation = _group_value(ds, groups, shared, "PlaneOrientationSequence", "ImageOrientationPatient")
            spacing = _group_value(ds, groups, shared, "PixelMeasuresSequence", "PixelSpacing")
            planes.append(_Plane(
                f"frame {f + 1}",
                _numbers(where, "ImagePositionPatient (PlanePositionSequence)", position, 3),
                _numbers(where, "ImageOrientationPatient (PlaneOrientationSequence)", orientation, 6),
                _numbers(where, "PixelSpacing (PixelMeasuresSequence)", spacing, 2),
                None,
                *_rescale(where, _group_item(groups, "PixelValueTransformationSequence"),
                          _group_item(shared, "PixelValueTransformationSequence"), ds),
            ))
        spatial = {"StackID", "InStackPositionNumber", "TemporalPositionIndex", "ImagePositionPatient"}
        varying = sorted(name for name, n in dimensions.items() if n > 1 and name not in spatial)
        hint = f"; its frames also vary along {', '.join(varying)}: several volumes in one file, split it"
        hint = hint if varying else ""
    pixels = _pixels(path, ds)  # decoded last: geometry errors need no decoder
    if pixels.ndim != 3 or pixels.shape[0] != count:
        raise VolumeFileError(f"{path}: pixel data of shape {pixels.shape}, expected {count} grey-value frames")
    for plane, frame in zip(planes, pixels):
        plane.pixels = frame
    return planes, hint


def _stack(path: Path, planes: list[_Plane], kind: str, hint: str = "") -> Volume:
    """One volume from slices or frames in any order: they must share orientation, pixel
    spacing and size, and lie evenly spaced along their normal (a gap means missing ones).

    Voxel ``(i, j, k)`` = (column, row, plane) then goes through :func:`_from_affine`.
    """
    if len(planes) < 2:
        raise VolumeFileError(f"{path}: a single DICOM {kind}; a volume needs at least 2")
    orientations = np.array([p.orientation for p in planes])
    distinct = [orientations[0]]
    for o in orientations:
        if not any(np.allclose(o, d, atol=1e-4) for d in distinct):
            distinct.append(o)
    if len(distinct) > 1:
        raise VolumeFileError(f"{path}: {kind}s in {len(distinct)} orientations (ImageOrientationPatient): more than "
                              "one stack (e.g. a localizer, or several views); split them into one volume each")
    spacings = np.array([p.pixel_spacing for p in planes])
    if not np.allclose(spacings, spacings[0], rtol=1e-4, atol=0):
        raise VolumeFileError(f"{path}: {kind}s with different pixel spacings "
                              f"{sorted({tuple(s) for s in spacings.tolist()})}")
    shapes = {p.pixels.shape for p in planes}
    if len(shapes) > 1:
        raise VolumeFileError(f"{path}: {kind}s of different sizes {sorted(shapes)}")
    if planes[0].pixels.ndim != 2:
        raise VolumeFileError(f"{path}: colour {kind}s (pixels of shape {planes[0].pixels.shape}), "
                              "expected grey values")
    row, col = orientations[0, :3], orientations[0, 3:]
    normal = np.cross(row, col)
    positions = np.array([p.position for p in planes])
    where = positions @ normal
    order = np.argsort(where, kind="stable")
    planes, positions, where = [planes[i] for i in order], positions[order], where[order]
    steps = np.diff(where)
    same = np.flatnonzero(steps <= 1e-6)
    if same.size:
        a, b = planes[same[0]].label, planes[same[0] + 1].label
        raise VolumeFileError(f"{path}: {a} and {b} at the same position ({where[same[0]]:g} mm along "
                              f"the {kind} normal){hint}")
    step = float(np.median(steps))
    tol = 1e-3 * max(1.0, step)
    if np.max(np.abs(steps - step)) > tol:
        raise VolumeFileError(f"{path}: uneven {kind} spacing ({steps.min():g} to {steps.max():g} mm): "
                              f"missing {kind}s?")
    n = len(planes)
    stride = (positions[-1] - positions[0]) / (n - 1)
    if np.linalg.norm(stride - np.dot(stride, normal) * normal) * (n - 1) <= tol:
        stride = normal * step  # no sideways drift beyond rounding: stay axis-aligned where the planes are
    # else the planes shift sideways (CT gantry tilt): a sheared grid
    off_line = np.linalg.norm(positions - positions[0] - np.arange(n)[:, None] * stride, axis=1).max()
    if off_line > tol:
        raise VolumeFileError(f"{path}: {kind} positions do not lie on one line (off by up to {off_line:g} mm)")
    data = np.stack([(p.pixels.astype(np.float64) * p.slope + p.intercept).T for p in planes], axis=2)
    affine = np.eye(4)
    affine[:3, 0] = row * spacings[0, 1]  # along a row: the next column
    affine[:3, 1] = col * spacings[0, 0]  # down a column: the next row
    affine[:3, 2] = stride
    affine[:3, 3] = positions[0]
    return _from_affine(path, data, affine)


def _read_dicom(pydicom, path: Path):
    try:
        return pydicom.dcmread(str(path))
    except Exception as exc:  # noqa: BLE001 (pydicom raises many kinds on files that are not DICOM)
        raise VolumeFileError(f"{path}: not a readable DICOM file ({exc})") from None


def _load_dicom(path: Path) -> Volume:
    """A folder holding one DICOM series of slices, or one multi-frame DICOM file (enhanced
    CT/MR and other files with functional groups, or RT dose); see :func:`_stack`."""
    pydicom = _pydicom(path)
    if not path.is_dir():
        planes, hint = _frames(path, _read_dicom(pydicom, path))
        return _stack(path, planes, "frame", hint)
    images = []
    for f in sorted(p for p in path.iterdir() if p.is_file()):
        try:
            ds = pydicom.dcmread(str(f))
        except Exception:  # noqa: BLE001 (not DICOM: other files in the folder)
            continue
        if "PixelData" in ds:
            images.append((f, ds))
    if not images:
        raise VolumeFileError(f"{path}: no DICOM images in this folder")
    series = sorted({str(getattr(ds, "SeriesInstanceUID", "")) for _, ds in images})
    if len(series) > 1:
        raise VolumeFileError(f"{path}: holds {len(series)} DICOM series; put each series in a folder of its own")
    multi = [f for f, ds in images if int(ds.get("NumberOfFrames") or 1) > 1]
    if multi and len(images) == 1:  # a folder around one enhanced file
        planes, hint = _frames(*images[0])
        return _stack(multi[0], planes, "frame", hint)
    if multi:
        raise VolumeFileError(f"{path}: holds {len(multi)} multi-frame file(s) among {len(images)} images; "
                              f"give a multi-frame file itself (e.g. {multi[0].name})")
    return _stack(path, [_slice(f, ds) for f, ds in images], "slice")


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
    from .atomic import atomic_write_bytes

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
