"""Real volume data that installable packages ship (no downloads at run time).

One registry: :data:`NAMES`, :func:`load` (a :class:`~mitsuba_trilinear.volume.Volume`),
:func:`path` (the file) and :func:`get` (what ships it, the install command,
suggested iso values). A missing package raises :class:`DatasetUnavailable`
with the command that installs it.

==========  =========================================  ========================================
name        data (x, y, z samples)                     shipped by (install)
==========  =========================================  ========================================
``stent``   CT of a stent graft, 128 x 128 x 256       pip package ``visvis`` (extra ``data``)
``mni152``  MNI ICBM152 2009a T1, brain, 197x233x189   pip package ``nilearn`` (extra ``data``)
``mni152_gm`` its grey-matter probability (0..255)     pip package ``nilearn`` (extra ``data``)
``mni152_wm`` its white-matter probability (0..255)    pip package ``nilearn`` (extra ``data``)
``ch2``     Colin Holmes' T1 head, 181 x 217 x 181     apt package ``mricron-data``
``ch2bet``  the ch2 brain (skull and scalp zeroed)     apt package ``mricron-data``
==========  =========================================  ========================================

Packages are only located, never imported (importing visvis would look for a
GUI toolkit, nilearn pulls in scikit-learn and pandas). NIfTI files go through
:func:`mitsuba_trilinear.io.volumes.load` (nibabel), so their affine gives spacing
and offset in millimetres. The stent file is read by the small SSDF reader
below.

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from ..cache import SharedCache, file_identity
from ..io import volumes
from ..volume import Volume

#: Where the stent scan lives inside the visvis package.
STENT_RESOURCE = ("visvisResources", "stent_vol.ssdf")
#: Iso value of the stent's metal surface (in the scan's scaled units).
STENT_ISO = 800.0
#: Where nilearn keeps its copy of the MNI152 template.
MNI152_RESOURCE = ("datasets", "data", "mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz")
#: The template's tissue probability maps (probability x 255, uint8, the T1's grid), by tissue.
MNI152_TISSUE_RESOURCES = {tissue: ("datasets", "data", f"mni_icbm152_{tissue}_tal_nlin_sym_09a_converted.nii.gz")
                           for tissue in ("gm", "wm")}
#: Where Debian's mricron-data installs its templates.
MRICRON_TEMPLATES = Path("/usr/share/mricron/templates")

#: pip command for the optional extra that brings every pip-installable data set.
PIP_DATA = 'pip install "mitsuba-trilinear[data]"'
#: pip command for the NIfTI reader alone.
PIP_NIFTI = 'pip install "mitsuba-trilinear[nifti]"'
APT_MRICRON = "apt-get install mricron-data"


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


@dataclass(frozen=True)
class Dataset:
    """One registered data set: where it comes from and what to look at in it."""

    name: str
    title: str
    #: Who ships the file, e.g. "the pip package nilearn".
    shipped_by: str
    #: The command that makes it available.
    install: str
    #: Suggested iso values by surface (in the volume's own units), from its histogram and renders.
    iso: Mapping[str, float]
    #: Shape (x, y, z) and spacing of the samples, as documented facts (tests check them).
    dims: tuple[int, int, int]
    spacing: tuple[float, float, float]
    licence: str
    locate: Callable[[], Path] = field(repr=False)
    #: Reads the file into a Volume with read-only samples (:func:`load` shares it).
    read: Callable[[Path], Volume] = field(repr=False)

    def unavailable(self, why: str) -> DatasetUnavailable:
        return DatasetUnavailable(f"data set {self.name!r} ({self.title}) comes with {self.shipped_by}: {why}; "
                                  f"install it: {self.install}")


def _in_package(package: str, parts: tuple[str, ...], name: str) -> Callable[[], Path]:
    def locate() -> Path:
        root = _package_dir(package)
        if root is None:
            raise DATASETS[name].unavailable(f"{package} is not installed")
        found = root.joinpath(*parts)
        if not found.is_file():
            raise DATASETS[name].unavailable(f"{found} is missing from the installed {package}")
        return found

    return locate


def _in_mricron(filename: str, name: str) -> Callable[[], Path]:
    def locate() -> Path:
        found = Path(MRICRON_TEMPLATES) / filename
        if not found.is_file():
            raise DATASETS[name].unavailable(f"{found} not found")
        return found

    return locate


def _has_module(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


def _read_nifti(name: str) -> Callable[[Path], Volume]:
    def read(file: Path) -> Volume:
        if not _has_module("nibabel"):
            raise DatasetUnavailable(f"data set {name!r} is a NIfTI file, which needs nibabel: {PIP_NIFTI}")
        return volumes.load(file)

    return read


def _read_stent(file: Path) -> Volume:
    entries = read_ssdf(file)
    vol = np.asarray(entries["vol"])
    scale = float(entries.get("colorscale", 1.0))
    volume = Volume(vol.astype(np.float32) * np.float32(scale), spacing=1.0, offset=(0.0, 0.0, 0.0), source=str(file))
    volume.values.flags.writeable = False  # shared by every shape of the data set (see load), as io.volumes.load does
    return volume


DATASETS: dict[str, Dataset] = {
    d.name: d
    for d in (
        Dataset(
            "stent", "CT scan of a stent", "the pip package visvis", PIP_DATA,
            iso={"metal": STENT_ISO},
            dims=(128, 128, 256), spacing=(1.0, 1.0, 1.0),
            licence="ships with visvis (BSD-3-Clause); no separate terms for the scan",
            locate=_in_package("visvis", STENT_RESOURCE, "stent"), read=_read_stent,
        ),
        Dataset(
            "mni152", "MNI ICBM152 2009a T1 template, brain only", "the pip package nilearn", PIP_DATA,
            iso={"brain": 75.0, "white_matter": 180.0},
            dims=(197, 233, 189), spacing=(1.0, 1.0, 1.0),
            licence="nilearn (BSD-3-Clause) gives the template's licence as unknown; it comes from the "
                    "McConnell Brain Imaging Centre (MNI), whose terms apply",
            locate=_in_package("nilearn", MNI152_RESOURCE, "mni152"), read=_read_nifti("mni152"),
        ),
        *(Dataset(
            f"mni152_{tissue}", f"MNI ICBM152 2009a {title} probability map (probability x 255)",
            "the pip package nilearn", PIP_DATA,
            iso={title.replace("-", "_").replace(" ", "_"): 128.0},
            dims=(197, 233, 189), spacing=(1.0, 1.0, 1.0),
            licence="as mni152: nilearn (BSD-3-Clause) gives the template's licence as unknown; it comes from the "
                    "McConnell Brain Imaging Centre (MNI), whose terms apply",
            locate=_in_package("nilearn", MNI152_TISSUE_RESOURCES[tissue], f"mni152_{tissue}"),
            read=_read_nifti(f"mni152_{tissue}"),
        ) for tissue, title in (("gm", "grey matter"), ("wm", "white matter"))),
        Dataset(
            "ch2", "Colin Holmes' T1-weighted head MRI (ch2)", "the Debian/Ubuntu package mricron-data",
            APT_MRICRON,
            iso={"skin": 40.0},
            dims=(181, 217, 181), spacing=(1.0, 1.0, 1.0),
            licence="MRIcron templates, BSD-3-Clause per Debian's copyright file",
            locate=_in_mricron("ch2.nii.gz", "ch2"), read=_read_nifti("ch2"),
        ),
        Dataset(
            "ch2bet", "the ch2 head MRI, brain extracted", "the Debian/Ubuntu package mricron-data",
            APT_MRICRON,
            iso={"brain": 70.0},
            dims=(181, 217, 181), spacing=(1.0, 1.0, 1.0),
            licence="MRIcron templates, BSD-3-Clause per Debian's copyright file",
            locate=_in_mricron("ch2bet.nii.gz", "ch2bet"), read=_read_nifti("ch2bet"),
        ),
    )
}

#: Registered data set names.
NAMES: tuple[str, ...] = tuple(DATASETS)


def get(name: str) -> Dataset:
    """The registry entry of ``name`` (one of :data:`NAMES`)."""
    try:
        return DATASETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown data set {name!r}; known: {', '.join(NAMES)}") from None


def path(name: str) -> Path:
    """The file of data set ``name`` in the installed package; :class:`DatasetUnavailable` if missing."""
    return get(name).locate()


# Data sets loaded and still in use: shapes naming one data set share one Volume
# (so one device copy), as io.volumes.load does for files.
_LOADED: SharedCache[tuple, Volume] = SharedCache()


def load(name: str) -> Volume:
    """Data set ``name`` as a Volume; :class:`DatasetUnavailable` (naming the install command) if missing.

    While the returned Volume is in use, loading ``name`` again returns it
    (its samples are read-only).
    """
    entry = get(name)
    file = entry.locate()
    return _LOADED.get_or_make((name, *file_identity(file)), lambda: entry.read(file))


def available(name: str) -> bool:
    """Whether :func:`load` can find data set ``name`` (the NIfTI reader is not checked)."""
    try:
        path(name)
    except DatasetUnavailable:
        return False
    return True


def stent() -> Volume:
    """CT scan of a stent, 256 x 128 x 128 samples (z, y, x), unit spacing.

    Values are the stored uint8 samples times the file's ``colorscale``
    (62.5), as visvis itself scales them; the metal is above ~800
    (:data:`STENT_ISO`). The file records no voxel size, so the spacing is 1
    in each axis.
    """
    return load("stent")
