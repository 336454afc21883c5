"""Time series of volumes: frames of one shape and placement, each read when first used.

A series comes from a 4-D NIfTI file (its volumes), a list of files of one shape, or a glob
pattern (``"frames/t_*.nii.gz"``, matches in natural order: runs of digits compare as
numbers, so ``t_2`` comes before ``t_10``). :func:`load_series` checks every frame's shape,
spacing and placement from the file headers where the format has one (NIfTI, ``.npy``), so
that no samples are read before a frame is used; other formats are read once to check them
and then dropped.

:class:`VolumeSeries` keeps the frames most recently read (``cache_frames``, default 2)
and, weakly, every frame still in use elsewhere (a shape showing it), so that two shapes of
one frame share one Volume and so one device copy of its samples.

Compressed NIfTI (``.nii.gz``): without ``indexed_gzip`` nibabel cannot seek in the
stream, so reading frame ``k`` decompresses frames ``0..k``. The file is kept open, so
that frames read in increasing order cost one pass over the file in all (an animation);
going back to an earlier frame starts again from the beginning. Uncompressed ``.nii``
files are memory-mapped: a frame costs its own bytes only.
"""

from __future__ import annotations

import glob
import os
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from ..cache import SharedCache, file_identity
from ..checks import as_int, as_triple
from ..volume import Volume
from . import npyfile
from .errors import VolumeFileError

#: Characters that make a file name a glob pattern.
GLOB_CHARS = "*?["
_NIFTI = (".nii", ".nii.gz")


def is_pattern(name: str | os.PathLike) -> bool:
    """Whether ``name`` is a glob pattern (holds ``*``, ``?`` or ``[``)."""
    return any(c in str(name) for c in GLOB_CHARS)


def natural_key(name: str) -> list:
    """Sort key: runs of digits compare as numbers (``t2`` before ``t10``), the rest as text."""
    return [(0, int(part), part) if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", str(name)) if part]


@dataclass(frozen=True)
class FrameInfo:
    """What a frame is without its samples: ``shape`` ``(nz, ny, nx)`` and placement."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    offset: tuple[float, float, float]
    orientation: tuple[tuple[float, ...], ...]
    placed: bool

    @classmethod
    def of(cls, volume: Volume) -> "FrameInfo":
        return cls(tuple(volume.shape), volume.spacing, volume.offset, volume.orientation, volume.placed)

    def difference(self, other: "FrameInfo") -> str | None:
        """How ``other`` differs from this frame (``None`` if it does not)."""
        if self.shape != other.shape:
            return f"shape (nz, ny, nx) {other.shape}, expected {self.shape}"
        scale = max(max(self.spacing), 1e-300)
        if not np.allclose(other.spacing, self.spacing, rtol=1e-6, atol=0):
            return f"spacing {other.spacing}, expected {self.spacing}"
        if not np.allclose(other.offset, self.offset, rtol=0, atol=1e-6 * scale):
            return f"offset {other.offset}, expected {self.offset}"
        if not np.allclose(other.orientation, self.orientation, rtol=0, atol=1e-6):
            return "other axis directions (orientation)"
        return None


class VolumeSeries:
    """A sequence of volumes of one shape, spacing and placement (a time series), read lazily.

    Made by :func:`load_series` (files) or :meth:`from_volumes` (Volume objects). ``len(series)``
    frames; :meth:`frame` gives frame ``k`` as a :class:`~mitsuba_trilinear.volume.Volume`
    (read on first use; its samples are read-only). ``shape``, ``resolution``, ``spacing``,
    ``offset``, ``orientation``, ``grid_to_world`` and ``placed`` are every frame's, known
    without reading samples; ``source`` names the series, ``sources`` each frame.
    """

    def __init__(self, readers: Sequence[Callable[[], Volume]], info: FrameInfo, source: str,
                 sources: Sequence[str], cache_frames: int = 2) -> None:
        if len(readers) == 0:
            raise ValueError(f"{source}: a series needs at least one frame")
        if len(sources) != len(readers):
            raise ValueError(f"{source}: {len(sources)} frame names for {len(readers)} frames")
        self._readers = list(readers)
        self._info = info
        self.source = source
        self.sources = tuple(sources)
        self._cache_frames = as_int(cache_frames, "cache_frames", minimum=1)
        self._in_use: SharedCache[int, Volume] = SharedCache()  # frames held elsewhere, weakly
        self._recent: OrderedDict[int, Volume] = OrderedDict()  # the last frames read, strongly
        self._lock = threading.Lock()

    @classmethod
    def from_volumes(cls, volumes: Sequence[Volume], source: str = "volumes") -> "VolumeSeries":
        """A series of Volume objects already in memory (all kept, as they are); ``ValueError``
        naming the first that differs from the first in shape, spacing or placement."""
        volumes = list(volumes)
        if not volumes or not all(isinstance(v, Volume) for v in volumes):
            raise ValueError(f"{source}: expected a non-empty list of Volume objects")
        info = FrameInfo.of(volumes[0])
        for k, volume in enumerate(volumes[1:], start=1):
            _check_same(info, FrameInfo.of(volume), f"{source} frame {k} ({volume.source})",
                        f"frame 0 ({volumes[0].source})")
        return cls([lambda v=v: v for v in volumes], info, source, [v.source for v in volumes],
                   cache_frames=len(volumes))

    # -- what every frame is ------------------------------------------------
    def __len__(self) -> int:
        return len(self._readers)

    def __repr__(self) -> str:
        nz, ny, nx = self.shape
        return f"VolumeSeries({self.source!r}, {len(self)} frames of {nx}x{ny}x{nz})"

    @property
    def shape(self) -> tuple[int, int, int]:
        """Sample counts ``(nz, ny, nx)`` of every frame."""
        return self._info.shape

    @property
    def resolution(self) -> tuple[int, int, int]:
        """Sample counts ``(nx, ny, nz)`` of every frame."""
        return self._info.shape[::-1]  # type: ignore[return-value]

    @property
    def spacing(self) -> tuple[float, float, float]:
        return self._info.spacing

    @property
    def offset(self) -> tuple[float, float, float]:
        return self._info.offset

    @property
    def orientation(self) -> tuple[tuple[float, ...], ...]:
        return self._info.orientation

    @property
    def placed(self) -> bool:
        """Whether the files record the placement (as :attr:`Volume.placed <mitsuba_trilinear.volume.Volume.placed>`)."""
        return self._info.placed

    @property
    def grid_to_world(self) -> np.ndarray:
        """4x4 affine from grid coordinates (i, j, k) to world positions."""
        m = np.eye(4)
        m[:3, :3] = np.asarray(self.orientation) * np.asarray(self.spacing)[None, :]
        m[:3, 3] = self.offset
        return m

    # -- frames ---------------------------------------------------------------
    def index(self, k, name: str = "frame") -> int:
        """``k`` as a valid frame index, or ``ValueError`` naming ``name`` and the range."""
        return frame_index(k, len(self), name)

    def frame(self, k: int) -> Volume:
        """Frame ``k`` (``0 <= k < len(self)``), read on first use."""
        k = self.index(k)
        volume = self._in_use.get_or_make(k, lambda: self._read(k))
        with self._lock:
            self._recent[k] = volume
            self._recent.move_to_end(k)
            while len(self._recent) > self._cache_frames:
                self._recent.popitem(last=False)
        return volume

    def __iter__(self) -> Iterator[Volume]:
        return (self.frame(k) for k in range(len(self)))

    @property
    def cached_frames(self) -> tuple[int, ...]:
        """Indices of the frames whose samples are in memory now (read, and not yet dropped)."""
        return tuple(k for k in range(len(self)) if self._in_use.get(k) is not None)

    def _read(self, k: int) -> Volume:
        volume = self._readers[k]()
        difference = self._info.difference(FrameInfo.of(volume))
        if difference is not None:  # e.g. a file rewritten since the series was loaded
            raise VolumeFileError(f"{self.sources[k]}: frame {k} of {self.source} has {difference}")
        return volume


def frame_index(k, count: int, name: str = "frame") -> int:
    """``k`` as an index in ``0..count-1``, or ``ValueError`` naming ``name`` and the range."""
    try:
        return as_int(k, name, minimum=0, maximum=count - 1)
    except ValueError:
        raise ValueError(f"{name}: expected a frame index in 0..{count - 1} ({count} frame"
                         f"{'s' if count != 1 else ''}), got {k!r}") from None


def _check_same(first: FrameInfo, other: FrameInfo, what: str, reference: str) -> None:
    difference = first.difference(other)
    if difference is not None:
        raise VolumeFileError(f"{what}: {difference.replace('expected', 'unlike')} of {reference}; "
                              "the frames of a series need one shape, spacing and placement")


# -- files --------------------------------------------------------------------
def _is_nifti(path: Path) -> bool:
    return path.name.lower().endswith(_NIFTI)


def _nifti_image(path: Path):
    """The nibabel image of ``path`` (header read, samples not), kept open for frame reads."""
    try:
        import nibabel
    except ImportError:
        raise VolumeFileError(f"{path}: reading NIfTI needs nibabel: pip install \"mitsuba-trilinear[nifti]\"") from None
    try:
        return nibabel.load(str(path), keep_file_open=True)
    except Exception as exc:  # noqa: BLE001 (nibabel raises many kinds on bad files)
        raise VolumeFileError(f"{path}: not a readable NIfTI file ({exc})") from None


def _axes(orientation) -> tuple[tuple[float, ...], ...]:
    """An orientation as :class:`~mitsuba_trilinear.volume.Volume` holds it (identity for ``None``)."""
    return tuple(tuple(float(v) for v in row) for row in (np.eye(3) if orientation is None else orientation))


def _squeezed(shape) -> tuple[int, ...]:
    shape = tuple(int(n) for n in shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    return shape


def nifti_volume_count(path: str | os.PathLike) -> int:
    """Volumes in a NIfTI file (1 for 3-D data), from its header."""
    shape = _squeezed(_nifti_image(Path(path)).shape)
    return shape[3] if len(shape) == 4 else 1


def _read_nifti_frame(image, layout, path: Path, k: int) -> Volume:
    """Frame ``k`` of a 4-D NIfTI image (as :func:`~.formats.load_nifti` with ``volume=k``)."""
    shape = _squeezed(image.shape)
    try:
        data = np.asarray(image.dataobj[..., k]).reshape(shape[:3])
    except Exception as exc:  # noqa: BLE001 (truncated or compressed-stream errors)
        raise VolumeFileError(f"{path}: cannot read volume {k} ({exc})") from None
    volume = layout.volume(data, f"{path} volume {k}")
    volume.values.flags.writeable = False  # shared by the shapes that show it, as loaded files are
    return volume


def _read_file(path: Path, options: dict) -> Volume:
    """One frame file, through the loaders (shared with scenes that name the file alone)."""
    from .volumes import load

    return load(path, **options)


def _nifti_series(path: Path) -> VolumeSeries:
    from .formats import affine_layout

    image = _nifti_image(path)
    shape = _squeezed(image.shape)
    if len(shape) != 4:
        raise VolumeFileError(f"{path}: {len(shape)}-D data of shape {shape}; a series file holds 4-D data")
    if min(shape[:3]) < 2 or shape[3] < 1:  # a damaged header, refused before any frame is read
        raise VolumeFileError(f"{path}: 4-D data of shape {shape}; expected at least 2 samples per axis and 1 volume")
    layout = affine_layout(path, shape[:3], np.asarray(image.affine, dtype=np.float64))
    info = FrameInfo(layout.shape, layout.spacing, layout.offset, _axes(layout.orientation), True)
    readers = [lambda k=k: _read_nifti_frame(image, layout, path, k) for k in range(shape[3])]
    return VolumeSeries(readers, info, str(path), [f"{path} volume {k}" for k in range(shape[3])])


def _frame_info(path: Path, options: dict) -> FrameInfo:
    """The :class:`FrameInfo` of one frame file, from its header where the format has one."""
    name = path.name.lower()
    if _is_nifti(path) and not options:
        from .formats import affine_layout

        image = _nifti_image(path)
        shape = _squeezed(image.shape)
        if len(shape) != 3:
            raise VolumeFileError(f"{path}: {len(shape)}-D data of shape {shape}; each file of a series "
                                  "must hold one 3-D volume")
        layout = affine_layout(path, shape, np.asarray(image.affine, dtype=np.float64))
        return FrameInfo(layout.shape, layout.spacing, layout.offset, _axes(layout.orientation), True)
    if name.endswith(".npy") and path.is_file() and set(options) <= {"spacing", "offset"}:
        with open(path, "rb") as fp:  # the header only, checked against the file (VolumeFileError)
            header = npyfile.read_header(fp, str(path), path.stat().st_size)
        if len(header.shape) == 3 and min(header.shape) >= 2:
            spacing, offset = options.get("spacing"), options.get("offset")
            return FrameInfo(tuple(int(n) for n in header.shape),
                             as_triple(1 if spacing is None else spacing, "spacing", True),
                             as_triple(0 if offset is None else offset, "offset"), _axes(None),
                             spacing is not None or offset is not None)
    return FrameInfo.of(_read_file(path, options))  # no header to read: the frame itself, then dropped


def _file_list_series(paths: Sequence[Path], options: dict, source: str) -> VolumeSeries:
    infos = [_frame_info(p, options) for p in paths]
    for path, info in zip(paths[1:], infos[1:]):
        _check_same(infos[0], info, str(path), str(paths[0]))
    readers = [lambda p=p: _read_file(p, options) for p in paths]
    return VolumeSeries(readers, infos[0], source, [str(p) for p in paths])


def expand_pattern(pattern: str, folders: Sequence[str | os.PathLike] = ()) -> list[Path]:
    """Files matching glob ``pattern`` in natural order (see :func:`natural_key`); a relative
    pattern is tried in each of ``folders`` in turn (the first with a match wins), else in the
    working directory. ``VolumeFileError`` if nothing matches."""
    bases = [None] if os.path.isabs(pattern) or not folders else list(folders)
    for base in bases:
        full = pattern if base is None else os.path.join(str(base), pattern)
        matches = glob.glob(full)
        if matches:
            return [Path(m) for m in sorted(matches, key=natural_key)]
    where = "" if bases == [None] else f" (looked in {', '.join(str(b) for b in bases)})"
    raise VolumeFileError(f"{pattern}: no file matches this pattern{where}")


# Series loaded and still in use, by their files' identities and options.
_LOADED: SharedCache[tuple, VolumeSeries] = SharedCache()


def load_series(source: str | os.PathLike | Sequence[str | os.PathLike], folders: Sequence[str | os.PathLike] = (),
                **options) -> VolumeSeries:
    """A :class:`VolumeSeries` from a 4-D NIfTI file, a list of files, or a glob pattern.

    ``source``: one file (a 4-D NIfTI gives its volumes; any other file, or a NIfTI with
    ``volume=``, a series of one frame), a list of same-shaped files, or a pattern with
    ``*``, ``?`` or ``[`` (natural order). ``options`` are the loader options of
    :func:`~.volumes.load`, applied to every file (``volume=`` only with a single file).
    ``folders``: where a relative pattern is looked for (a scene's file resolver). The
    package exports this as ``mitsuba_trilinear.load_series``. While a series is alive,
    loading the same unchanged files with the same options returns it again.
    """
    if isinstance(source, (list, tuple)):
        if not source:
            raise ValueError("series: expected at least one file, got an empty list")
        paths, label = [Path(p) for p in source], f"{source[0]} (+{len(source) - 1} files)"
    elif is_pattern(source):
        paths, label = expand_pattern(str(source), folders), str(source)
    else:
        paths, label = [Path(source)], str(source)
    if len(paths) > 1 and "volume" in options:
        raise VolumeFileError(f"{label}: volume= picks one volume of one file; a series of {len(paths)} files "
                              "takes none")
    for path in paths:
        if not path.exists():
            raise VolumeFileError(f"{path}: no such file")
    try:
        key = (tuple(file_identity(p) for p in paths), tuple(sorted((k, repr(v)) for k, v in options.items())))
    except OSError:
        key = None

    def make() -> VolumeSeries:
        if len(paths) == 1 and _is_nifti(paths[0]) and "volume" not in options and nifti_volume_count(paths[0]) > 1:
            if options:
                raise VolumeFileError(f"{paths[0]}: NIfTI files take no option {sorted(options)[0]!r}")
            return _nifti_series(paths[0])
        return _file_list_series(paths, options, label)

    return make() if key is None else _LOADED.get_or_make(key, make)


def is_series_file(name: str | os.PathLike, options: dict) -> bool:
    """Whether a scene's ``filename`` names a series: a glob pattern, or a 4-D NIfTI file
    given without ``volume``."""
    if is_pattern(name):
        return True
    path = Path(name)
    return _is_nifti(path) and path.is_file() and "volume" not in options and nifti_volume_count(path) > 1
