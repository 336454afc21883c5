"""Soak: random volumes of every family against random rays, scored against the float64 reference.

For a seed and a ray budget ``N``, :func:`run_soak` draws *cases* until ``N``
rays have been traced. Case ``i`` takes the volume family
``VOLUME_FAMILIES[i % V]`` and the ray family ``RAY_FAMILIES[(i % V + i // V) % F]``
(``V``, ``F``: their numbers), so every ``V`` cases cover every volume family
and every ray family, and ``V * F`` cases every pair. Its volume is drawn
from ``(seed, i)`` alone and its rays from ``(seed, i, rays asked for)``, so
:func:`make_case` rebuilds any case.

Volume families (the volumes the accuracy tests and the accuracy bench use,
with random sizes, random iso values inside the data range and random
placement: half the volumes get dyadic spacing and offset, for which world
<-> grid is exact in float32, half arbitrary anisotropic ones):

==================  ========================================================
``blobs``           the paper's exponential blobs (cube or tetrahedron, random
                    sharpness), 12..48 samples per axis
``marschner_lobb``  Marschner-Lobb with random frequency and alpha, 17..48^3
``noise``           uniform noise, 2..10 samples per axis (thin volumes too)
``signs``           samples of exactly +-1 (saddles on iso 0, drawn half the time)
``topology``        one configured cell in a 4^3 grid (face saddle, body
                    tunnel, checkerboard, random corners) or a lone cell whose
                    interpolant has three roots along its diagonal
``thin_sheet``      a tilted Gaussian sheet of random width (0.25..1 cell)
``quantised``       round(q * blobs): many samples exactly at an integer iso
``gaussians``       a sum of Gaussians on an anisotropic 8..28 grid
``quadratic``       ``|x|^2`` (a sphere; piecewise linear along rays)
``linear``          a linear field (no extrema along any ray)
``value_offset``    blobs plus 10..10^4 (iso far from zero)
``non_finite``      blobs or noise sprinkled with NaN and +-inf samples
``ct_stent``        crops of the CT stent (skipped, with a note, without visvis)
==================  ========================================================

Ray families: those of :mod:`mitsuba_trilinear.bench.rays` (the camera at a
random distance), then randomised: 1/8 of the rays get directions scaled by
a random factor in ``[2^-8, 2^8]``, 1/4 a random ``[tmin, tmax]`` window
around their stretch through the box, 1/16 ``tmin = -inf``.

Ours is the accuracy bench's call (:class:`~mitsuba_trilinear.bench.run.
MethodRunner`: :meth:`Isosurface.intersect_kernel` of the default method,
``interval``, on grid-space float32 rays converted as ``Isosurface.intersect``
converts them): one scored call (which compiles) and one timed one; Mrays/s
is the timed wall time of that drjit-level call, tracing included, as in
the accuracy bench.

Well-conditioned rays
---------------------
The reference (fed the float32 rays, samples and iso value that the kernel
sees) gives each ray a first hit: hit or miss, and ``t``. A ray is
*well-conditioned* when that first hit is unchanged under each of these
perturbations (``K = 4``):

* the iso value moved by ``+-K`` float32 ulps of ``max(|iso|, max |sample|)``
  (the kernel forms ``sample - iso`` in float32, so its rounding is at that
  scale, not at the scale of ``iso`` itself, which may be 0), evaluated with
  the reference; here the ray's start must also stay inside (``f >= iso``)
  or outside: a ray lying in the surface (``f = iso`` all along, as on the
  plateaus of quantised data) has no crossing whichever way the iso value
  moves, while the kernel, for which a zero counts, hits it at its start;
* the grid-space origin moved by ``+-K`` float32 ulps per component, all 8
  sign combinations, the ulp taken at ``max(|o_a|, n_a - 1)`` (after
  re-basing the ray at the box the kernel works with grid-sized
  coordinates, whatever the origin), evaluated with the reference;
* the ends of the ray's range (box faces, tmin, tmax) moved by ``+-K``
  float32 ulps of ``t`` (the kernel rounds ``t`` there), read off the
  reference exactly where the end moves inwards (no first crossing that
  close to an end) and to first order where it moves outwards (``|f - iso|
  > |df/dt| K ulp32(t)`` at the start, and at the exit of a miss).

"Unchanged": hit/miss agree and ``|dt| <= STABLE_CELLS + AMPLIFY * |do|``
cells (``1e-3`` cells plus 10 times the origin's move, 0 for the iso
perturbations; an origin 1000 box diagonals away moves by ~0.05 cells when
perturbed, and its hits move with it). The perturbations are applied one at
a time.

Evaluating 10 perturbed references for every ray would make the reference
11 times slower than it is; :func:`conditioning` first *proves* most rays
stable and evaluates the perturbations only for the others. The proof
(exact; :func:`_proven`): with ``G`` the Lipschitz bound of the trilinear
interpolant in cells (:func:`~mitsuba_trilinear.grid.reference.field_stats`),
a perturbation moves ``f - iso`` at a point by at most ``M = G |do| + |diso|``;
moving the origin by ``do`` moves the ends of the ray's stretch through the
box by at most ``w = max_a |do_a| / |d_a|`` in ``t``. A ray that misses the
box enlarged by ``2 |do_a|`` misses it under every perturbation. A ray
through the box is stable if ``|f - iso|`` exceeds ``M`` at every local
extremum before its first crossing ``t1`` (at all of them for a miss), at
``t1 +- dt`` (where the signs differ) and at its ends (there by ``M + G w
|d|``), with the windows ``[t_enter - w, t_enter + w]`` and ``[t_exit - w, t_exit +
w]`` clear of ``[t1 - dt, t1 + dt]``: then the perturbed ``f - iso`` keeps its sign
before ``t1 - dt`` and changes it in ``[t1 - dt, t1 + dt]``. The margins carry a
relative ``1e-6`` and an absolute ``1e-12 max|f|`` for float64 rounding.
Volumes with non-finite samples are always evaluated in full. The soak test
checks that the proof never disagrees with the full evaluation.

Scores (well-conditioned rays): ``fn`` (the reference hits, ours misses),
``fp`` (ours hits, the reference does not), ``wrong`` (``|dt| > 0.5`` cell,
:data:`metrics.WRONG_CELLS`), ``over_tol`` (``|dt|`` above the accuracy tests'
per-ray tolerance, ``1e-3 + 4 ulp32(t) + noise_f / |f'|`` cells, but not wrong),
and for every ray ``outside`` (a hit outside ``[tmin, tmax]``). ``|dt|`` is
``|t - t_ref| |d / spacing|`` in cells; its median and p99 come from a log
histogram (100 bins per decade: 2.3 % resolution), the max is exact. Each
failing ray is saved (seed, case, families, the ray, both answers; the case's
samples in ``soak_failures.npz``) and makes the soak fail.

Outputs in ``out``: ``soak.json``, ``soak.md`` (and ``soak_failures.npz``
when a ray fails), written atomically.
"""

from __future__ import annotations

import functools
import io
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import data
from ..data import scans
from ..grid.reference import (
    Reference,
    _end_slope,
    field_stats,
    f32,
    iso32,
    near_tangent,
    reference_crossings,
    trilinear,
    ulp32,
)
from ..progress import Progress, duration
from . import metrics, rays, volumes
from .common import BenchError, json_bytes, machine_info, machine_label, notes_markdown, write_results
from .volumes import BenchVolume

__all__ = ["K_ULPS", "STABLE_CELLS", "AMPLIFY", "VOLUME_FAMILIES", "RAY_FAMILIES", "Case", "Conditioning",
           "make_case", "case_volume", "families_of", "conditioning", "perturbation_sizes", "run_case", "run_soak",
           "write_outputs", "markdown", "case_rays_for", "LogHistogram", "Tally", "CaseResult"]

#: Perturbations of ``K_ULPS`` float32 ulps define a well-conditioned ray.
K_ULPS = 4
#: A perturbed first hit within this many cells (plus ``AMPLIFY * |do|``) is unchanged.
STABLE_CELLS = 1e-3
AMPLIFY = 10.0
#: Rays per case: at most, at least (unless fewer are left).
MAX_CASE_RAYS = 8192
MIN_CASE_RAYS = 256
#: Failing rays kept in soak.json (all are counted).
MAX_SAVED_FAILURES = 200

# float64 rounding margins of the stability proof
_REL = 1e-6
_ABS = 1e-12


# ---------------------------------------------------------------------------
# volume families
# ---------------------------------------------------------------------------


def _uniform_fraction(values, rng, lo=0.05, hi=0.95) -> float:
    fin = values[np.isfinite(values)]
    vmin, vmax = float(fin.min()), float(fin.max())
    return vmin + rng.uniform(lo, hi) * (vmax - vmin)


def _blobs(rng):
    arrangement = str(rng.choice(["cube", "tetrahedron"]))
    n = int(rng.integers(12, 49))
    sharpness = float(rng.uniform(5, 12))
    v = data.blobs(arrangement, n=n, sharpness=sharpness).values
    return v, _uniform_fraction(v, rng, 0.1, 0.9), {"arrangement": arrangement, "n": n, "sharpness": sharpness}


def _marschner_lobb(rng):
    n = int(rng.integers(17, 49))
    f_m, alpha = float(rng.uniform(3, 8)), float(rng.uniform(0.1, 0.4))
    v = data.marschner_lobb(n, f_m=f_m, alpha=alpha).values
    return v, _uniform_fraction(v, rng, 0.2, 0.8), {"n": n, "f_m": f_m, "alpha": alpha}


def _noise(rng):
    shape = tuple(int(s) for s in rng.integers(2, 11, 3))
    v = rng.uniform(-1, 1, size=shape)
    return v, _uniform_fraction(v, rng, 0.3, 0.7), {"shape": shape}


def _signs(rng):
    shape = tuple(int(s) for s in rng.integers(3, 10, 3))
    v = np.sign(rng.uniform(-1, 1, size=shape))
    iso = 0.0 if rng.uniform() < 0.5 else float(rng.uniform(-0.9, 0.9))
    return v, iso, {"shape": shape}


def three_root_cell(roots=(0.2, 0.5, 0.8)) -> np.ndarray:
    """A lone cell whose interpolant along the main diagonal (s, s, s) is prod(s - r) over
    the three ``roots``. Along the diagonal the trilinear is a cubic with the Bernstein
    coefficients c000, mean(c100, c010, c001), mean(c110, c101, c011), c111."""
    c2 = -sum(roots)
    c1 = roots[0] * roots[1] + roots[0] * roots[2] + roots[1] * roots[2]
    c0 = -roots[0] * roots[1] * roots[2]
    b = [c0, c0 + c1 / 3, c0 + 2 * c1 / 3 + c2 / 3, c0 + c1 + c2 + 1]
    v = np.empty((2, 2, 2))
    for k in (0, 1):
        for j in (0, 1):
            for i in (0, 1):
                v[k, j, i] = b[i + j + k]
    return v


def _topology(rng):
    kind = str(rng.choice(["face_saddle", "body_diagonal", "checkerboard", "random_cell", "three_roots"]))
    iso = 0.0
    if kind == "face_saddle":
        a = float(rng.uniform(0.3, 1.7))
        v, params = volumes._face_saddle(a), {"a": a}
    elif kind == "body_diagonal":
        a = float(rng.uniform(0.1, 0.6))
        v, params = volumes._body_diagonal(a), {"a": a}
    elif kind == "checkerboard":
        v, params, iso = volumes._checkerboard(), {}, float(rng.uniform(-0.8, 0.8))
    elif kind == "random_cell":
        corners = {(i, j, k): float(rng.uniform(-1, 1)) for i in (0, 1) for j in (0, 1) for k in (0, 1)}
        v, params, iso = volumes.embedded_cell(corners), {}, float(rng.uniform(-0.5, 0.5))
    else:
        roots = sorted(float(r) for r in rng.uniform(0.05, 0.95, 3))
        v, params = three_root_cell(roots), {"roots": roots}
    return v, iso, {"kind": kind, **params}


def _thin_sheet(rng):
    n, width = int(rng.integers(17, 41)), float(rng.uniform(0.25, 1.0))
    return volumes._thin_sheet(n, width), float(rng.uniform(0.2, 0.8)), {"n": n, "width": width}


def _quantised(rng):
    n, q = int(rng.integers(12, 41)), int(rng.choice([2, 4, 8]))
    v = np.round(q * data.blobs("cube", n=n).values.astype(np.float64))
    level = float(rng.integers(1, q))
    iso = level if rng.uniform() < 0.7 else level - 0.5  # mostly exactly at samples
    return v, iso, {"n": n, "q": q}


def _gaussians(rng):
    shape = tuple(int(s) for s in rng.integers(8, 29, 3))
    k, j, i = np.meshgrid(*(np.arange(s, dtype=np.float64) for s in shape), indexing="ij")
    size = np.array(shape[::-1], dtype=np.float64) - 1
    f = np.zeros(shape)
    for _ in range(6):
        c = rng.uniform(0.2, 0.8, 3) * size
        s = rng.uniform(0.12, 0.3) * size  # anisotropic widths, in cells
        f += np.exp(-0.5 * (((i - c[0]) / s[0]) ** 2 + ((j - c[1]) / s[1]) ** 2 + ((k - c[2]) / s[2]) ** 2))
    return f, _uniform_fraction(f, rng, 0.3, 0.9), {"shape": shape}


def _quadratic(rng):
    n = int(rng.integers(9, 34))
    axis = np.linspace(-1, 1, n)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    r = float(rng.uniform(0.2, 0.95))
    return x * x + y * y + z * z, r * r, {"n": n, "radius": r}


def _linear(rng):
    shape = tuple(int(s) for s in rng.integers(4, 17, 3))
    k, j, i = np.meshgrid(*(np.arange(s, dtype=np.float64) for s in shape), indexing="ij")
    a = rng.normal(size=3)
    v = a[0] * i + a[1] * j + a[2] * k + float(rng.normal())
    return v, _uniform_fraction(v, rng, 0.1, 0.9), {"shape": shape, "gradient": a.tolist()}


def _value_offset(rng):
    n, shift = int(rng.integers(12, 41)), float(10.0 ** rng.uniform(1, 4))
    base = data.blobs("cube", n=n).values.astype(np.float64)
    v = (base + shift).astype(np.float32)
    iso = shift + rng.uniform(0.15, 0.8) * float(base.max())
    return v, iso, {"n": n, "shift": shift}


def _non_finite(rng):
    if rng.uniform() < 0.5:
        n = int(rng.integers(12, 33))
        v = data.blobs("tetrahedron", n=n).values.astype(np.float64)
        params = {"base": "blobs", "n": n}
    else:
        shape = tuple(int(s) for s in rng.integers(3, 11, 3))
        v, params = rng.uniform(-1, 1, size=shape), {"base": "noise", "shape": shape}
    iso = _uniform_fraction(v, rng, 0.2, 0.8)
    fraction = float(rng.uniform(0.002, 0.03))
    bad = rng.uniform(size=v.shape) < fraction
    v[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
    return v, iso, {**params, "fraction": fraction}


@functools.lru_cache(maxsize=1)
def _stent_values() -> np.ndarray:
    return np.asarray(scans.stent().values, dtype=np.float32)


def _ct_stent(rng):
    full = _stent_values()
    metal = np.argwhere(full > scans.STENT_ISO)
    centre = metal[rng.integers(0, len(metal))]
    size = rng.integers(12, 41, 3)
    lo = np.clip(centre - size // 2, 0, np.array(full.shape) - size)
    v = full[lo[0]:lo[0] + size[0], lo[1]:lo[1] + size[1], lo[2]:lo[2] + size[2]]
    vmin, vmax = float(v.min()), float(v.max())
    iso = float(np.clip(scans.STENT_ISO * rng.uniform(0.6, 1.4), vmin + 0.05 * (vmax - vmin),
                        vmax - 0.05 * (vmax - vmin)))
    return v, iso, {"crop_zyx": lo.tolist(), "shape": [int(s) for s in size]}


#: name -> ``draw(rng) -> (values, iso, parameters)``, in case order.
VOLUME_FAMILIES: dict[str, Callable] = {
    "blobs": _blobs,
    "marschner_lobb": _marschner_lobb,
    "noise": _noise,
    "signs": _signs,
    "topology": _topology,
    "thin_sheet": _thin_sheet,
    "quantised": _quantised,
    "gaussians": _gaussians,
    "quadratic": _quadratic,
    "linear": _linear,
    "value_offset": _value_offset,
    "non_finite": _non_finite,
    "ct_stent": _ct_stent,
}

#: The ray families, in case order (those of bench/rays.py).
RAY_FAMILIES: tuple[str, ...] = tuple(rays.FAMILIES)


def _placement(rng) -> tuple[tuple, tuple]:
    """Random spacing and offset: dyadic (world <-> grid exact in float32) or arbitrary, anisotropic."""
    if rng.uniform() < 0.5:
        spacing = tuple(float(2.0 ** rng.integers(-3, 3)) for _ in range(3))
        offset = tuple(float(rng.integers(-80, 81) / 8) for _ in range(3))
    else:
        spacing = tuple(float(np.float32(2.0 ** rng.uniform(-3, 2))) for _ in range(3))
        offset = tuple(float(np.float32(rng.uniform(-20, 20))) for _ in range(3))
    return spacing, offset


# ---------------------------------------------------------------------------
# cases
# ---------------------------------------------------------------------------


@dataclass
class Case:
    """One volume and its rays (float64 arrays holding float32 numbers)."""

    seed: int
    index: int
    volume_family: str
    ray_family: str
    requested: int  # rays asked of the ray family
    volume: BenchVolume
    o: np.ndarray
    d: np.ndarray
    tmin: np.ndarray
    tmax: np.ndarray

    @property
    def n(self) -> int:
        return int(self.o.shape[0])


def _rng(seed: int, *names) -> np.random.Generator:
    from .run import _seed

    return np.random.default_rng(_seed(seed, "soak", *(str(n) for n in names)))


def families_of(index: int) -> tuple[str, str]:
    """(volume family, ray family) of case ``index``."""
    vols, fams = list(VOLUME_FAMILIES), RAY_FAMILIES
    v = index % len(vols)
    return vols[v], fams[(v + index // len(vols)) % len(fams)]


def case_volume(seed: int, index: int) -> BenchVolume:
    """The volume of case ``index`` (raises scans.DatasetUnavailable for ct_stent without visvis)."""
    family, _ = families_of(index)
    rng = _rng(seed, "volume", index)
    values, iso, params = VOLUME_FAMILIES[family](rng)
    spacing, offset = _placement(rng)
    values = np.ascontiguousarray(values, dtype=np.float32)
    return BenchVolume(f"{family}#{index}", values, spacing, offset, iso32(iso),
                       f"{family} {params}", group=family, extra={"params": params})


def _slabs(O, D, lo, hi, t0, t1) -> tuple[np.ndarray, np.ndarray]:
    """``[t0, t1]`` clipped to the box ``[lo, hi]`` (per axis, or per ray and axis): ``t0 > t1`` or
    infinite where the ray misses it."""
    lo, hi = np.broadcast_to(lo, O.shape), np.broadcast_to(hi, O.shape)
    t0, t1 = np.array(t0, dtype=np.float64), np.array(t1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            ta, tb = (lo[:, a] - O[:, a]) / D[:, a], (hi[:, a] - O[:, a]) / D[:, a]
            moving = D[:, a] != 0
            inside = (O[:, a] >= lo[:, a]) & (O[:, a] <= hi[:, a])
            t0 = np.maximum(t0, np.where(moving, np.minimum(ta, tb), np.where(inside, -np.inf, np.inf)))
            t1 = np.minimum(t1, np.where(moving, np.maximum(ta, tb), np.where(inside, np.inf, -np.inf)))
    return t0, t1


def _randomise(vol: BenchVolume, o, d, tmin, tmax, rng):
    """Scaled directions, [tmin, tmax] windows and tmin = -inf on random subsets of the rays."""
    n = o.shape[0]
    d = d.copy()
    scale = rng.uniform(size=n) < 1 / 8
    d[scale] = f32(d[scale] * 2.0 ** rng.uniform(-8, 8, (int(scale.sum()), 1)))
    tmin, tmax = tmin.copy(), tmax.copy()
    t0, t1 = _slabs(o, d, *vol.box, np.full(n, -np.inf), np.full(n, np.inf))
    through = np.isfinite(t0) & np.isfinite(t1) & (t1 > t0)
    window = through & (rng.uniform(size=n) < 1 / 4)
    length = (t1 - t0)[window]
    start = t0[window] + rng.uniform(-0.1, 0.9, length.size) * length
    tmin[window] = f32(start)
    tmax[window] = f32(start + rng.uniform(0.0, 1.2, length.size) * length)
    behind = ~window & (rng.uniform(size=n) < 1 / 16)
    tmin[behind] = -np.inf
    return d, tmin, tmax


def make_case(seed: int, index: int, n_rays: int) -> Case:
    """Case ``index`` of the soak with ``seed``, asking its ray family for ``n_rays`` rays (it may make
    fewer: grazing and near-tangent rays are constructed; never more)."""
    vol_family, ray_family = families_of(index)
    vol = case_volume(seed, index)
    rng = _rng(seed, "rays", index, n_rays)
    if ray_family == "camera":
        o, d, tmin, tmax = rays.camera(vol, n_rays, rng, distance=float(rng.uniform(1.3, 4.0)))
    else:
        o, d, tmin, tmax = rays.FAMILIES[ray_family](vol, n_rays, rng)
    o, d, tmin, tmax = o[:n_rays], d[:n_rays], tmin[:n_rays], tmax[:n_rays]
    d, tmin, tmax = _randomise(vol, o, d, tmin, tmax, rng)
    return Case(seed, index, vol_family, ray_family, n_rays, vol, o, d, tmin, tmax)


# ---------------------------------------------------------------------------
# well-conditioned rays
# ---------------------------------------------------------------------------


@dataclass
class Conditioning:
    """Result of :func:`conditioning` (arrays per ray)."""

    well: np.ndarray  # bool: the first hit is unchanged under every perturbation
    iso_stable: np.ndarray  # bool: ... under the iso perturbations
    origin_stable: np.ndarray  # bool: ... under the origin perturbations
    range_stable: np.ndarray  # bool: ... when the ends of the ray's range move
    proven: np.ndarray  # bool: proven stable without evaluating the perturbations
    shift_cells: np.ndarray  # largest |dt| (cells) of an evaluated perturbed hit (0 where proven / none)
    evaluations: int  # perturbed reference rays evaluated
    eta: float  # the iso perturbation
    eps: np.ndarray  # (N, 3) the grid-space origin perturbation per component


#: The 8 sign combinations of the origin perturbation.
_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def perturbation_sizes(ref: Reference, values, iso: float, k: int = K_ULPS) -> tuple[float, np.ndarray]:
    """``(eta, eps)``: the iso perturbation (``k`` ulps of ``max(|iso|, max |sample|)``) and the (N, 3)
    grid-space origin perturbation (``k`` ulps of ``max(|o_a|, n_a - 1)`` per component)."""
    _, vmax, _ = field_stats(values, iso)
    eta = float(k * ulp32(vmax))
    hi = np.array(ref.shape[::-1], dtype=np.float64) - 1.0
    eps = k * ulp32(np.maximum(np.abs(ref.origins_grid), hi))
    return eta, eps


def _slab_miss(O, D, tmin, tmax, lo, hi) -> np.ndarray:
    """Rays that clearly miss the box ``[lo, hi]`` (per ray and axis) within ``[tmin, tmax]``."""
    t0, t1 = _slabs(O, D, lo, hi, tmin, tmax)
    with np.errstate(invalid="ignore"):
        slack = 1e-9 * (np.abs(np.where(np.isfinite(t0), t0, 0)) + np.abs(np.where(np.isfinite(t1), t1, 0)))
        return (t0 == np.inf) | (t1 == -np.inf) | (t0 > t1 + slack)


def _proven(ref: Reference, values, iso: float, tmin, tmax, eta: float, eps: np.ndarray):
    """``(iso_ok, origin_ok)``: rays whose first hit provably stays within tolerance under every iso
    perturbation ``|diso| <= eta``, resp. every origin perturbation ``|do_a| <= eps_a`` (see the
    module docstring for the argument)."""
    n = ref.n_rays
    none = np.zeros(n, dtype=bool)
    if not np.all(np.isfinite(values)):
        return none, none.copy()
    _, vmax, G = field_stats(values, iso)
    O, D = ref.origins_grid, ref.directions_grid
    speed = np.linalg.norm(D, axis=1)
    hi = np.array(ref.shape[::-1], dtype=np.float64) - 1.0
    valid = np.isfinite(ref.t_enter)
    t1 = ref.t_first
    hit = np.isfinite(t1)
    f_enter, f_exit = np.abs(ref.f_enter), np.abs(ref.f_exit)
    ext_all = ref.min_extremum(None)

    def stable(M, M_end, dt, w):
        """Valid rays whose perturbed f - iso (moved by <= M inside, <= M_end in the end windows of
        half-width w) provably keeps its first crossing within dt (in t) of the reference's."""
        with np.errstate(invalid="ignore"):
            miss_ok = ~hit & (f_enter > M_end) & (f_exit > M_end) & (ext_all > M)
            a = np.where(hit, t1 - dt, 0.0)
            b = np.where(hit, t1 + dt, 0.0)
            ga = np.full(n, np.nan)
            gb = np.full(n, np.nan)
            h = hit & valid
            if h.any():
                for t, g in ((a, ga), (b, gb)):
                    p = np.clip(O[h] + t[h, None] * D[h], 0.0, hi)
                    g[h] = trilinear(values, p) - iso
            hit_ok = (hit & (ref.t_enter + w < a) & (b < ref.t_exit - w) & (f_enter > M_end)
                      & (ref.min_extremum(a) > M) & (np.abs(ga) > M) & (np.abs(gb) > M)
                      & ((ga >= 0) != (gb >= 0)))
        return valid & (miss_ok | hit_ok)

    margin = _ABS * max(vmax, 1e-300)
    iso_ok = ~valid | stable(eta * (1 + _REL) + margin, eta * (1 + _REL) + margin,
                             STABLE_CELLS / speed * (1 - _REL), 0.0)

    e2 = np.linalg.norm(eps, axis=1)
    moving = D != 0
    with np.errstate(divide="ignore"):
        w = np.max(np.where(moving, eps / np.abs(D), 0.0), axis=1) * (1 + _REL)
    # a ray along an axis must stay inside (or outside) the slabs it runs in
    clear = np.all(moving | ((O > eps * (1 + _REL)) & (O < hi - eps * (1 + _REL))), axis=1)
    M_o = G * e2 * (1 + _REL) + margin
    M_end = G * (e2 + w * speed) * (1 + _REL) + margin
    origin_ok = clear & stable(M_o, M_end, (STABLE_CELLS + AMPLIFY * e2) / speed * (1 - _REL), w)
    origin_ok |= ~valid & _slab_miss(O, D, tmin, tmax, -2 * eps, hi + 2 * eps)
    return iso_ok, origin_ok


def _first_hits(values, iso, O, D, tmin, tmax) -> tuple[np.ndarray, np.ndarray]:
    """First crossing and ``f - iso`` at the start of the range, of grid-space rays."""
    ref = reference_crossings(values, iso, O, D, 1.0, 0.0, tmin, tmax)
    return ref.t_first, ref.f_enter


def _range_stable(ref: Reference, values, k: int) -> np.ndarray:
    """The range perturbation, read off the base reference (no evaluation): the ends of the range
    moved by ``+-k`` ulps of t keep the first hit iff no crossing lies that close inside an end
    (the crossings of a sub-range are a subset) and, to first order, ``f - iso`` keeps its sign at
    the start (and at the exit of a miss): ``|f| > |df/dt| k ulp32(t)`` there."""
    t1 = ref.t_first
    w_in, w_out = k * ulp32(ref.t_enter), k * ulp32(ref.t_exit)
    speed = np.linalg.norm(ref.directions_grid, axis=1)
    with np.errstate(invalid="ignore"):
        slope_in = _end_slope(ref, values, ref.t_enter) * speed
        slope_out = _end_slope(ref, values, ref.t_exit) * speed
        hit = np.isfinite(t1)
        inward = ~hit | ((t1 - ref.t_enter > w_in) & (ref.t_exit - t1 > w_out))
        start = ~np.isfinite(ref.f_enter) | (np.abs(ref.f_enter) > slope_in * w_in)
        end = hit | ~np.isfinite(ref.f_exit) | (np.abs(ref.f_exit) > slope_out * w_out)
    return inward & start & end


def conditioning(ref: Reference, values, iso: float, tmin, tmax, k: int = K_ULPS,
                 shortcut: bool = True) -> Conditioning:
    """Which rays of ``ref`` are well-conditioned (module docstring).

    ``ref`` must come from what the kernel is given (float32 rays, samples,
    ``iso32(iso)``) with these ``tmin``/``tmax``. ``shortcut=False`` evaluates
    every perturbation of every ray (for checking the proof).
    """
    values = np.asarray(values)
    n = ref.n_rays
    tmin = np.broadcast_to(np.asarray(tmin, dtype=np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,))
    eta, eps = perturbation_sizes(ref, values, iso, k)
    if shortcut:
        iso_ok, origin_ok = _proven(ref, values, iso, tmin, tmax, eta, eps)
    else:
        iso_ok, origin_ok = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    range_stable = _range_stable(ref, values, k)
    O, D = ref.origins_grid, ref.directions_grid
    speed = np.linalg.norm(D, axis=1)
    t0 = ref.t_first
    inside0 = ref.f_enter >= 0
    iso_stable, origin_stable = np.ones(n, dtype=bool), np.ones(n, dtype=bool)
    shift = np.zeros(n)
    evaluations = 0

    def compare(rows, t, tol, stable):
        nonlocal evaluations
        evaluations += rows.size
        same = np.isfinite(t) == np.isfinite(t0[rows])
        both = np.isfinite(t) & np.isfinite(t0[rows])
        dt = np.where(both, np.abs(t - np.where(both, t0[rows], 0.0)) * speed[rows], 0.0)
        stable[rows] &= same & (dt <= tol)
        shift[rows] = np.maximum(shift[rows], np.where(same, dt, np.inf))

    rows = np.nonzero(~iso_ok)[0]
    if rows.size:
        for sign in (-1.0, 1.0):
            t, f_enter = _first_hits(values, iso + sign * eta, O[rows], D[rows], tmin[rows], tmax[rows])
            compare(rows, t, STABLE_CELLS, iso_stable)
            # a ray lying in the surface (f - iso = 0 all along) has no crossing, whichever
            # side the iso value moves to: only its start flips from inside to outside
            both = np.isfinite(f_enter) & np.isfinite(ref.f_enter[rows])
            iso_stable[rows] &= ~both | ((f_enter >= 0) == inside0[rows])
    rows = np.nonzero(~origin_ok)[0]
    if rows.size:
        tol = STABLE_CELLS + AMPLIFY * np.linalg.norm(eps[rows], axis=1)
        for corner in _CORNERS:
            t, _ = _first_hits(values, iso, O[rows] + corner * eps[rows], D[rows], tmin[rows], tmax[rows])
            compare(rows, t, tol, origin_stable)
    return Conditioning(well=iso_stable & origin_stable & range_stable, iso_stable=iso_stable,
                        origin_stable=origin_stable, range_stable=range_stable,
                        proven=iso_ok & origin_ok & range_stable, shift_cells=shift, evaluations=evaluations,
                        eta=eta, eps=eps)


# ---------------------------------------------------------------------------
# one case
# ---------------------------------------------------------------------------


@dataclass
class CaseResult:
    """Per-ray outcome of one case."""

    case: Case
    t_ours: np.ndarray
    t_ref: np.ndarray
    dt: np.ndarray  # cells, nan where not both hit
    tol: np.ndarray  # the accuracy tests' per-ray |dt| tolerance (cells)
    cond: Conditioning
    excluded: np.ndarray  # near_tangent's exclusion (for comparison)
    fn: np.ndarray
    fp: np.ndarray
    wrong: np.ndarray
    over_tol: np.ndarray
    outside: np.ndarray
    on_surface: np.ndarray  # f - iso is exactly 0 where the range starts (e.g. a plateau of quantised data)
    kernel_s: float
    reference_s: float
    conditioning_s: float

    @property
    def failed(self) -> np.ndarray:
        return self.fn | self.fp | self.wrong | self.over_tol | self.outside


def run_case(case: Case, shortcut: bool = True) -> CaseResult:
    """Trace ``case`` with ours and the reference; classify and score every ray."""
    from .run import Config, MethodRunner, _timed
    from .common import sync

    vol = case.volume
    runner = MethodRunner(Config("interval", {}, "method"), vol)
    args = runner.prepare(vol, case.o, case.d, case.tmin, case.tmax)
    hit, values = runner.trace(args)  # compiles; these hits are scored
    sync(values)
    t_ours = runner.hit_t(hit, None)
    kernel_s = _timed(runner, args, False)
    del runner, hit, values, args

    start = time.perf_counter()
    iso = iso32(vol.iso)
    ref = reference_crossings(vol.values, iso, case.o, case.d, vol.spacing, vol.offset, case.tmin, case.tmax)
    tangency = near_tangent(ref, vol.values, iso)
    reference_s = time.perf_counter() - start
    start = time.perf_counter()
    cond = conditioning(ref, vol.values, iso, case.tmin, case.tmax, shortcut=shortcut)
    conditioning_s = time.perf_counter() - start

    t_ours = np.where(np.isnan(t_ours), np.inf, t_ours)
    t_ref = ref.t_first
    hr, hk = np.isfinite(t_ref), np.isfinite(t_ours)
    both = hr & hk
    speed = np.linalg.norm(ref.directions_grid, axis=1)
    dt = np.full(ref.n_rays, np.nan)
    dt[both] = np.abs(t_ours[both] - t_ref[both]) * speed[both]
    with np.errstate(divide="ignore", invalid="ignore"):
        tol = 1e-3 + 4 * ulp32(t_ref) * speed + np.nan_to_num(tangency.noise_f / ref.slope_first_cells, nan=np.inf)
        wrong = both & cond.well & (dt > metrics.WRONG_CELLS)
        over_tol = both & cond.well & ~wrong & (dt > tol)
    return CaseResult(
        case=case, t_ours=t_ours, t_ref=t_ref, dt=dt, tol=tol, cond=cond, excluded=tangency.excluded,
        fn=hr & ~hk & cond.well, fp=hk & ~hr & cond.well, wrong=wrong, over_tol=over_tol,
        outside=hk & ((t_ours < case.tmin) | (t_ours > case.tmax)), on_surface=ref.f_enter == 0,
        kernel_s=kernel_s, reference_s=reference_s, conditioning_s=conditioning_s,
    )


# ---------------------------------------------------------------------------
# tallies
# ---------------------------------------------------------------------------

class LogHistogram:
    """Non-negative values in log bins (100 per decade, 1e-16 .. 1e2; zeros apart): quantiles to
    2.3 %, the exact max, in bounded memory however many values."""

    EDGES = 10.0 ** np.linspace(-16, 2, 18 * 100 + 1)

    def __init__(self) -> None:
        self.counts = np.zeros(self.EDGES.size + 1, dtype=np.int64)  # bin i: (EDGES[i-1], EDGES[i]]
        self.zeros = 0
        self.max: float | None = None

    @property
    def n(self) -> int:
        return self.zeros + int(self.counts.sum())

    def add(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=np.float64)
        if values.size == 0:
            return
        self.zeros += int((values == 0).sum())
        self.counts += np.bincount(np.searchsorted(self.EDGES, values[values > 0]), minlength=self.counts.size)
        self.max = max(self.max or 0.0, float(values.max()))

    def quantile(self, q: float) -> float | None:
        """The ``q``-quantile (0..1): the geometric centre of its bin, at most the max; None if empty."""
        if self.n == 0:
            return None
        rank = q * self.n
        if rank <= self.zeros:
            return 0.0
        i = int(np.searchsorted(np.cumsum(self.counts), rank - self.zeros))
        hi = self.EDGES[min(i, self.EDGES.size - 1)]
        centre = float(np.sqrt(self.EDGES[i - 1] * hi)) if i > 0 else float(hi)
        return min(centre, self.max)


_COUNTS = ("rays", "well", "proven", "near_tangent", "well_but_near_tangent", "ill_not_near_tangent",
           "ref_hits", "hits", "fn", "fp", "wrong", "over_tol", "outside", "ill_fn", "ill_fp", "ill_wrong",
           "on_surface", "on_surface_fp", "evaluations", "cases")


@dataclass
class Tally:
    """Counts and the |dt| histogram of some cases."""

    counts: dict = field(default_factory=lambda: dict.fromkeys(_COUNTS, 0))
    dt: LogHistogram = field(default_factory=LogHistogram)
    kernel_s: float = 0.0
    reference_s: float = 0.0
    conditioning_s: float = 0.0

    def add(self, r: CaseResult) -> None:
        c, well = self.counts, r.cond.well
        hr, hk = np.isfinite(r.t_ref), np.isfinite(r.t_ours)
        both = hr & hk
        with np.errstate(invalid="ignore"):
            far_off = both & (r.dt > metrics.WRONG_CELLS)
        for key, value in (
            ("rays", r.case.n), ("well", well.sum()), ("proven", r.cond.proven.sum()),
            ("near_tangent", r.excluded.sum()), ("well_but_near_tangent", (well & r.excluded).sum()),
            ("ill_not_near_tangent", (~well & ~r.excluded).sum()), ("ref_hits", (hr & well).sum()),
            ("hits", (hk & well).sum()), ("fn", r.fn.sum()), ("fp", r.fp.sum()), ("wrong", r.wrong.sum()),
            ("over_tol", r.over_tol.sum()), ("outside", r.outside.sum()),
            ("ill_fn", (hr & ~hk & ~well).sum()), ("ill_fp", (hk & ~hr & ~well).sum()),
            ("ill_wrong", (far_off & ~well).sum()), ("on_surface", r.on_surface.sum()),
            ("on_surface_fp", (r.on_surface & hk & ~hr).sum()), ("evaluations", r.cond.evaluations), ("cases", 1),
        ):
            c[key] += int(value)
        self.dt.add(r.dt[both & well])
        self.kernel_s += r.kernel_s
        self.reference_s += r.reference_s
        self.conditioning_s += r.conditioning_s

    def record(self) -> dict:
        c = dict(self.counts)
        c["failures"] = c["fn"] + c["fp"] + c["wrong"] + c["over_tol"] + c["outside"]
        c["well_fraction"] = c["well"] / c["rays"] if c["rays"] else None
        c["proven_fraction"] = c["proven"] / c["rays"] if c["rays"] else None
        c["median_dt"] = self.dt.quantile(0.5)
        c["p99_dt"] = self.dt.quantile(0.99)
        c["max_dt"] = self.dt.max
        c["kernel_s"] = self.kernel_s
        c["mrays_per_s"] = c["rays"] / self.kernel_s / 1e6 if self.kernel_s > 0 else None
        c["reference_s"] = self.reference_s
        c["conditioning_s"] = self.conditioning_s
        return c


def _failure_records(r: CaseResult, limit: int) -> list[dict]:
    out = []
    case, vol = r.case, r.case.volume
    for i in np.nonzero(r.failed)[0][:limit]:
        kinds = [k for k in ("fn", "fp", "wrong", "over_tol", "outside") if getattr(r, k)[i]]
        out.append({
            "seed": case.seed, "case": case.index, "requested": case.requested, "ray": int(i),
            "volume_family": case.volume_family, "ray_family": case.ray_family, "kind": kinds,
            "origin": case.o[i].tolist(), "direction": case.d[i].tolist(),
            "tmin": float(case.tmin[i]), "tmax": float(case.tmax[i]),
            "iso": vol.iso, "shape_zyx": list(vol.shape), "spacing": list(vol.spacing), "offset": list(vol.offset),
            "params": vol.extra.get("params"),
            "t_ours": float(r.t_ours[i]), "t_ref": float(r.t_ref[i]),
            "dt_cells": None if np.isnan(r.dt[i]) else float(r.dt[i]), "tol_cells": float(r.tol[i]),
            "proven": bool(r.cond.proven[i]), "perturbed_shift_cells": float(r.cond.shift_cells[i]),
            "near_tangent": bool(r.excluded[i]),
        })
    return out


# ---------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------


def case_rays_for(n_rays: int) -> int:
    """Rays per case for a budget of ``n_rays``: enough cases to pair every volume family with every
    ray family once, within [MIN_CASE_RAYS, MAX_CASE_RAYS]."""
    pairs = len(VOLUME_FAMILIES) * len(RAY_FAMILIES)
    return int(min(MAX_CASE_RAYS, max(MIN_CASE_RAYS, -(-n_rays // pairs))))


def run_soak(n_rays: int, seed: int = 0, out: str | os.PathLike | None = None, case_rays: int | None = None,
             progress: bool = True, stream=None, shortcut: bool = True) -> dict:
    """Trace ``n_rays`` rays of random cases; return the results dict (written to ``out`` if given).

    ``case_rays``: rays asked per case (default :func:`case_rays_for`).
    ``results["total"]["failures"]`` counts the well-conditioned rays that failed.
    """
    import mitsuba_trilinear  # noqa: F401  (selects the variant)

    from ..checks import as_int

    try:
        n_rays = as_int(n_rays, "rays", minimum=1)
        seed = as_int(seed, "seed", minimum=0)
        case_rays = case_rays_for(n_rays) if case_rays is None else as_int(case_rays, "case rays", minimum=1)
    except ValueError as exc:
        raise BenchError(str(exc)) from None
    started = time.perf_counter()
    bar = Progress("soak", "rays", n_rays, stream=stream, show=None if progress else False, lines=True)
    total = Tally()
    by_volume = {name: Tally() for name in VOLUME_FAMILIES}
    by_rays = {name: Tally() for name in RAY_FAMILIES}
    failures: list[dict] = []
    failed_cases: dict[int, np.ndarray] = {}
    cases: list[dict] = []
    notes: list[str] = []
    unavailable: set[str] = set()
    done, index, idle = 0, 0, 0
    while done < n_rays:
        vol_family, ray_family = families_of(index)
        if vol_family in unavailable:
            index += 1
            continue
        try:
            case = make_case(seed, index, min(case_rays, n_rays - done))
        except scans.DatasetUnavailable as exc:
            unavailable.add(vol_family)
            notes.append(f"volume family {vol_family} skipped: {exc}")
            if len(unavailable) == len(VOLUME_FAMILIES):
                raise BenchError("no volume family could be built: " + "; ".join(notes)) from None
            index += 1
            continue
        index += 1
        if case.n == 0:
            notes.append(f"case {case.index} ({vol_family} / {ray_family}): no rays could be constructed")
            idle += 1
            if idle > 4 * len(VOLUME_FAMILIES) * len(RAY_FAMILIES):
                raise BenchError("no rays could be constructed for many cases in a row")
            continue
        idle = 0
        result = run_case(case, shortcut=shortcut)
        for tally in (total, by_volume[vol_family], by_rays[ray_family]):
            tally.add(result)
        bad = int(result.failed.sum())
        if bad:
            failures += _failure_records(result, MAX_SAVED_FAILURES - len(failures))
            if len(failed_cases) < 20:
                failed_cases[case.index] = case.volume.values
        cases.append({
            "case": case.index, "volume_family": vol_family, "ray_family": ray_family, "rays": case.n,
            "requested": case.requested, "shape_zyx": list(case.volume.shape), "spacing": list(case.volume.spacing),
            "offset": list(case.volume.offset), "iso": case.volume.iso, "params": case.volume.extra.get("params"),
            "well": int(result.cond.well.sum()), "proven": int(result.cond.proven.sum()), "failures": bad,
            "kernel_s": result.kernel_s, "reference_s": result.reference_s,
            "conditioning_s": result.conditioning_s,
        })
        done += case.n
        bar.update(done, f"{duration(bar.elapsed)}, case {case.index}: {vol_family} / {ray_family} ({case.n} rays)"
                   + (f", {bad} FAILED" if bad else ""))
    bar.close()
    elapsed = time.perf_counter() - started
    results = {
        "machine": machine_info(),
        "settings": {
            "rays": n_rays, "seed": seed, "case_rays": case_rays, "cases": len(cases), "k_ulps": K_ULPS,
            "stable_cells": STABLE_CELLS, "amplify": AMPLIFY, "wrong_cells": metrics.WRONG_CELLS,
            "shortcut": shortcut, "elapsed_s": elapsed,
            "kernel": "Isosurface.intersect_kernel, method interval (defaults), on grid-space float32 rays "
                      "(bench.run.MethodRunner, as the accuracy bench)",
            "volume_families": list(VOLUME_FAMILIES), "ray_families": list(RAY_FAMILIES),
        },
        "notes": notes,
        "total": total.record(),
        "by_volume_family": {k: v.record() for k, v in by_volume.items() if v.counts["rays"]},
        "by_ray_family": {k: v.record() for k, v in by_rays.items() if v.counts["rays"]},
        "failures_total": total.record()["failures"],
        "failures": failures,
        "cases": cases,
    }
    if out is not None:
        write_outputs(Path(out), results, failed_cases)
    return results


# ---------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------


def write_outputs(out: Path, results: dict, failed_cases: dict | None = None) -> list[Path]:
    """``soak.json``, ``soak.md`` and, with failures, ``soak_failures.npz`` (samples of the failing
    cases, ``case_<index>``), written as one set."""
    files = {"soak.json": json_bytes(results), "soak.md": markdown(results).encode()}
    if failed_cases:
        buf = io.BytesIO()
        np.savez_compressed(buf, **{f"case_{i}": v for i, v in failed_cases.items()})
        files["soak_failures.npz"] = buf.getvalue()
    return write_results(out, files)


def _f(v, fmt="{:.3g}") -> str:
    return "-" if v is None else fmt.format(v)


def _row(name: str, r: dict) -> str:
    return (f"| {name} | {r['rays']} | {_f(r['well_fraction'], '{:.2%}')} | {_f(r['proven_fraction'], '{:.1%}')} "
            f"| {r['ref_hits']} | {r['fn']} | {r['fp']} | {r['wrong']} | {r['over_tol']} | {r['outside']} "
            f"| {_f(r['median_dt'])} | {_f(r['p99_dt'])} | {_f(r['max_dt'])} | {_f(r['mrays_per_s'], '{:.2f}')} "
            f"| {r['ill_fn']}/{r['ill_fp']}/{r['ill_wrong']} | {r['near_tangent']} / {r['ill_not_near_tangent']} |")


_HEADER = ["| family | rays | well-cond. | proven | ref hits | fn | fp | wrong | over tol | outside "
           "| median dt | p99 dt | max dt | Mrays/s | ill-cond. fn/fp/wrong | near_tangent / ill-cond. not |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]


def markdown(results: dict) -> str:
    """The soak's tables (total, per volume family, per ray family) and the failing rays."""
    m, s, t = results["machine"], results["settings"], results["total"]
    verdict = ("**PASS**: no well-conditioned ray failed" if t["failures"] == 0 else
               f"**FAIL**: {t['failures']} well-conditioned rays failed (listed below; samples in soak_failures.npz)")
    lines = [
        "# Soak: random volumes and rays against the float64 reference",
        "",
        f"Machine: {machine_label(m)}, {m['cores']} cores ({m.get('usable_cores')} usable, drjit threads "
        f"{m.get('drjit_threads', '?')}), {m['platform']}; variant `{m['variant']}`; "
        + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v) + f"; {m['date']}.",
        "",
        f"Run: {s['rays']} rays in {s['cases']} cases (up to {s['case_rays']} rays each), seed {s['seed']}, "
        f"{s['elapsed_s']:.0f} s (ours {t['kernel_s']:.1f} s, reference {t['reference_s']:.0f} s, "
        f"conditioning {t['conditioning_s']:.0f} s, {t['evaluations']} perturbed reference rays). Ours: {s['kernel']}.",
        "",
        verdict + ".",
        "",
        f"Well-conditioned: the reference's first hit (hit/miss, and t within {s['stable_cells']:g} cells "
        f"+ {s['amplify']:g} x the origin's move) is unchanged when the iso value moves by +-{s['k_ulps']} "
        f"float32 ulps of max(|iso|, max|sample|) (the ray's start staying inside or outside), the grid-space "
        f"origin by +-{s['k_ulps']} ulps of max(|o|, n - 1) per component (8 corners), and the ends of its range "
        f"by +-{s['k_ulps']} ulps of t; 'proven': shown stable without evaluating perturbed references. "
        f"On well-conditioned rays: fn = missed, fp = invented, wrong = |dt| > {s['wrong_cells']:g} cell, "
        "over tol = |dt| above the accuracy tests' per-ray tolerance; outside = a hit outside [tmin, tmax] (any ray). "
        "|dt| in cells over well-conditioned rays where both hit (median, p99 from a 2.3 % log histogram). "
        "Mrays/s: one timed drjit-level call per case (at most a few thousand rays, so the per-call tracing "
        "weighs heavily; `bench --perf` measures throughput). Last columns: what ours did on ill-conditioned "
        "rays, and near_tangent's exclusions / ill-conditioned rays it does not exclude.",
        "",
    ]
    lines += notes_markdown(results["notes"])
    lines += ["## Total", ""] + _HEADER + [_row("all", t), ""]
    lines += [f"Rays whose range starts exactly on the iso value (f - iso = 0 there, as on the plateaus of quantised "
              f"data; ill-conditioned by the definition): {t['on_surface']}; on {t['on_surface_fp']} of them ours "
              "reports a hit where the reference sees no sign change (for ours a zero counts as a crossing).", ""]
    lines += ["## By volume family", ""] + _HEADER
    lines += [_row(k, v) for k, v in results["by_volume_family"].items()] + [""]
    lines += ["## By ray family", ""] + _HEADER
    lines += [_row(k, v) for k, v in results["by_ray_family"].items()] + [""]
    if results["failures"]:
        lines += [f"## Failing rays (first {min(len(results['failures']), 30)} of {results['failures_total']})", "",
                  "| case | volume | rays | ray | kind | iso | origin | direction | tmin, tmax | t ours | t ref | dt cells |",
                  "|---:|---|---|---:|---|---:|---|---|---|---:|---:|---:|"]
        for f in results["failures"][:30]:
            lines.append(
                f"| {f['case']} | {f['volume_family']} | {f['ray_family']} | {f['ray']} | {','.join(f['kind'])} "
                f"| {f['iso']!r} | {f['origin']} | {f['direction']} | {f['tmin']!r}, {f['tmax']!r} "
                f"| {f['t_ours']!r} | {f['t_ref']!r} | {_f(f['dt_cells'])} |")
        lines += ["", f"Reproduce: `mitsuba_trilinear.bench.soak.make_case(seed, case, requested)` rebuilds a case "
                  "(seed, requested in soak.json)."]
    return "\n".join(lines) + "\n"
