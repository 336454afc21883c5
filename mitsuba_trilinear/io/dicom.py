"""DICOM volumes through pydicom (extra ``dicom``): a folder holding one series of
slices, or one multi-frame file (enhanced CT/MR and other files with functional
groups, RT dose).

Values are rescaled to physical units (Hounsfield units for CT); slices or
frames are placed by their position, orientation and pixel spacing and then go
through :func:`.formats.from_affine`, so oblique and tilted stacks keep their
geometry.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..volume import Volume
from .errors import VolumeFileError
from .formats import from_affine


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

    Voxel ``(i, j, k)`` = (column, row, plane) then goes through :func:`from_affine`.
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
    return from_affine(path, data, affine)


def _read_dicom(pydicom, path: Path):
    try:
        return pydicom.dcmread(str(path))
    except Exception as exc:  # noqa: BLE001 (pydicom raises many kinds on files that are not DICOM)
        raise VolumeFileError(f"{path}: not a readable DICOM file ({exc})") from None


def load_dicom(path: Path) -> Volume:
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
