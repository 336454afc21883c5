"""Accuracy of the isosurface kernel against the float64 reference in ``reference.py``.

Metrics (per case, against the reference's first crossing ``t_ref``):

* missed  (FN): the reference hits, the kernel misses;
* invented (FP): the kernel hits, the reference has no crossing;
* wrong: both hit but ``|dt|`` > 0.5 cell, where ``|dt|`` is measured in grid
  (cell) units, ``|t_kernel - t_ref| * |d / spacing|``;
* median and max ``|dt|`` in cells.

Near-tangent exclusion (the only rays left out of the checks)
--------------------------------------------------------------
The reference is fed what the kernel is given: float32-rounded world origins,
directions, tmin/tmax, float32 samples and the float32 iso value. The kernel
works in float32, so a ray that comes within float32 noise of touching the
surface may legitimately go either way. With

* ``range``  = max - min of the finite samples,
* ``G``      = an upper bound of |grad f| in cell units over the grid,
* ``pos``    = 2^-24 * |o_grid| + 4 * 2^-24 * max(n), the float32 position error of
  the ray in cells: one rounding of the world->grid origin (it grows for far
  origins; dropped where the float64 conversion is exact in float32) plus a few ulps of
  grid-sized coordinates once the ray is re-based at the box entry,
* ``tau``    = 1e-5 * range + G * pos + 2 * 2^-24 * max(|f|, |iso|) (the last term:
  float32 rounding of ``sample - iso``),

a ray is excluded when the reference finds a local extremum of ``f - iso``
along it (interior critical point of a cell's cubic, or a kink at a cell face
where the directional derivative changes sign) with ``|f - iso| < tau``
anywhere before its second crossing (so tangencies that could create, remove
or swap the first crossing are caught), or when ``|f - iso| < tau`` at the
ends of the clipped range, or when the first crossing lies within 4 float32
ulps of ``t`` of those ends (a crossing within noise of the box face or of
tmin/tmax; for origins 1000 grid sizes away 4 ulps of t are ~1e-3 cells).
Every test asserts that the excluded fraction is small.

Tolerances for non-excluded rays: no FN/FP/wrong; ``median |dt| <= max(1e-5,
2 * median ulp32(t) in cells)``; per ray ``|dt| <= 1e-3 + 4 ulp32(t) (in cells)
+ noise_f / |f'|`` where ``noise_f = 8 * 2^-24 * max|f| + G * pos`` is the
float32 noise of ``f`` and ``|f'|`` the reference slope at the crossing in
cells (the float32 resolution of the root itself).
"""

from __future__ import annotations

import numpy as np
import pytest

from mitsuba_trilinear.bench.soak import three_root_cell
from mitsuba_trilinear.grid.reference import (
    EPS32,
    f32,
    field_stats,
    iso32,
    reference_crossings,
    trilinear,
    trilinear_gradient,
    ulp32,
)
from tests.helpers.accuracy import Comparison, check, compare



# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_unit(rng, n) -> np.ndarray:
    return unit(rng.normal(size=(n, 3)))


def world_box(shape, spacing, offset):
    nz, ny, nx = shape
    lo = np.asarray(offset, dtype=np.float64)
    hi = lo + (np.array([nx, ny, nz]) - 1) * np.asarray(spacing, dtype=np.float64)
    return lo, hi


def camera_rays(lo, hi, rng, n_cams=4, res=48, distance=2.5):
    """Pinhole cameras on a sphere around the box, looking at its centre, covering it."""
    centre = 0.5 * (lo + hi)
    radius = 0.5 * np.linalg.norm(hi - lo)
    tan_half = np.tan(np.arcsin(1.0 / distance)) * 1.05
    origins, directions = [], []
    for w in random_unit(rng, n_cams):
        eye = centre + distance * radius * w
        fwd = -w
        up = unit(np.cross(fwd, random_unit(rng, 1)[0]))
        right = np.cross(fwd, up)
        px = (np.arange(res) + rng.uniform(size=res)) / res * 2 - 1
        py = (np.arange(res) + rng.uniform(size=res)) / res * 2 - 1
        X, Y = np.meshgrid(px * tan_half, py * tan_half)
        d = fwd + X.reshape(-1, 1) * right + Y.reshape(-1, 1) * up
        origins.append(np.repeat(eye[None], d.shape[0], axis=0))
        directions.append(unit(d))
    return f32(np.concatenate(origins)), f32(np.concatenate(directions))


def random_rays(lo, hi, rng, n, inside_fraction=0.3, spread=1.5):
    """Origins around (and some inside) the box, aimed at random points in the box."""
    centre = 0.5 * (lo + hi)
    size = hi - lo
    n_in = int(n * inside_fraction)
    o_in = lo + rng.uniform(size=(n_in, 3)) * size
    o_out = centre + spread * np.linalg.norm(size) * random_unit(rng, n - n_in)
    o = np.concatenate([o_in, o_out])
    target = lo + rng.uniform(size=(n, 3)) * size
    d = target - o
    d[:n_in] = random_unit(rng, n_in)  # inside: any direction
    return f32(o), f32(unit(d))




def kernel_methods(mt):
    """Methods held to the accuracy requirements: only ``interval`` guarantees the
    first crossing; the other methods' failures are measured by the bench and
    reproduced in tests/test_stability.py."""
    return ("interval",)


def run_case(mt, name, values, iso, o, d, spacing=(1, 1, 1), offset=(0, 0, 0), tmin=0.0, tmax=np.inf,
             max_excluded=0.01, min_checked=50, options=None, ref=None, median_with_cond=False):
    """Trace with every method, compare with the reference, assert; return the comparisons."""
    options = options or {}
    if ref is None:
        ref = reference_crossings(values, iso32(iso), o, d, spacing, offset, tmin, tmax)
    out = []
    for method in kernel_methods(mt):
        surf = mt.Isosurface(values, iso, spacing=spacing, offset=offset, method=method, **options)
        hits = surf.intersect(o, d, tmin=tmin, tmax=tmax)
        cmp = compare(f"{name} method={method}", hits, ref, values, iso, o, d, tmin, tmax)
        cmp.extra["hits"] = hits
        cmp.median_with_cond = median_with_cond
        check(cmp, max_excluded, min_checked)
        check_cells(cmp, hits, ref)
        out.append(cmp)
    return ref, out


def check_cells(cmp: Comparison, hits, ref):
    """Where the hit is clearly inside one cell, the kernel's cell index must be the reference's."""
    m = cmp.checked
    if not m.any():
        return
    p = ref.point_grid(np.where(m, cmp.t_ref, 0.0))
    frac = p - np.floor(p)
    face_dist = np.min(np.minimum(frac, 1 - frac), axis=1)
    clear = m & (face_dist > 1e-3 + cmp.tol)
    cell_k = np.asarray(hits.cell)
    bad = clear & (cell_k != ref.cell_first)
    assert not bad.any(), (
        f"[{cmp.name}] {int(bad.sum())} hits report a different cell than the reference\n"
        + cmp.rays(bad)
    )
    miss = ~np.isfinite(cmp.t_ker)
    assert np.all(cell_k[miss] == -1), f"[{cmp.name}] misses must report cell -1"
    # the reported cell + local coordinates are the point o + t d of the reported t
    hk = ~miss
    _, ny, nx = ref.shape
    c = cell_k[hk]
    ijk = np.stack([c % (nx - 1), (c // (nx - 1)) % (ny - 1), c // ((nx - 1) * (ny - 1))], axis=1)
    local = np.asarray(hits.local, dtype=np.float64)[hk]
    assert np.all((local >= 0) & (local <= 1)), f"[{cmp.name}] local coordinates outside [0, 1]"
    p_k = ref.origins_grid[hk] + cmp.t_ker[hk, None] * ref.directions_grid[hk]
    speed = np.linalg.norm(ref.directions_grid[hk], axis=1)
    slack = 1e-4 + 8 * ulp32(cmp.t_ker[hk]) * speed + 8 * EPS32 * np.linalg.norm(ref.origins_grid[hk], axis=1)
    err = np.max(np.abs(ijk + local - p_k), axis=1)
    assert np.all(err <= slack), (
        f"[{cmp.name}] cell + local differs from o + t d by up to {err.max():.3g} cells\n"
        + cmp.rays(np.isin(np.arange(cmp.n), np.nonzero(hk)[0][err > slack]))
    )


# ---------------------------------------------------------------------------
# test fields
# ---------------------------------------------------------------------------


def random_volume(seed, shape=(6, 6, 6)):
    return np.random.default_rng(seed).uniform(-1, 1, size=shape).astype(np.float32)


def gaussian_field(shape, spacing, offset, seed):
    """A smooth sum of Gaussians, sampled on a (possibly anisotropic) grid."""
    rng = np.random.default_rng(seed)
    lo, hi = world_box(shape, spacing, offset)
    nz, ny, nx = shape
    x = offset[0] + np.arange(nx) * spacing[0]
    y = offset[1] + np.arange(ny) * spacing[1]
    z = offset[2] + np.arange(nz) * spacing[2]
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    f = np.zeros(shape)
    for _ in range(6):
        c = lo + rng.uniform(0.2, 0.8, 3) * (hi - lo)
        s = rng.uniform(0.12, 0.3) * np.min(hi - lo)
        f += np.exp(-(((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2) / (2 * s * s)))
    return f.astype(np.float32)


# ===========================================================================
# 1. The reference itself
# ===========================================================================


def dense_crossings(values, iso, o_g, d_g, t0, t1, steps=100_001):
    """Sign changes of the trilinear interpolant sampled densely along one grid-space ray."""
    ts = np.linspace(t0, t1, steps)
    g = o_g + ts[:, None] * d_g
    shape = np.asarray(values).shape
    g = np.clip(g, 0, np.array([shape[2], shape[1], shape[0]]) - 1)
    f = trilinear(values, g) - iso
    idx = np.nonzero((f[:-1] >= 0) != (f[1:] >= 0))[0]
    return 0.5 * (ts[idx] + ts[idx + 1]), ts[1] - ts[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reference_matches_dense_sampling(seed):
    rng = np.random.default_rng(100 + seed)
    values = random_volume(seed).astype(np.float64)
    n = 120
    o = rng.uniform(-2, 7, size=(n, 3))
    o[:30] = rng.uniform(0, 5, size=(30, 3))  # some origins inside
    d = rng.uniform(0, 5, size=(n, 3)) - o
    d[:10, rng.integers(0, 3)] = 0.0  # zero direction components
    # rays through lattice corners and along grid lines (exact in float64)
    d[10:20] = rng.integers(-2, 3, size=(10, 3)) + 0.0
    d[10:20][np.all(d[10:20] == 0, axis=1)] = (1.0, 1.0, 1.0)
    o[10:20] = rng.integers(1, 5, size=(10, 3)) - 3.0 * d[10:20]
    o[20:25] = (rng.integers(0, 6), rng.integers(0, 6), -1.0)
    d[20:25] = (0.0, 0.0, 1.0)
    ref = reference_crossings(values, 0.0, o, d)
    checked = 0
    for r in range(n):
        if not np.isfinite(ref.t_enter[r]):
            continue
        if np.any(np.abs(ref.ext_f[ref.ext_ray == r]) < 1e-6):
            continue  # two crossings closer than the dense step could merge
        dense, step = dense_crossings(values, 0.0, o[r], d[r], ref.t_enter[r], ref.t_exit[r])
        mine = ref.crossings(r)
        assert len(mine) == len(dense), f"ray {r}: reference {mine} vs dense sampling {dense}"
        if len(mine):
            assert np.max(np.abs(mine - dense)) <= step
        checked += 1
    assert checked >= 0.9 * n * np.isfinite(ref.t_enter).mean()
    # every crossing is a root of the interpolant to float64 precision
    g = ref.origins_grid[ref.cross_ray] + ref.cross_t[:, None] * ref.directions_grid[ref.cross_ray]
    assert np.max(np.abs(trilinear(values, g))) < 1e-13
    # crossings alternate in sign (for generic random data no exact zero touches occur)
    for r in range(n):
        s = np.sign(ref.cross_slope[ref.cross_ray == r])
        assert np.all(s[1:] != s[:-1]), f"ray {r}: crossing slopes do not alternate: {s}"


def test_reference_linear_field_closed_form():
    """A linear field is reproduced exactly by trilinear interpolation; its crossing is known."""
    rng = np.random.default_rng(7)
    shape = (9, 7, 11)  # nz, ny, nx
    spacing = (0.3, 1.7, 0.9)
    offset = (-2.0, 5.0, 1.25)
    a = np.array([0.7, -1.3, 2.1])
    b = 0.4
    nz, ny, nx = shape
    lo, hi = world_box(shape, spacing, offset)
    z, y, x = np.meshgrid(lo[2] + np.arange(nz) * spacing[2], lo[1] + np.arange(ny) * spacing[1],
                          lo[0] + np.arange(nx) * spacing[0], indexing="ij")
    values = a[0] * x + a[1] * y + a[2] * z + b
    n = 500
    o, d = random_rays(lo, hi, rng, n)
    d *= rng.uniform(0.01, 100, size=(n, 1))  # unnormalised
    iso = float(values.mean())
    ref = reference_crossings(values, iso, o, d, spacing, offset)
    t_exact = (iso - b - o @ a) / (d @ a)
    p = o + t_exact[:, None] * d
    inside = np.all((p >= lo) & (p <= hi), axis=1) & (t_exact >= 0)
    # margin: skip exact solutions within 1e-9 of the box or of t = 0
    margin = np.all((p >= lo + 1e-9) & (p <= hi - 1e-9), axis=1) | ~inside
    assert np.all(ref.n_crossings[margin] == inside[margin].astype(int))
    sel = inside & margin
    assert sel.sum() > 100
    rel = np.abs(ref.t_first[sel] - t_exact[sel]) * np.linalg.norm(ref.directions_grid[sel], axis=1)
    assert rel.max() < 1e-11, rel.max()
    # a linear field has no local extrema along any ray
    assert ref.ext_ray.size == 0


def test_reference_quadratic_sphere():
    """|x|^2 sampled on a grid: its trilinear interpolant is the sum of 1-D piecewise-linear
    interpolants of x^2, y^2, z^2, i.e. piecewise *linear* along any ray. Solve that independently."""
    n = 17
    axis = np.linspace(-1, 1, n)
    h = axis[1] - axis[0]
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    values = x**2 + y**2 + z**2
    iso = 0.55**2
    rng = np.random.default_rng(3)
    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    o, d = random_rays(lo, hi, rng, 300, inside_fraction=0.2)
    target = 0.7 * random_unit(rng, 300) * rng.uniform(0, 1, (300, 1))
    d[60:] = unit(target[60:] - o[60:])  # outside origins aim into the sphere
    ref = reference_crossings(values, iso, o, d, spacing=h, offset=(-1, -1, -1))

    def f_pl(p):  # independent evaluation: np.interp on each axis
        return sum(np.interp(p[..., a], axis, axis**2) for a in range(3)) - iso

    for r in range(o.shape[0]):
        if not np.isfinite(ref.t_enter[r]):
            assert ref.n_crossings[r] == 0
            continue
        t0, t1 = ref.t_enter[r], ref.t_exit[r]
        # breakpoints: every grid-plane crossing along the ray
        bps = [t0, t1]
        for a in range(3):
            if d[r, a] != 0:
                tp = (axis - o[r, a]) / d[r, a]
                bps.extend(tp[(tp > t0) & (tp < t1)])
        bps = np.unique(bps)
        fv = f_pl(o[r] + bps[:, None] * d[r])
        roots = []
        for k in range(len(bps) - 1):
            if (fv[k] >= 0) != (fv[k + 1] >= 0):
                roots.append(bps[k] + (bps[k + 1] - bps[k]) * fv[k] / (fv[k] - fv[k + 1]))
        mine = ref.crossings(r)
        assert len(mine) == len(roots), (r, mine, roots)
        if roots:
            assert np.max(np.abs(mine - np.array(roots))) < 1e-10
    hit = np.isfinite(ref.t_first)
    assert hit.sum() > 100
    # the interpolant overestimates |x|^2 by at most 3 h^2/4: hits lie just inside the sphere
    rad = np.linalg.norm(o[hit] + ref.t_first[hit, None] * d[hit], axis=1)
    assert np.all(rad <= 0.55 + 1e-12) and np.all(rad**2 >= iso - 0.75 * h * h - 1e-12)


def test_reference_invariances():
    """Re-parametrising a ray (moving its origin along it, scaling d) moves/scales t exactly."""
    rng = np.random.default_rng(11)
    values = random_volume(5, (7, 6, 8)).astype(np.float64)
    lo, hi = world_box(values.shape, 1, 0)
    o, d = random_rays(lo, hi, rng, 400, inside_fraction=0.0)
    base = reference_crossings(values, 0.1, o, d)
    assert base.cross_t.size > 200
    # far origin along the ray: t shifts by exactly the distance moved
    shift = 1000.0 * np.linalg.norm(hi - lo)
    far = reference_crossings(values, 0.1, o - shift * d, d, tmin=0.0)
    assert np.array_equal(far.cross_ray, base.cross_ray)
    assert np.max(np.abs(far.cross_t - shift - base.cross_t)) < 1e-9
    # scaled directions: t scales inversely
    for s in (1e-3, 1e3):
        sc = reference_crossings(values, 0.1, o, d * s)
        assert np.array_equal(sc.cross_ray, base.cross_ray)
        assert np.max(np.abs(sc.cross_t * s - base.cross_t)) < 1e-10
    # tmin/tmax select a sub-range of the crossings
    t_in = np.where(np.isfinite(base.t_enter), base.t_enter, 0.0)
    tmin = t_in + rng.uniform(-1, 5, size=o.shape[0])
    tmax = tmin + rng.uniform(0, 5, size=o.shape[0])
    part = reference_crossings(values, 0.1, o, d, tmin=tmin, tmax=tmax)
    keep = (base.cross_t >= tmin[base.cross_ray]) & (base.cross_t <= tmax[base.cross_ray])
    assert keep.sum() > 100 and (~keep).sum() > 100
    assert np.array_equal(part.cross_ray, base.cross_ray[keep])
    assert np.max(np.abs(part.cross_t - base.cross_t[keep])) < 1e-12


def test_reference_sign_change_on_face_counted_once():
    """A zero exactly on a cell face (and on a corner) is one crossing, not zero or two."""
    # f = x - 2 on a 5^3 grid: the iso surface is exactly the grid plane x = 2
    values = np.broadcast_to(np.arange(5.0) - 2.0, (5, 5, 5)).copy()
    o = np.array([[-1.0, 1.5, 1.5], [-1.0, 2.0, 2.0], [5.0, 0.25, 3.0], [-1.0, -1.0, -1.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    ref = reference_crossings(values, 0.0, o, d)
    assert ref.n_crossings.tolist() == [1, 1, 1, 1]
    assert np.allclose(ref.t_first, [3.0, 3.0, 3.0, 3.0], atol=1e-13)


def test_reference_three_roots_in_one_cell():
    values = three_root_cell()
    o = np.array([[-0.5, -0.5, -0.5], [1.5, 1.5, 1.5], [0.0, 0.0, 0.0]])
    d = np.array([[1.0, 1.0, 1.0], [-2.0, -2.0, -2.0], [1.0, 1.0, 1.0]])
    ref = reference_crossings(values, 0.0, o, d)
    assert np.allclose(ref.crossings(0), [0.7, 1.0, 1.3], atol=1e-13)
    assert np.allclose(ref.crossings(1), [(1.5 - 0.8) / 2, 0.5, (1.5 - 0.2) / 2], atol=1e-13)
    assert np.allclose(ref.crossings(2), [0.2, 0.5, 0.8], atol=1e-13)
    # two interior extrema of the cubic, at s = 0.5 -+ sqrt(0.03)
    e = np.sort(ref.ext_t[ref.ext_ray == 2])
    assert np.allclose(e, [0.5 - np.sqrt(0.03), 0.5 + np.sqrt(0.03)], atol=1e-12)


def test_reference_root_on_cell_face():
    """Roots placed exactly on a cell face (iso = f there): the two cells' cubics disagree in
    the last bits about the sign at the face, but the crossing must be counted exactly once."""
    rng = np.random.default_rng(4)
    values = random_volume(8).astype(np.float64)
    checked = 0
    for _ in range(300):
        axis = rng.integers(0, 3)
        p = rng.uniform(0.1, 4.9, 3)
        p[axis] = rng.integers(1, 5)  # an interior grid plane
        iso = float(trilinear(values, p[None])[0])
        dvec = random_unit(rng, 1)[0]
        # the slopes of f along the ray on both sides of the face must agree in sign (else p
        # is a kink extremum: a touch, where 0 or 2 crossings are equally right)
        cells = np.repeat(np.floor(p)[None], 2, axis=0).astype(np.int64)
        cells[0, axis] -= 1
        slopes = trilinear_gradient(values, np.repeat(p[None], 2, axis=0), cells) @ dvec
        if slopes[0] * slopes[1] <= 0 or np.min(np.abs(slopes)) < 1e-3:
            continue
        o = p - 3.0 * dvec
        ref = reference_crossings(values, iso, o[None], dvec[None])
        near = np.abs(ref.crossings(0) - 3.0) < 1e-9
        assert near.sum() == 1, (p, dvec, ref.crossings(0))
        checked += 1
    assert checked > 150


# ===========================================================================
# 2. The kernel against the reference
# ===========================================================================


@pytest.mark.parametrize("iso", [0.6, 0.35, 0.2])
@pytest.mark.parametrize("arrangement", ["cube", "tetrahedron"])
def test_camera_rays_blobs(mt, volumes, rng, arrangement, iso):
    vol = volumes("blobs", arrangement=arrangement, n=64)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=6, res=96)  # 55k rays
    run_case(mt, f"blobs-{arrangement} iso={iso}", vol.values, iso, o, d, vol.spacing, vol.offset)


def test_marschner_lobb(mt, volumes, rng):
    vol = volumes("marschner_lobb", n=41)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=6, res=96)
    run_case(mt, "marschner-lobb-41 iso=0.5", vol.values, 0.5, o, d, vol.spacing, vol.offset)


@pytest.mark.parametrize("kind,seed", [("uniform", s) for s in range(5)] + [("signs", s) for s in range(3)]
                         + [("uniform-iso0.3", 5)])
def test_random_ambiguous_volumes(mt, rng, kind, seed):
    """6^3 noise at iso 0: most faces and cells are ambiguous (saddles, tunnels). "signs" uses
    samples of exactly +-1, whose face and body saddles sit exactly on the iso value."""
    values = random_volume(seed)
    iso = 0.0
    if kind == "signs":
        values = np.sign(values).astype(np.float32)
    elif kind == "uniform-iso0.3":
        iso = 0.3
    lo, hi = world_box(values.shape, 1, 0)
    o, d = random_rays(lo, hi, rng, 20000, inside_fraction=0.3)
    run_case(mt, f"random6 {kind} seed={seed}", values, iso, o, d)


@pytest.mark.parametrize("shape", [(2, 2, 2), (2, 7, 3), (9, 2, 2), (3, 2, 11)], ids=str)
def test_thin_volumes(mt, rng, shape):
    """Volumes one or two cells thick along some axis (DDA start/stop and clipping at the box)."""
    values = random_volume(sum(shape), shape)
    lo, hi = world_box(shape, 1, 0)
    o, d = random_rays(lo, hi, rng, 5000)
    run_case(mt, f"thin {shape}", values, 0.0, o, d)


@pytest.mark.parametrize("offset_value", [100.0, 1e4])
def test_large_value_offset(mt, volumes, rng, offset_value):
    """Samples and iso far from zero: the kernel must subtract iso before interpolating."""
    vol = volumes("blobs", arrangement="cube", n=64)
    values = (vol.values.astype(np.float64) + offset_value).astype(np.float32)
    lo, hi = world_box(values.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=3, res=48)
    run_case(mt, f"values+{offset_value:g}", values, 0.35 + offset_value, o, d, vol.spacing, vol.offset)


@pytest.mark.parametrize("options", [{"depth": 22}, {"tol": 1e-4}, {"normals": "smooth"}], ids=str)
def test_options_keep_accuracy(mt, rng, options):
    values = random_volume(42, (8, 7, 9))
    lo, hi = world_box(values.shape, 1, 0)
    o, d = random_rays(lo, hi, rng, 6000)
    run_case(mt, f"random8 options={options}", values, 0.1, o, d, options=options)


def test_anisotropic_spacing_and_offset(mt, rng):
    shape = (30, 14, 21)  # nz, ny, nx
    spacing = (0.7, 1.3, 0.4)
    offset = (-3.2, 2.5, 7.1)
    values = gaussian_field(shape, spacing, offset, seed=5)
    lo, hi = world_box(shape, spacing, offset)
    o, d = random_rays(lo, hi, rng, 30000, inside_fraction=0.2)
    iso = float(np.quantile(values, 0.8))
    run_case(mt, "gaussians anisotropic", values, iso, o, d, spacing, offset)
    # also: camera rays
    o, d = camera_rays(lo, hi, rng, n_cams=3, res=40)
    run_case(mt, "gaussians anisotropic camera", values, iso, o, d, spacing, offset)


def axis_rays(shape, rng, kind, n_per_dir=150):
    """Grid-space rays with directions exactly +-e_x, +-e_y, +-e_z.

    kind: "plane" (one transverse coordinate on an interior grid plane), "line" (both, i.e.
    along an interior grid line), "face"/"edge" (on the box's boundary planes / lines),
    "near" (on interior planes or box faces, with a tiny +-1e-20 transverse direction component).
    Origins are outside the box (behind it) or inside it.
    """
    nz, ny, nx = shape
    n = np.array([nx, ny, nz])
    os, ds = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            a1, a2 = [b for b in range(3) if b != axis]
            o = np.empty((n_per_dir, 3))
            o[:, a1] = rng.uniform(0, n[a1] - 1, n_per_dir)
            o[:, a2] = rng.uniform(0, n[a2] - 1, n_per_dir)
            if kind in ("plane", "line", "near"):
                o[:, a1] = rng.integers(0 if kind == "near" else 1, n[a1] if kind == "near" else n[a1] - 1,
                                        n_per_dir)
                if kind == "line":
                    o[:, a2] = rng.integers(1, n[a2] - 1, n_per_dir)
            else:
                o[:, a1] = rng.choice([0, n[a1] - 1], n_per_dir)
                if kind == "edge":
                    o[:, a2] = rng.choice([0, n[a2] - 1], n_per_dir)
            start = np.where(sign > 0, -2.5, n[axis] + 1.5)
            half = n_per_dir // 2
            o[:half, axis] = start
            o[half:, axis] = rng.uniform(0, n[axis] - 1, n_per_dir - half)  # inside
            dd = np.zeros((n_per_dir, 3))
            dd[:, axis] = sign
            if kind == "near":
                dd[:, a1] = rng.choice([-1e-20, 1e-20], n_per_dir)
            os.append(o)
            ds.append(dd)
    return np.concatenate(os), np.concatenate(ds)


@pytest.mark.parametrize("kind", ["plane", "line", "face", "edge", "near"])
@pytest.mark.parametrize("volume", ["random6", "blobs65"])
def test_axis_aligned_rays_on_grid_planes(mt, volumes, rng, volume, kind):
    if volume == "random6":
        values, spacing, offset, iso = random_volume(9), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 0.0
    else:
        vol = volumes("blobs", arrangement="cube", n=65)  # spacing 1/32, offset -1: exact in float32
        # on the box faces the blobs only reach ~0.13, on its edges ~0.018: lower iso values there
        iso = {"plane": 0.35, "line": 0.35, "face": 0.05, "edge": 0.01, "near": 0.1}[kind]
        values, spacing, offset = vol.values, vol.spacing, vol.offset
    og, dg = axis_rays(values.shape, rng, kind)
    o = f32(og * np.asarray(spacing) + np.asarray(offset))
    d = f32(dg)
    on_grid = og == np.round(og)
    assert np.array_equal(o[on_grid], (og * np.asarray(spacing) + np.asarray(offset))[on_grid]), \
        "grid-plane coordinates must be exact in float32"
    run_case(mt, f"axis {volume} {kind}", values, iso, o, d, spacing, offset, min_checked=20)


@pytest.mark.parametrize("volume", ["random6", "blobs65"])
def test_rays_through_corners_and_edges(mt, volumes, rng, volume):
    """Rays that pass exactly through lattice points (cell corners) and along/through grid lines."""
    if volume == "random6":
        values, spacing, offset, iso = random_volume(13), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 0.0
    else:
        vol = volumes("blobs", arrangement="tetrahedron", n=65)
        values, spacing, offset, iso = vol.values, vol.spacing, vol.offset, 0.35
    nz, ny, nx = values.shape
    n = np.array([nx, ny, nz])
    m = 3000
    # corners: integer directions through integer lattice points
    dc = rng.integers(-3, 4, size=(m, 3)).astype(np.float64)
    dc[np.all(dc == 0, axis=1)] = (1, 1, 1)
    pc = rng.integers(0, n, size=(m, 3)).astype(np.float64)
    k = np.ceil(np.max(n) / np.min(np.where(dc != 0, np.abs(dc), np.inf), axis=1)) + 1
    oc = pc - k[:, None] * dc
    oc[: m // 4] = pc[: m // 4]  # some start exactly on a corner inside the box
    # edges: two integer direction components (+-1, +-2), one dyadic; origins on grid lines
    de = np.empty((m, 3))
    de[:, 0] = rng.choice([-2, -1, 1, 2], m)
    de[:, 1] = rng.choice([-2, -1, 1, 2], m)
    de[:, 2] = rng.integers(-64, 65, m) / 64.0
    pe = np.empty((m, 3))
    pe[:, :2] = rng.integers(0, n[:2], size=(m, 2))
    pe[:, 2] = rng.integers(0, 64 * (n[2] - 1), m) / 64.0
    perm = rng.permutation(3)
    de, pe = de[:, perm], pe[:, perm]
    oe = pe - 8.0 * de * np.max(n) / 8
    og = np.concatenate([oc, oe])
    dg = np.concatenate([dc, de])
    o = og * np.asarray(spacing) + np.asarray(offset)
    d = dg * np.asarray(spacing)
    assert np.array_equal(f32(o), o) and np.array_equal(f32(d), d)
    run_case(mt, f"corners/edges {volume}", values, iso, o, d, spacing, offset)


def test_origins_inside_volume(mt, volumes, rng):
    vol = volumes("blobs", arrangement="tetrahedron", n=64)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    n = 10000
    o = f32(lo + rng.uniform(size=(n, 3)) * (hi - lo))
    d = f32(random_unit(rng, n))
    run_case(mt, "inside blobs-tetra iso=0.35", vol.values, 0.35, o, d, vol.spacing, vol.offset)
    values = random_volume(21)
    lo, hi = world_box(values.shape, 1, 0)
    o = f32(lo + rng.uniform(size=(n, 3)) * (hi - lo))
    run_case(mt, "inside random6", values, 0.0, o, d)


@pytest.mark.parametrize("volume", ["blobs", "blobs65", "random6"])
def test_far_origins(mt, volumes, rng, volume):
    """Origins 1000 grid sizes away, pointing back at the volume."""
    if volume == "blobs":
        vol = volumes("blobs", arrangement="cube", n=64)
        values, spacing, offset, iso = vol.values, vol.spacing, vol.offset, 0.35
    elif volume == "blobs65":
        vol = volumes("blobs", arrangement="cube", n=65)  # world->grid conversion exact in float32
        values, spacing, offset, iso = vol.values, vol.spacing, vol.offset, 0.35
    else:
        values, spacing, offset, iso = random_volume(17), (1, 1, 1), (0, 0, 0), 0.0
    lo, hi = world_box(values.shape, spacing, offset)
    n = 20000
    size = np.linalg.norm(hi - lo)
    o = f32(0.5 * (lo + hi) + 1000 * size * random_unit(rng, n))
    target = lo + rng.uniform(size=(n, 3)) * (hi - lo)
    d = f32(unit(target - o))
    _, (cmp, *_) = run_case(mt, f"far {volume}", values, iso, o, d, spacing, offset, max_excluded=0.01)
    assert np.isfinite(cmp.t_ker).sum() > 0.2 * n


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_unnormalised_directions(mt, volumes, rng, scale):
    vol = volumes("blobs", arrangement="tetrahedron", n=64)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=2, res=48)
    ref1, (c1, *_) = run_case(mt, "unit directions", vol.values, 0.35, o, d, vol.spacing, vol.offset)
    ds = f32(d * scale)
    _, (cs, *_) = run_case(mt, f"directions x{scale:g}", vol.values, 0.35, o, ds, vol.spacing, vol.offset)
    # t scales inversely with |d|: compare the two kernel results with each other
    ok = c1.checked & cs.checked
    assert ok.sum() > 300
    assert np.array_equal(np.isfinite(c1.t_ker) & ~c1.excluded & ~cs.excluded,
                          np.isfinite(cs.t_ker) & ~c1.excluded & ~cs.excluded)
    speed = np.linalg.norm(ref1.directions_grid, axis=1)
    rel = np.abs(cs.t_ker[ok] * (np.linalg.norm(ds[ok], axis=1) / np.linalg.norm(d[ok], axis=1)) - c1.t_ker[ok])
    assert np.max(rel * speed[ok]) <= np.max(c1.tol[ok] + cs.tol[ok])


@pytest.mark.parametrize("tmin", [-np.inf, -0.5])
def test_negative_tmin(mt, volumes, rng, tmin):
    """Origins inside the volume with tmin < 0: crossings behind the origin count."""
    vol = volumes("blobs", arrangement="cube", n=64)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    n = 6000
    o = f32(lo + rng.uniform(size=(n, 3)) * (hi - lo))
    d = f32(random_unit(rng, n))
    _, (cmp, *_) = run_case(mt, f"tmin={tmin}", vol.values, 0.35, o, d, vol.spacing, vol.offset, tmin=tmin)
    assert (cmp.t_ker[cmp.checked] < 0).sum() > 500


def test_tmin_tmax(mt, volumes, rng):
    vol = volumes("blobs", arrangement="cube", n=64)
    values, iso = vol.values, 0.2
    lo, hi = world_box(values.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=3, res=48)
    n = o.shape[0]
    full = reference_crossings(values, iso32(iso), o, d, vol.spacing, vol.offset)
    # random windows
    t_in = np.where(np.isfinite(full.t_enter), full.t_enter, 0.0)
    t_out = np.where(np.isfinite(full.t_exit), full.t_exit, 1.0)
    tmin = f32(t_in + rng.uniform(-0.2, 0.8, n) * (t_out - t_in))
    tmax = f32(tmin + rng.uniform(0.0, 1.0, n) * (t_out - t_in))
    run_case(mt, "random [tmin, tmax]", values, iso, o, d, vol.spacing, vol.offset, tmin=tmin, tmax=tmax)
    # tmin just past the first crossing (inside the volume): the next crossing must be found
    t1 = full.t_first
    has = np.isfinite(t1)
    speed = np.linalg.norm(full.directions_grid, axis=1)
    tmin2 = f32(np.where(has, t1 + 0.5 / speed, 0.0))
    _, (c2, *_) = run_case(mt, "tmin past first crossing", values, iso, o, d, vol.spacing, vol.offset, tmin=tmin2)
    second = full.t_nth(1)
    sel = has & c2.checked & np.isfinite(second) & (second > tmin2 + 1e-3 / speed)
    assert sel.sum() > 200
    assert np.allclose(c2.t_ker[sel], second[sel], rtol=0, atol=np.max(c2.tol[sel] / speed[sel]))
    # tmax just before the first crossing: no hit
    tmax3 = f32(np.where(has, t1 - 0.5 / speed, np.inf))
    _, (c3, *_) = run_case(mt, "tmax before first crossing", values, iso, o, d, vol.spacing, vol.offset, tmax=tmax3,
                           min_checked=0)
    assert not np.isfinite(c3.t_ker[has & ~c3.excluded]).any()


def silhouette_rays(values, iso, spacing, offset, centres, rng, n_dirs, reach):
    """Rays parallel to random directions w, offset sideways by b from a blob centre, with b
    bisected (using the reference) to the silhouette b* where the ray just touches the surface."""
    w = random_unit(rng, n_dirs)
    u = unit(np.cross(w, random_unit(rng, n_dirs)))
    c = centres[rng.integers(0, len(centres), n_dirs)]

    def rays(b):
        return c + b[:, None] * u - reach * w, w

    lo_b, hi_b = np.zeros(n_dirs), np.full(n_dirs, reach)
    for _ in range(40):
        mid = 0.5 * (lo_b + hi_b)
        o, d = rays(mid)
        hit = np.isfinite(reference_crossings(values, iso32(iso), o, d, spacing, offset, tmax=2 * reach).t_first)
        lo_b = np.where(hit, mid, lo_b)
        hi_b = np.where(hit, hi_b, mid)
    return rays, 0.5 * (lo_b + hi_b)


@pytest.mark.parametrize("arrangement", ["cube", "tetrahedron"])
def test_grazing_rays_near_silhouette(mt, volumes, rng, arrangement):
    vol = volumes("blobs", arrangement=arrangement, n=64)
    iso = 0.6
    centres = mt.data.BLOB_CENTRES[arrangement]
    h = vol.spacing[0]
    rays, b_star = silhouette_rays(vol.values, iso, vol.spacing, vol.offset, centres, rng, 4000, reach=0.4375)
    # (a) a band of +-0.5 cell around the silhouette
    b = b_star + rng.uniform(-0.5, 0.5, b_star.size) * h
    o, d = rays(b)
    o, d = f32(o), f32(d)
    run_case(mt, f"silhouette band {arrangement}", vol.values, iso, o, d, vol.spacing, vol.offset, tmax=0.875)
    # (b) just outside / inside: fixed offsets of 1e-2 .. 3e-4 cells
    offs = np.array([1e-2, 3e-3, 1e-3, 3e-4])
    sgn = rng.choice([-1.0, 1.0], b_star.size)
    b = b_star + sgn * offs[rng.integers(0, offs.size, b_star.size)] * h
    o, d = rays(b)
    o, d = f32(o), f32(d)
    _, (cmp, *_) = run_case(mt, f"silhouette tight {arrangement}", vol.values, iso, o, d, vol.spacing,
                            vol.offset, tmax=0.875, max_excluded=0.1, median_with_cond=True)
    # both sides are represented among the checked rays
    hits = np.isfinite(cmp.t_ref) & ~cmp.excluded
    assert hits.sum() > 300 and (~np.isfinite(cmp.t_ref) & ~cmp.excluded).sum() > 300


def test_three_roots_in_one_cell(mt):
    """The first of three crossings inside a single cell (and, with tmin, the later ones)."""
    values = three_root_cell().astype(np.float32)
    o = np.array([[-0.5, -0.5, -0.5]] * 3 + [[1.5, 1.5, 1.5]])
    d = np.array([[1.0, 1.0, 1.0]] * 3 + [[-1.0, -1.0, -1.0]])
    tmin = np.array([0.0, 0.75, 1.05, 0.0])
    ref = reference_crossings(values, 0.0, o, d, tmin=tmin)
    assert np.allclose(ref.t_first, [0.7, 1.0, 1.3, 0.7], atol=1e-6)
    for method in kernel_methods(mt):
        hits = mt.Isosurface(values, 0.0, method=method).intersect(o, d, tmin=tmin)
        assert np.allclose(hits.t, ref.t_first, rtol=0, atol=1e-5), (hits.t, ref.t_first)


# ---------------------------------------------------------------------------
# normals
# ---------------------------------------------------------------------------


def angle(a, b):
    """Angle between row vectors, robust near 0 (arccos of a dot product is not)."""
    a, b = unit(a), unit(b)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


def hessian_bound(values):
    """Upper bound of |d(grad f)/dx| in cell units over the grid (mixed differences)."""
    v = np.where(np.isfinite(values), values, 0.0).astype(np.float64)
    m = 0.0
    for a, b in ((0, 1), (0, 2), (1, 2)):
        mixed = np.abs(np.diff(np.diff(v, axis=a), axis=b))
        m = max(m, float(mixed.max()))
    return 3.0 * m


@pytest.mark.parametrize("case", ["blobs", "random6", "anisotropic"])
def test_analytic_normals(mt, volumes, rng, case):
    if case == "blobs":
        vol = volumes("blobs", arrangement="cube", n=64)
        values, spacing, offset, iso = vol.values, vol.spacing, vol.offset, 0.35
    elif case == "random6":
        values, spacing, offset, iso = random_volume(31), (1, 1, 1), (0, 0, 0), 0.0
    else:
        spacing, offset = (0.7, 1.3, 0.4), (-3.2, 2.5, 7.1)
        values = gaussian_field((30, 14, 21), spacing, offset, seed=5)
        iso = float(np.quantile(values, 0.8))
    lo, hi = world_box(values.shape, spacing, offset)
    o, d = random_rays(lo, hi, rng, 8000)
    ref, cmps = run_case(mt, f"normals {case}", values, iso, o, d, spacing, offset)
    sp = np.asarray(spacing, dtype=np.float64)
    _, vmax, _ = field_stats(values, iso)
    H = hessian_bound(values)
    for cmp in cmps:
        hits = cmp.extra["hits"]
        nrm = np.asarray(hits.normal, dtype=np.float64)
        hk = np.isfinite(cmp.t_ker)
        assert nrm.shape == (ref.n_rays, 3)
        assert np.all(nrm[~hk] == 0), "misses must have zero normals"
        assert np.allclose(np.linalg.norm(nrm[hk], axis=1), 1, atol=1e-5), "normals must be unit length"
        m = cmp.checked
        # (a) at the kernel's own hit (its cell + local coordinates): isolates the normal computation
        cell = np.asarray(hits.cell)[m]
        nx, ny = values.shape[2], values.shape[1]
        ijk = np.stack([cell % (nx - 1), (cell // (nx - 1)) % (ny - 1), cell // ((nx - 1) * (ny - 1))], axis=1)
        gk = ijk + np.asarray(hits.local, dtype=np.float64)[m]
        g_cells = trilinear_gradient(values, gk, ijk)
        gnorm = np.linalg.norm(g_cells, axis=1)
        n_at_k = -unit(g_cells / sp)
        ang_k = angle(nrm[m], n_at_k)
        # float32 rounding of the corner differences, relative to |grad|, plus rounding of the vector
        tol_k = 64 * EPS32 * vmax / gnorm + 1e-5
        assert np.all(ang_k <= tol_k), (
            f"[{cmp.name}] normal differs from -grad f at the kernel's hit: max angle {ang_k.max():.3g} rad"
        )
        # (b) at the reference hit, in the reference cell (away from faces, where grad jumps)
        p = ref.point_grid(np.where(m, cmp.t_ref, 0.0))[m]
        frac = p - np.floor(p)
        away = np.min(np.minimum(frac, 1 - frac), axis=1) > 1e-3 + cmp.tol[m]
        g_ref = trilinear_gradient(values, p, None)
        n_ref = -unit(g_ref / sp)
        ang = angle(nrm[m], n_ref)
        tol_r = tol_k + 2 * H * (cmp.dt[m] + 1e-6) / np.linalg.norm(g_ref, axis=1)
        bad = away & (ang > tol_r)
        print(f"[{cmp.name}] normal angle vs reference: median {np.median(ang[away]):.3g} max {ang[away].max():.3g} rad")
        assert not bad.any(), f"[{cmp.name}] {int(bad.sum())} normals off: max angle {ang[bad].max():.3g} rad"


def test_smooth_normals_exact_on_quadratic(mt, rng):
    """|x|^2 on a grid: central differences are exact at interior samples and their trilinear
    interpolation reproduces the linear gradient 2x exactly, so the smooth normal is -x/|x|."""
    n = 33
    axis = np.linspace(-1, 1, n)  # spacing 1/16: exact
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    values = (x**2 + y**2 + z**2).astype(np.float32)
    r = 0.6
    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    o, d = random_rays(lo, hi, rng, 6000, inside_fraction=0.0)
    _, cmps = run_case(mt, "quadratic sphere smooth", values, r * r, o, d, 1 / 16, (-1, -1, -1),
                         options={"normals": "smooth"})
    for cmp in cmps:
        hits = cmp.extra["hits"]
        hk = np.isfinite(cmp.t_ker)
        assert hk.sum() > 1000
        nrm = np.asarray(hits.normal, dtype=np.float64)[hk]
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-5)
        p = o[hk] + cmp.t_ker[hk, None] * d[hk]
        expect = -unit(p)
        ang = angle(nrm, expect)
        print(f"[{cmp.name}] smooth normal vs -x/|x|: median {np.median(ang):.3g} max {ang.max():.3g} rad")
        assert ang.max() < 1e-4


def blob_gradient(p, arrangement, centres, sharpness=8.0):
    g = np.zeros_like(p)
    for c in centres:
        r = p - c
        g += -2 * sharpness * r * np.exp(-sharpness * np.sum(r * r, axis=1, keepdims=True))
    return g


def test_smooth_normals_on_smooth_field(mt, volumes, rng):
    vol = volumes("blobs", arrangement="cube", n=64)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=2, res=48)
    ref, cmps = run_case(mt, "blobs smooth normals", vol.values, 0.35, o, d, vol.spacing, vol.offset,
                         options={"normals": "smooth"})
    centres = mt.data.BLOB_CENTRES["cube"]
    for cmp in cmps:
        hits = cmp.extra["hits"]
        m = cmp.checked
        nrm = np.asarray(hits.normal, dtype=np.float64)[m]
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-5)
        assert np.all(np.asarray(hits.normal)[~np.isfinite(cmp.t_ker)] == 0)
        p = ref.point_grid(np.where(m, cmp.t_ref, 0.0))[m]
        n_tri = -unit(trilinear_gradient(vol.values, p, None, vol.spacing))
        pw = p * np.asarray(vol.spacing) + np.asarray(vol.offset)
        n_true = -unit(blob_gradient(pw, "cube", centres))
        a_tri = angle(nrm, n_tri)
        a_true = angle(nrm, n_true)
        a_tri_true = angle(n_tri, n_true)
        print(f"[{cmp.name}] smooth vs analytic-trilinear: median {np.median(a_tri):.3g} max {a_tri.max():.3g}; "
              f"smooth vs true gradient: median {np.median(a_true):.3g} max {a_true.max():.3g}; "
              f"trilinear vs true: median {np.median(a_tri_true):.3g} max {a_tri_true.max():.3g} rad")
        # close to the analytic normal of the interpolant (they differ by O(h) on a smooth field) ...
        assert np.median(a_tri) < 0.05 and a_tri.max() < 0.2
        # ... and, interpolating second-order accurate central differences, much closer to the
        # true gradient than the (first-order) gradient of the interpolant is
        assert np.median(a_true) < 0.005 and a_true.max() < 0.02
        assert np.median(a_true) < 0.25 * np.median(a_tri_true)


# ---------------------------------------------------------------------------
# API consistency
# ---------------------------------------------------------------------------


def assert_same_hits(a, b, what):
    assert np.array_equal(np.asarray(a.t), np.asarray(b.t)), f"{what}: t differs"
    assert np.array_equal(np.asarray(a.normal), np.asarray(b.normal)), f"{what}: normal differs"
    assert np.array_equal(np.asarray(a.cell), np.asarray(b.cell)), f"{what}: cell differs"


@pytest.mark.parametrize("normals", ["analytic", "smooth"])
def test_set_iso_equals_fresh_isosurface(mt, volumes, rng, normals):
    vol = volumes("blobs", arrangement="tetrahedron", n=64)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=2, res=40)
    for method in kernel_methods(mt):
        surf = mt.Isosurface(vol, 0.6, method=method, normals=normals)
        first = surf.intersect(o, d)
        for iso in (0.35, 0.2, 0.6):
            surf.set_iso(iso)
            got = surf.intersect(o, d)
            fresh = mt.Isosurface(vol, iso, method=method, normals=normals).intersect(o, d)
            assert_same_hits(got, fresh, f"set_iso({iso}) vs fresh Isosurface")
            # and the answer is the right one for the new iso value
            ref = reference_crossings(vol.values, iso32(iso), o, d, vol.spacing, vol.offset)
            check(compare(f"set_iso {iso}", got, ref, vol.values, iso, o, d))
        assert_same_hits(surf.intersect(o, d), first, "set_iso back to the first iso value")


def test_intersect_rays_equals_isosurface(mt, rng):
    spacing, offset = (0.7, 1.3, 0.4), (-3.2, 2.5, 7.1)
    values = gaussian_field((30, 14, 21), spacing, offset, seed=8)
    iso = float(np.quantile(values, 0.7))
    lo, hi = world_box(values.shape, spacing, offset)
    o, d = random_rays(lo, hi, rng, 3000)
    tmin = f32(rng.uniform(0, 3, o.shape[0]))
    for method in kernel_methods(mt):
        a = mt.intersect_rays(values, iso, o, d, spacing=spacing, offset=offset, method=method, tmin=tmin, tmax=60.0)
        b = mt.Isosurface(values, iso, spacing=spacing, offset=offset, method=method).intersect(o, d, tmin=tmin, tmax=60.0)
        assert_same_hits(a, b, "intersect_rays vs Isosurface.intersect")
        assert np.isfinite(np.asarray(a.t)).sum() > 500


# ---------------------------------------------------------------------------
# non-finite samples
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad_value", [np.nan, np.inf])
def test_non_finite_samples(mt, volumes, rng, bad_value):
    vol = volumes("blobs", arrangement="cube", n=64)
    clean = vol.values.copy()
    dirty = clean.copy()
    nz, ny, nx = dirty.shape
    # isolated bad samples near the surface, and a bad slab through one blob
    idx = rng.integers(0, dirty.size, 400)
    dirty.ravel()[idx] = bad_value
    dirty[40:43, 10:30, 10:30] = bad_value
    iso = 0.35
    lo, hi = world_box(dirty.shape, vol.spacing, vol.offset)
    o, d = camera_rays(lo, hi, rng, n_cams=3, res=48)
    ref, cmps = run_case(mt, f"non-finite={bad_value}", dirty, iso, o, d, vol.spacing, vol.offset)
    bad_sample = ~np.isfinite(dirty)
    touches = np.zeros((nz - 1, ny - 1, nx - 1), dtype=bool)
    for dk in (0, 1):
        for dj in (0, 1):
            for di in (0, 1):
                touches |= bad_sample[dk:nz - 1 + dk, dj:ny - 1 + dj, di:nx - 1 + di]
    touches = touches.ravel()
    assert np.isfinite(ref.t_bad).sum() > 500, "the test must send many rays through bad cells"
    for cmp in cmps:
        hits = cmp.extra["hits"]
        hk = np.isfinite(cmp.t_ker)
        cell = np.asarray(hits.cell)
        assert not touches[cell[hk]].any(), "a cell touching a non-finite sample produced a hit"
        # rays elsewhere are unaffected: same answer as on the clean volume until they meet a bad cell
        surf_clean = mt.Isosurface(clean, iso, spacing=vol.spacing, offset=vol.offset,
                                   method=cmp.name.split("method=")[1])
        hc = surf_clean.intersect(o, d)
        tc = np.asarray(hc.t, dtype=np.float64)
        speed = np.linalg.norm(ref.directions_grid, axis=1)
        # never meets a bad cell, or the clean kernel hit comes 2 cells before the first bad cell
        before = ~np.isfinite(ref.t_bad) | (np.isfinite(tc) & (tc + 2.0 / speed < ref.t_bad))
        assert before.sum() > 1000 and (before & np.isfinite(ref.t_bad)).sum() > 100
        t_dirty = np.asarray(hits.t, dtype=np.float64)[before]
        t_clean = tc[before]
        assert np.array_equal(np.isfinite(t_dirty), np.isfinite(t_clean)), "bad samples changed hit/miss elsewhere"
        both = np.isfinite(t_clean)
        dt = np.abs(t_dirty[both] - t_clean[both]) * speed[before][both]
        assert np.all(dt <= 1e-5 + 4 * ulp32(t_clean[both]) * speed[before][both]), dt.max()
        ang = angle(np.asarray(hits.normal, dtype=np.float64)[before][both],
                    np.asarray(hc.normal, dtype=np.float64)[before][both])
        assert ang.max() < 1e-4
        # smooth normals next to bad samples fall back to something finite and unit length
        hs = mt.Isosurface(dirty, iso, spacing=vol.spacing, offset=vol.offset, normals="smooth",
                           method=cmp.name.split("method=")[1]).intersect(o, d)
        assert np.array_equal(np.asarray(hs.t), np.asarray(hits.t))
        ns = np.asarray(hs.normal, dtype=np.float64)[hk]
        assert np.all(np.isfinite(ns)) and np.allclose(np.linalg.norm(ns, axis=1), 1, atol=1e-5)
        # rays that do meet bad cells before their clean hit were compared with the reference above
        through = np.isfinite(ref.t_bad) & ~before & ~cmp.excluded
        assert through.sum() > 200


@pytest.mark.parametrize("macrocell", [3, 4, 8, 40])
def test_macrocells_keep_accuracy(mt, volumes, rng, macrocell):
    """Empty-space skipping by bricks and cubes of bricks: 40 cells per axis are
    not a multiple of most brick sizes, blobs leave most bricks empty, origins
    start inside empty bricks, and axis-aligned rays run along brick faces (grid
    planes at multiples of 8). Hits match brick-free traversal (bricks of one cell)."""
    vol = volumes("blobs", arrangement="tetrahedron", n=41)
    lo, hi = world_box(vol.values.shape, vol.spacing, vol.offset)
    o, d = random_rays(lo, hi, rng, 12000, inside_fraction=0.4)
    og = rng.integers(0, 41, size=(3000, 3)).astype(np.float64)
    og[:, 1] = 8 * rng.integers(0, 6, 3000)  # on brick faces
    og[:, 0] = -3.0
    o_axis = f32(og * np.asarray(vol.spacing) + np.asarray(vol.offset))
    d_axis = np.tile([1.0, 0.0, 0.0], (3000, 1))
    o, d = np.concatenate([o, o_axis]), np.concatenate([d, d_axis])
    _, (cmp,) = run_case(mt, f"macrocell={macrocell}", vol.values, 0.25, o, d, vol.spacing, vol.offset,
                      options={"macrocell": macrocell})
    plain = mt.Isosurface(vol, 0.25, macrocell=1).intersect(o, d)
    hits = cmp.extra["hits"]
    assert np.array_equal(np.isfinite(hits.t), np.isfinite(plain.t))
    both = np.isfinite(plain.t)
    assert np.max(np.abs(hits.t[both] - plain.t[both]) / np.asarray(vol.spacing).min()) < 1e-4


def test_crop_to_the_occupied_bricks_keeps_accuracy(mt, rng):
    """Rays are clipped to the bounding box of the occupied bricks: a blob in one
    corner of a 48^3 grid, origins inside the grid but outside that box, rays
    through it and along its faces, and an iso value change that moves it."""
    n = 48
    axis = np.arange(n, dtype=np.float64)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    values = np.exp(-((x - 9.3) ** 2 + (y - 11.1) ** 2 + (z - 8.7) ** 2) / 30.0).astype(np.float32)
    o, d = random_rays(np.zeros(3), np.full(3, n - 1.0), rng, 8000, inside_fraction=0.6)
    # axis-aligned rays on the grid planes x = 4k (brick faces, the crop's faces among them)
    og = rng.integers(0, n, size=(2000, 3)).astype(np.float64)
    og[:, 0], og[:, 1] = -2.0, 4 * rng.integers(0, 12, 2000)
    # and rays from everywhere in and around the grid aimed at the blob
    ob = rng.uniform(-10, n + 10, size=(6000, 3))
    db = np.array([9.3, 11.1, 8.7]) + rng.normal(0, 4, size=(6000, 3)) - ob
    o = np.concatenate([o, f32(og), f32(ob)])
    d = np.concatenate([d, np.tile([1.0, 0.0, 0.0], (2000, 1)), f32(db)])
    for iso in (0.5, 0.05):
        surf = mt.Isosurface(values, iso)
        (cz, cy, cx) = (int(np.array(v)[0]) for v in (surf.grid.crop_res.z, surf.grid.crop_res.y, surf.grid.crop_res.x))
        assert 0 < cx * cy * cz < 12**3 // 4  # a small part of the 12^3 bricks
        _, (cmp,) = run_case(mt, f"crop iso={iso}", values, iso, o, d)
        hits = cmp.extra["hits"]
        assert hits.hit.sum() > 1500
        uncropped = mt.Isosurface(values, iso, macrocell=48)  # one brick: the crop is the grid
        np.testing.assert_array_equal(hits.hit, uncropped.intersect(o, d).hit)
