"""The volume file formats other than DICOM: NumPy, raw samples, Mitsuba's .vol, NIfTI.

Each ``load_*`` takes a path (and the format's options) and returns a
:class:`~mitsuba_trilinear.volume.Volume`; :mod:`.volumes` registers them by
suffix (the formats and options are listed there). :func:`from_affine` turns a
voxel-to-world affine into a placed Volume (NIfTI here, DICOM in :mod:`.dicom`).

Errors name the file; a plain ``ValueError`` (an option or the samples failing
validation) gets the file's name from :func:`.volumes.load`, which calls these.
"""

from __future__ import annotations

import gzip
import os
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checks import as_int
from ..volume import Volume
from . import npyfile
from .atomic import atomic_write_bytes
from .errors import VolumeFileError


def _given(spacing, offset) -> dict:
    """Volume arguments for a placement the caller gave (a file without one of its own)."""
    return {"spacing": (1, 1, 1) if spacing is None else spacing, "offset": (0, 0, 0) if offset is None else offset,
            "placed": spacing is not None or offset is not None}


#: Files at least this large are memory-mapped (raw, ``.npy``, uncompressed NIfTI): their
#: samples are read brick by brick and never held whole. Smaller ones are read, so that
#: rewriting a small file in place cannot change a Volume made from it.
MAP_BYTES = 64 << 20


def _mapped(path: Path) -> bool:
    return path.stat().st_size >= MAP_BYTES


def _start(path: Path, n: int) -> bytes:
    """The first ``n`` bytes of ``path`` (its magic)."""
    with open(path, "rb") as fp:
        return fp.read(n)


def load_npy(path: Path, spacing=None, offset=None) -> Volume:
    """A NumPy ``.npy`` array ``[z, y, x]`` (memory-mapped from :data:`MAP_BYTES` on); pickled
    objects are refused, and the header is checked against the file (:mod:`.npyfile`)."""
    if _start(path, 4) == b"PK\x03\x04":  # a zip archive's first entry (np.savez writes them)
        raise VolumeFileError(f"{path}: is an .npz archive, expected a single .npy array")
    values = npyfile.load_npy_array(path, _mapped(path))
    return Volume(values, source=str(path), **_given(spacing, offset))


def load_npz(path: Path, key: str | None = None, spacing=None, offset=None) -> Volume:
    """The only array of a NumPy ``.npz`` archive, or the one named ``key``."""
    if not zipfile.is_zipfile(path):
        start = _start(path, 6)
        if start == b"\x93NUMPY":
            raise VolumeFileError(f"{path}: is a single .npy array, not an .npz archive")
        raise VolumeFileError(f"{path}: not a readable .npz archive ("
                              + ("truncated or damaged: no zip directory)" if start[:2] == b"PK" else "not a zip file)"))
    names = npyfile.npz_names(path)
    if key is None:
        if len(names) != 1:
            raise VolumeFileError(f"{path}: holds {len(names)} arrays ({', '.join(names) or 'none'}); "
                                  "choose one with key=")
        key = names[0]
    if key not in names:
        raise VolumeFileError(f"{path}: no array {key!r}; it holds {', '.join(names) or 'none'}")
    return Volume(npyfile.load_npz_array(path, key), source=f"{path}[{key}]", **_given(spacing, offset))


def parse_dims(text: str) -> tuple[int, int, int]:
    """Raw-data ``dims`` from text: three positive integers ``nx, ny, nz`` separated by
    commas, spaces or ``x`` (``"256,256,128"``, ``"256 256 128"``, ``"256x256x128"``)."""
    parts = str(text).replace(",", " ").replace("x", " ").split()
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise ValueError(f"dims: expected three integers 'nx, ny, nz', got {text!r}")
    return tuple(int(p) for p in parts)  # type: ignore[return-value]


def load_raw(path: Path, dims=None, dtype=None, byte_order: str = "little", header_bytes: int = 0,
             spacing=None, offset=None) -> Volume:
    """Headerless samples, x fastest: ``dims = (nx, ny, nz)``, ``dtype`` a NumPy type name."""
    if dims is None or dtype is None:
        raise VolumeFileError(f"{path}: raw data needs dims=(nx, ny, nz) and dtype= (e.g. 'uint16')")
    try:
        nx, ny, nz = (as_int(n, "dims") for n in dims)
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
    header_bytes = as_int(header_bytes, "header_bytes", minimum=0)
    kind = kind.newbyteorder("<" if byte_order == "little" else ">")
    expected = header_bytes + nx * ny * nz * kind.itemsize
    size = path.stat().st_size
    if size != expected:
        raise VolumeFileError(f"{path}: {size} bytes, expected {expected} for {nx}x{ny}x{nz} {kind.name} "
                              f"samples after {header_bytes} header bytes")
    if _mapped(path) and kind.isnative:
        values = np.memmap(path, dtype=kind, mode="r", offset=header_bytes, shape=(nz, ny, nx))
    else:
        values = np.fromfile(path, dtype=kind, count=nx * ny * nz, offset=header_bytes).reshape(nz, ny, nx)
    return Volume(values, source=str(path), **_given(spacing, offset))


@dataclass(frozen=True)
class AffineLayout:
    """How voxels ``data[i, j, k]`` placed by an affine become a Volume's ``values[z, y, x]``
    and its placement; known from the data's shape alone (a series checks its frames with it
    before reading any samples)."""

    flips: tuple[int, ...]  # voxel axes to flip first
    order: tuple[int, int, int]  # then the transpose of the voxel axes to [z, y, x]
    shape: tuple[int, int, int]  # the Volume's (nz, ny, nx)
    spacing: tuple[float, float, float]
    offset: tuple[float, float, float]
    orientation: np.ndarray | None  # oblique voxel axes, else None

    def volume(self, data: np.ndarray, source: str) -> Volume:
        """The placed Volume of ``data`` (voxel order ``[i, j, k]``, of the shape this layout is for)."""
        for axis in self.flips:
            data = np.flip(data, axis=axis)
        return Volume(np.ascontiguousarray(np.transpose(data, self.order)), spacing=self.spacing,
                      offset=self.offset, orientation=self.orientation, source=source, placed=True)


def affine_layout(path: Path, shape: tuple[int, int, int], affine: np.ndarray) -> AffineLayout:
    """The :class:`AffineLayout` of voxels of ``shape`` ``(ni, nj, nk)`` at world ``affine @ (i, j, k, 1)``.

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
        return AffineLayout((), (2, 1, 0), tuple(int(n) for n in shape[::-1]), _floats(spacing), _floats(origin),
                            linear / spacing)
    flips = tuple(axis for axis in range(3) if scale[axis] < 0)  # axes with negative steps
    for axis in flips:
        origin[world_axis[axis]] += (shape[axis] - 1) * scale[axis]
    spacing = np.abs(scale)
    order = np.argsort(world_axis)  # the voxel axis along world x, y, z
    zyx = tuple(int(a) for a in order[::-1])
    return AffineLayout(flips, zyx, tuple(int(shape[a]) for a in zyx), _floats(spacing[order]), _floats(origin), None)


def _floats(values) -> tuple[float, float, float]:
    return tuple(float(v) for v in values)  # type: ignore[return-value]


def from_affine(path: Path, data: np.ndarray, affine: np.ndarray) -> Volume:
    """A Volume from voxels ``data[i, j, k]`` placed at world ``affine @ (i, j, k, 1)`` (see :func:`affine_layout`)."""
    return affine_layout(path, data.shape, affine).volume(data, str(path))


def load_nifti(path: Path, volume: int | None = None) -> Volume:
    """NIfTI through nibabel; voxel ``(i, j, k)`` sits at ``affine @ (i, j, k, 1)`` (:func:`from_affine`)."""
    try:
        import nibabel
    except ImportError:
        raise VolumeFileError(f"{path}: reading NIfTI needs nibabel: pip install \"mitsuba-trilinear[nifti]\"") from None
    try:
        img = nibabel.load(str(path), mmap="r" if _mapped(path) else False)  # read-only: pages may be dropped (io.mapped)
    except Exception as exc:  # noqa: BLE001 (nibabel raises many kinds on bad files)
        raise VolumeFileError(f"{path}: not a readable NIfTI file ({exc})") from None
    shape = tuple(img.shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) == 4:
        if volume is None:
            raise VolumeFileError(f"{path}: 4-D file with {shape[3]} volumes; choose one with volume= (0..{shape[3] - 1}), "
                                  "or load it as a series (mitsuba_trilinear.load_series)")
        volume = as_int(volume, "volume", minimum=0, maximum=shape[3] - 1)
    elif len(shape) != 3:
        raise VolumeFileError(f"{path}: {len(shape)}-D data of shape {shape}, expected 3-D (or 4-D with volume=)")
    elif volume is not None:
        raise VolumeFileError(f"{path}: volume={volume!r} given, but the file holds a single 3-D volume")
    try:
        claimed = int(img.header.get_data_offset()) + int(np.prod(img.shape, dtype=object)) * img.get_data_dtype().itemsize
    except Exception as exc:  # noqa: BLE001 (a damaged header's fields)
        raise VolumeFileError(f"{path}: not a readable NIfTI file ({exc})") from None
    held, damage = _nifti_bytes(path, claimed)
    if damage:
        raise VolumeFileError(f"{path}: damaged compressed data ({damage})")
    if held < claimed:  # refused before nibabel allocates what the header claims
        raise VolumeFileError(f"{path}: truncated: its header claims {claimed} bytes (shape {tuple(img.shape)} of "
                              f"{img.get_data_dtype()}), the file holds {held}")
    try:
        data = np.asarray(img.dataobj[..., volume] if len(shape) == 4 else img.dataobj).reshape(shape[:3])
    except Exception as exc:  # noqa: BLE001 (truncated or compressed-stream errors)
        raise VolumeFileError(f"{path}: cannot read the data ({exc})") from None
    # nibabel's array proxy has applied scl_slope / scl_inter already; unscaled samples of an
    # uncompressed file stay memory-mapped, in their own type (see Volume)
    return from_affine(path, data, np.asarray(img.affine, dtype=np.float64))


def _nifti_bytes(path: Path, claimed: int) -> tuple[int, str]:
    """Bytes of the NIfTI file ``path`` once decompressed, counted up to ``claimed`` (memory:
    one chunk), and what is wrong with a damaged compressed stream ("" if nothing). A gzip
    file whose trailer records ``claimed`` (modulo 2^32) is taken at its word."""
    if not path.name.lower().endswith(".gz"):
        return path.stat().st_size, ""
    with open(path, "rb") as f:
        f.seek(max(path.stat().st_size - 4, 0))
        trailer = f.read(4)
    if len(trailer) == 4 and int.from_bytes(trailer, "little") == claimed % (1 << 32):
        return claimed, ""
    held = 0
    try:
        with gzip.open(path, "rb") as stream:
            while held < claimed:
                chunk = stream.read(min(1 << 20, claimed - held))
                if not chunk:
                    break
                held += len(chunk)
    except (OSError, EOFError, zlib.error) as exc:
        return held, str(exc) or type(exc).__name__
    return held, ""


_VOL_HEADER = struct.Struct("<3sB i 3i i 6f")


def load_vol(path: Path) -> Volume:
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
    nz, ny, nx = volume.shape
    lo = np.array(volume.offset)
    hi = lo + np.array(volume.extent)
    header = _VOL_HEADER.pack(b"VOL", 3, 1, nx, ny, nz, 1, *lo, *hi)
    atomic_write_bytes(path, header + volume.values.astype("<f4").tobytes())
