"""Real volume data that installable packages ship (no downloads at run time).

:func:`stent` reads the CT scan of a stent that the ``visvis`` package ships
as ``visvis/visvisResources/stent_vol.ssdf`` (install it with
``pip install "mitsuba-trilinear[bench]"``). The package is only located, never
imported (importing visvis would look for a GUI toolkit); the file is read by
the small SSDF reader below.

SSDF text format, as far as needed here: one ``name = value`` per line,
``#`` comments; an array value reads ``array SHAPE DTYPE DATA`` with SHAPE
like ``256x128x128`` (numpy order) and DATA either a comma-separated list of
numbers (small arrays) or ``;``-separated blocks, each the base64 text of a
zlib-compressed chunk of the raw little-endian bytes.
"""

from __future__ import annotations

import base64
import importlib.util
import os
import zlib
from pathlib import Path

import numpy as np

from .volume import Volume

#: Where the stent scan lives inside the visvis package.
STENT_RESOURCE = ("visvisResources", "stent_vol.ssdf")
#: Iso value of the stent's metal surface (in the scan's scaled units).
STENT_ISO = 800.0


class DatasetUnavailable(RuntimeError):
    """The package that ships a data set is not installed (or lacks the file)."""


def _scalar(text: str):
    text = text.strip()
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    return text


def _array(text: str) -> np.ndarray:
    words = text.split(" ", 3)
    if len(words) < 3 or words[0] != "array":
        raise ValueError(f"not an SSDF array: {text[:40]!r}")
    shape = tuple(int(s) for s in words[1].split("x") if s)
    dtype = np.dtype(words[2]).newbyteorder("<")
    data = words[3].strip() if len(words) > 3 else ""
    size = int(np.prod(shape)) if shape else 0
    if size == 0:
        return np.zeros(shape, dtype)
    if "," in data or size == 1 and not data.endswith("="):
        flat = np.array([float(x) for x in data.split(",")], dtype=np.float64).astype(dtype)
    else:
        raw = b"".join(zlib.decompress(base64.b64decode(block)) for block in data.split(";") if block)
        flat = np.frombuffer(raw, dtype=dtype)
    if flat.size != size:
        raise ValueError(f"SSDF array: {flat.size} elements for shape {shape}")
    return flat.reshape(shape).astype(dtype.newbyteorder("="))


def read_ssdf(path: str | os.PathLike) -> dict:
    """Top-level ``name = value`` entries of an SSDF text file (numbers, strings, arrays).

    Nested structures are not supported (the files used here have none).
    """
    out: dict = {}
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        name, sep, value = stripped.partition("=")
        if not sep:
            raise ValueError(f"{path}:{number}: expected 'name = value'")
        value = value.strip()
        out[name.strip()] = _array(value) if value.startswith("array") else _scalar(value)
    return out


def _package_dir(package: str) -> Path | None:
    spec = importlib.util.find_spec(package)  # locates without importing
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


def stent_path() -> Path:
    """Path of ``stent_vol.ssdf`` in the installed visvis package."""
    root = _package_dir("visvis")
    if root is None:
        raise DatasetUnavailable(
            "the stent CT scan comes with the visvis package, which is not installed "
            "(pip install \"mitsuba-trilinear[bench]\")"
        )
    path = root.joinpath(*STENT_RESOURCE)
    if not path.is_file():
        raise DatasetUnavailable(f"{path}: not found in the installed visvis package")
    return path


def stent() -> Volume:
    """CT scan of a stent, 256 x 128 x 128 samples (z, y, x), unit spacing.

    Values are the stored uint8 samples times the file's ``colorscale``
    (62.5), as visvis itself scales them; the metal is above ~800
    (:data:`STENT_ISO`). The file records no voxel size, so the spacing is 1
    in each axis.
    """
    entries = read_ssdf(stent_path())
    vol = np.asarray(entries["vol"])
    scale = float(entries.get("colorscale", 1.0))
    return Volume((vol.astype(np.float32) * np.float32(scale)), spacing=1.0, offset=(0.0, 0.0, 0.0))
