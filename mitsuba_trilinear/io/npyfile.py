"""NumPy ``.npy`` files and the ``.npy`` members of ``.npz`` archives, read defensively.

numpy's own reader trusts the header: a damaged one raises whatever its parser
meets (``SyntaxError``, ``tokenize.TokenError``, ``UnicodeDecodeError``, ...), and
a header that claims more samples than the file holds makes it allocate them
before reading (an ``.npz`` member is read into an array of the claimed size).
Here the header is parsed and checked against the bytes actually there first;
every failure is a :class:`VolumeFileError` naming the file.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .errors import VolumeFileError


@dataclass(frozen=True)
class NpyHeader:
    shape: tuple[int, ...]
    fortran_order: bool
    dtype: np.dtype
    offset: int  # bytes before the samples

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=object)) * self.dtype.itemsize


def read_header(fp: BinaryIO, what: str, available: int) -> NpyHeader:
    """The header of the ``.npy`` stream ``fp`` (``what`` names it in errors), checked:
    a plain numeric dtype, and no more sample bytes than the ``available`` ones after it."""
    start = fp.tell()
    try:
        version = np.lib.format.read_magic(fp)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran_order, dtype = read(fp, max_header_size=1 << 16)
    except Exception as exc:  # noqa: BLE001 (numpy's parser raises many kinds on damaged headers)
        raise VolumeFileError(f"{what}: not a readable .npy file (damaged header: {_reason(exc)})") from None
    header = NpyHeader(tuple(int(n) for n in shape), bool(fortran_order), np.dtype(dtype), fp.tell() - start)
    if header.dtype.hasobject:
        raise VolumeFileError(f"{what}: holds Python objects (pickled data), which are never loaded")
    if header.dtype.fields is not None or header.dtype.subdtype is not None or header.dtype.kind not in "biuf":
        raise VolumeFileError(f"{what}: samples of type {header.dtype}, expected integers or floats")
    if any(n < 0 for n in header.shape):
        raise VolumeFileError(f"{what}: negative dimension in shape {header.shape}")
    follow = available - header.offset
    if header.nbytes != follow:
        problem = "truncated" if follow < header.nbytes else "extra bytes"
        raise VolumeFileError(f"{what}: {problem}: its header claims shape {header.shape} of {header.dtype} "
                              f"({header.nbytes} bytes), {follow} bytes follow it")
    return header


def _reason(exc: BaseException) -> str:
    return (str(exc) or type(exc).__name__).splitlines()[0]


def load_npy_array(path: Path, mapped: bool) -> np.ndarray:
    """The array of the ``.npy`` file ``path`` (memory-mapped, read-only, if ``mapped``)."""
    size = path.stat().st_size
    with open(path, "rb") as fp:
        header = read_header(fp, str(path), size)
        if mapped and header.nbytes > 0:
            order = "F" if header.fortran_order else "C"
            return np.memmap(path, dtype=header.dtype, mode="r", offset=header.offset, shape=header.shape,
                             order=order)
        return _samples(fp.read(header.nbytes), header, str(path))


def _samples(data: bytes, header: NpyHeader, what: str) -> np.ndarray:
    if len(data) != header.nbytes:
        raise VolumeFileError(f"{what}: truncated samples ({len(data)} of {header.nbytes} bytes)")
    values = np.frombuffer(data, dtype=header.dtype)
    return values.reshape(header.shape, order="F" if header.fortran_order else "C")


def npz_names(path: Path) -> list[str]:
    """The array names of the ``.npz`` archive ``path`` (members ``name.npy``)."""
    with _archive(path) as archive:
        return [_array_name(m) for m in archive.namelist()]


def load_npz_array(path: Path, name: str) -> np.ndarray:
    """Array ``name`` of the ``.npz`` archive ``path``; its header is checked against the
    member's size before anything is allocated."""
    with _archive(path) as archive:
        member = next((m for m in archive.infolist() if _array_name(m.filename) == name), None)
        if member is None:
            raise VolumeFileError(f"{path}: no array {name!r}")
        what = f"{path}: array {name!r}"
        try:
            with archive.open(member) as fp:
                header = read_header(fp, what, member.file_size)
                data = fp.read(header.nbytes)
        except VolumeFileError:
            raise
        except Exception as exc:  # noqa: BLE001 (zipfile, zlib, bz2, lzma: damaged members)
            raise VolumeFileError(f"{what}: damaged archive member ({_reason(exc)})") from None
        return _samples(data, header, what)


def _array_name(member: str) -> str:
    return member[:-4] if member.endswith(".npy") else member


def _archive(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except Exception as exc:  # noqa: BLE001 (BadZipFile, OSError, ValueError, ... on damaged archives)
        raise VolumeFileError(f"{path}: not a readable .npz archive ({_reason(exc)})") from None
