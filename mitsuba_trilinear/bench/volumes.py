"""The benchmark's volume suite.

Each entry is a :class:`BenchVolume`: a name, float32 samples ``[z, y, x]``,
spacing, offset, iso value and a one-line description. :func:`suite` builds
them (lazily: only the names asked for).

Groups:

* smooth fields: the paper's exponential blobs (cube and tetrahedron, two iso
  values each; 65^3 so that spacing 1/32 and offset -1 are exact in float32)
  and Marschner-Lobb 41^3 at iso 0.5 (spacing 0.05, not exact: the
  world->grid rounding is exercised);
* ambiguous cells: 8^3 noise, uniform in [-1, 1] at iso 0, and +-1 samples
  whose face and body saddles sit exactly on the iso value;
* topology of the trilinear interpolant that marching cubes can get wrong:
  a single cell of a known configuration embedded in a 4^3 grid whose other
  samples are clearly outside (-1): face saddles (two diagonal corners of one
  face inside; the bilinear saddle decides whether they connect through the
  face), body-diagonal tunnels (opposite corners inside; the cell's interior
  saddle decides whether a tube joins them, as in Chernyaev's cases 4 and
  13), a tunnel thinner than 1e-2 of the value range, and the checkerboard
  cell (every face ambiguous);
* thin sheets: a tilted sheet about 0.6 cells thick (fixed-step marching
  steps over it);
* quantised data: ``round(4 * blobs)`` at iso 2.0, so that many samples equal
  the iso value exactly;
* a CT scan (the stent shipped by visvis, 256 x 128 x 128, iso 800) when that
  package is installed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .. import data
from ..data import scans


@dataclass
class BenchVolume:
    name: str
    values: np.ndarray  # float32 [z, y, x]
    spacing: tuple
    offset: tuple
    iso: float
    description: str
    group: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple:
        return tuple(self.values.shape)

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space corners (lo, hi) of the grid box."""
        nz, ny, nx = self.values.shape
        lo = np.asarray(self.offset, dtype=np.float64)
        return lo, lo + (np.array([nx, ny, nz]) - 1) * np.asarray(self.spacing, dtype=np.float64)

    @property
    def cell_size(self) -> float:
        return float(np.min(self.spacing))

    def describe(self) -> dict:
        fin = self.values[np.isfinite(self.values)]
        return {
            "name": self.name,
            "group": self.group,
            "shape_zyx": list(self.shape),
            "spacing": list(self.spacing),
            "offset": list(self.offset),
            "iso": self.iso,
            "value_range": [float(fin.min()), float(fin.max())] if fin.size else None,
            "samples_at_iso": int(np.sum(self.values == np.float32(self.iso))),
            "description": self.description,
        }


def _from_volume(name, vol, iso, description, group) -> BenchVolume:
    return BenchVolume(name, np.asarray(vol.values, np.float32), tuple(vol.spacing), tuple(vol.offset),
                       float(iso), description, group)


def _grid_volume(name, values, iso, description, group) -> BenchVolume:
    return BenchVolume(name, np.ascontiguousarray(values, dtype=np.float32), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0),
                       float(iso), description, group)


def embedded_cell(corners: dict, outside: float = -1.0, size: int = 4) -> np.ndarray:
    """A ``size^3`` grid of ``outside`` with one cell (samples 1..2 on each axis) set from
    ``corners[(i, j, k)]``, i, j, k in {0, 1} (missing corners stay ``outside``)."""
    v = np.full((size, size, size), outside, dtype=np.float64)
    for (i, j, k), value in corners.items():
        v[1 + k, 1 + j, 1 + i] = value
    return v


def _face_saddle(a: float) -> np.ndarray:
    # corners (0,0,0) and (1,1,0) inside (+1) on the face z = 0; the rest at -a. The face's
    # bilinear saddle (centre) is (1 - a) / 2: joined through the face for a < 1, split above.
    corners = {(i, j, k): -a for i in (0, 1) for j in (0, 1) for k in (0, 1)}
    corners[0, 0, 0] = corners[1, 1, 0] = 1.0
    return embedded_cell(corners, outside=-a)


def _body_diagonal(a: float) -> np.ndarray:
    # corners (0,0,0) and (1,1,1) inside (+1), the rest -a: along the body diagonal the
    # interpolant's Bernstein coefficients are 1, -a, -a, 1, its minimum (2 - 6a) / 8: a tube
    # joins the corners for a < 1/3 (a tunnel no face shows), they are split for a > 1/3.
    corners = {(i, j, k): -a for i in (0, 1) for j in (0, 1) for k in (0, 1)}
    corners[0, 0, 0] = corners[1, 1, 1] = 1.0
    return embedded_cell(corners, outside=-a)


def _checkerboard() -> np.ndarray:
    # (-1)^(i+j+k) corners: f = (1-2u)(1-2v)(1-2w) in the cell, every face a saddle exactly
    # at 0; at iso 0.05 the four inside corners connect through the cell's interior.
    corners = {(i, j, k): (-1.0) ** (i + j + k) for i in (0, 1) for j in (0, 1) for k in (0, 1)}
    return embedded_cell(corners, outside=-1.0)


def _thin_sheet(n: int = 33, width: float = 0.35) -> np.ndarray:
    # exp(-(dist / w)^2) of a tilted plane through the centre (w in cells): at iso 0.5 a sheet
    # 2 w sqrt(ln 2) ~ 0.58 cells thick, crossing cells at every angle.
    normal = np.array([0.48, 0.36, 0.8])
    normal /= np.linalg.norm(normal)
    k, j, i = np.meshgrid(*(np.arange(n, dtype=np.float64),) * 3, indexing="ij")
    dist = (i - n / 2 + 0.3) * normal[0] + (j - n / 2 + 0.1) * normal[1] + (k - n / 2 - 0.2) * normal[2]
    return np.exp(-((dist / width) ** 2))


def _random(seed: int, n: int = 8, signs: bool = False) -> np.ndarray:
    v = np.random.default_rng(seed).uniform(-1, 1, size=(n, n, n))
    return np.sign(v) if signs else v


def _stent() -> BenchVolume:
    vol = scans.stent()
    return _from_volume("ct_stent", vol, scans.STENT_ISO,
                        "CT scan of a stent (visvis resource), 256x128x128, iso 800", "real")


# name -> (factory, in quick suite)
_FACTORIES: dict[str, tuple[Callable[[], BenchVolume], bool]] = {
    "blobs_cube_0.25": (lambda: _from_volume(
        "blobs_cube_0.25", data.blobs("cube", n=65), 0.25,
        "8 blobs at cube corners, 65^3, iso 0.25: thin necks along the edges (paper Fig. 2)", "smooth"), True),
    "blobs_cube_0.6": (lambda: _from_volume(
        "blobs_cube_0.6", data.blobs("cube", n=65), 0.6,
        "8 blobs at cube corners, 65^3, iso 0.6: separate blobs", "smooth"), False),
    "blobs_tetra_0.25": (lambda: _from_volume(
        "blobs_tetra_0.25", data.blobs("tetrahedron", n=65), 0.25,
        "4 blobs at tetrahedron vertices, 65^3, iso 0.25: a frame with small open faces (paper Fig. 3)",
        "smooth"), False),
    "blobs_tetra_0.15": (lambda: _from_volume(
        "blobs_tetra_0.15", data.blobs("tetrahedron", n=65), 0.15,
        "4 blobs at tetrahedron vertices, 65^3, iso 0.15: one body", "smooth"), False),
    "marschner_lobb": (lambda: _from_volume(
        "marschner_lobb", data.marschner_lobb(41), 0.5,
        "Marschner-Lobb 41^3, iso 0.5: ripples near the sampling limit", "smooth"), True),
    "random8": (lambda: _grid_volume(
        "random8", _random(8), 0.0, "8^3 uniform noise in [-1, 1], iso 0: most cells ambiguous", "ambiguous"), True),
    "random8_signs": (lambda: _grid_volume(
        "random8_signs", _random(9, signs=True), 0.0,
        "8^3 samples of exactly +-1, iso 0: face and body saddles exactly on the iso value", "ambiguous"), False),
    "face_saddle_joined": (lambda: _grid_volume(
        "face_saddle_joined", _face_saddle(0.6), 0.0,
        "one cell, 2 diagonal corners of a face inside, face saddle +0.2: joined through the face", "topology"), True),
    "face_saddle_split": (lambda: _grid_volume(
        "face_saddle_split", _face_saddle(1.5), 0.0,
        "one cell, 2 diagonal corners of a face inside, face saddle -0.25: split", "topology"), False),
    "body_tunnel": (lambda: _grid_volume(
        "body_tunnel", _body_diagonal(0.2), 0.0,
        "one cell, opposite corners inside, body saddle +0.1: a tunnel along the body diagonal", "topology"), True),
    "body_tunnel_thin": (lambda: _grid_volume(
        "body_tunnel_thin", _body_diagonal(0.33), 0.0,
        "one cell, opposite corners inside, body saddle +0.0025: a very thin tunnel", "topology"), False),
    "body_split": (lambda: _grid_volume(
        "body_split", _body_diagonal(0.5), 0.0,
        "one cell, opposite corners inside, body saddle -0.125: no tunnel", "topology"), False),
    "checkerboard": (lambda: _grid_volume(
        "checkerboard", _checkerboard(), 0.05,
        "one cell with (-1)^(i+j+k) corners, iso 0.05: all faces ambiguous, joined inside", "topology"), False),
    "thin_sheet": (lambda: _grid_volume(
        "thin_sheet", _thin_sheet(), 0.5,
        "tilted sheet ~0.58 cells thick in 33^3, iso 0.5", "thin"), True),
    "quantised_blobs": (lambda: _from_volume(
        "quantised_blobs", _quantised(), 2.0,
        "round(4 * blobs cube 65^3), iso 2.0: many samples exactly at the iso value", "quantised"), True),
    "ct_stent": (_stent, True),
}


def _quantised():
    vol = data.blobs("cube", n=65)
    return type(vol)(np.round(4.0 * vol.values.astype(np.float64)).astype(np.float32), vol.spacing, vol.offset)


#: All volume names, in suite order.
NAMES = tuple(_FACTORIES)
#: The quick suite.
QUICK = tuple(name for name, (_, quick) in _FACTORIES.items() if quick)


def get(name: str) -> BenchVolume:
    """Build one volume of the suite (raises scans.DatasetUnavailable for missing data)."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown volume {name!r}; known: {', '.join(NAMES)}")
    return _FACTORIES[name][0]()


def suite(names=None, quick: bool = False, notes: list | None = None) -> list[BenchVolume]:
    """The volumes ``names`` (default: the quick or the full suite).

    Volumes whose data cannot be had (the CT scan without visvis) are left out
    with a line appended to ``notes``.
    """
    names = list(names) if names is not None else list(QUICK if quick else NAMES)
    out = []
    for name in names:
        try:
            out.append(get(name))
        except scans.DatasetUnavailable as exc:
            if notes is not None:
                notes.append(f"volume {name} skipped: {exc}")
    return out
