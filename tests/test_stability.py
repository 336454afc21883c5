"""Stability suite: where each per-cell method fails, and how ``interval`` behaves at the edges.

Part 1 builds, for every method (and for the two external baselines), the
smallest volume and rays that show its failure, asserts the float64
reference's answer, asserts that the failure is reproduced, and asserts that
``interval`` gets the same rays right. Part 2 tests the written policy of
``interval`` (``docs/stability.md``) for tangent rays, iso values equal to
sample values, cubics that degenerate to lower degree, and data with a huge
value offset.

Accuracy requirement for ``interval`` (as in ``test_accuracy.py``): the same
hit/miss as the reference's first crossing, and ``|dt| <= 1e-3 cells + 4
float32 ulps of t``, with ``|dt|`` in cells (``|t - t_ref| * |d / spacing|``).

Measured figures are printed as ``[stability] ...`` lines (``pytest -s``).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mitsuba_trilinear.grid.reference import f32, near_tangent, reference_crossings, ulp32

# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def trace(mt, values, iso, o, d, method="interval", spacing=(1, 1, 1), offset=(0, 0, 0), **options):
    """First-hit t (float64, inf on a miss) of ``method`` on numpy rays."""
    surf = mt.Isosurface(values, iso, spacing=spacing, offset=offset, method=method, **options)
    return surf.intersect(np.atleast_2d(o), np.atleast_2d(d)).t.astype(np.float64)


def ref(values, iso, o, d, spacing=(1, 1, 1), offset=(0, 0, 0)):
    return reference_crossings(np.asarray(values, np.float64), iso, np.atleast_2d(o), np.atleast_2d(d),
                               spacing, offset)


def speed(d, spacing=(1, 1, 1)) -> np.ndarray:
    """Cells per unit of t along each ray."""
    return np.linalg.norm(np.atleast_2d(d) / np.asarray(spacing, np.float64), axis=1)


def dt_cells(t, t_ref, d, spacing=(1, 1, 1)) -> np.ndarray:
    """|t - t_ref| in cells; 0 where both miss, inf where exactly one misses."""
    t, t_ref = np.asarray(t, np.float64), np.asarray(t_ref, np.float64)
    both_miss = ~np.isfinite(t) & ~np.isfinite(t_ref)
    with np.errstate(invalid="ignore"):
        e = np.abs(t - t_ref) * speed(d, spacing)
    e = np.where(np.isnan(e), np.inf, e)
    return np.where(both_miss, 0.0, e)


def tol_cells(t_ref, d, spacing=(1, 1, 1)) -> np.ndarray:
    """The accuracy requirement: 1e-3 cells plus 4 float32 ulps of t."""
    return 1e-3 + 4 * ulp32(t_ref) * speed(d, spacing)


def assert_first_crossing(t, t_ref, d, spacing=(1, 1, 1), keep=None, what="interval"):
    """``t`` hits where ``t_ref`` hits, and within the accuracy requirement (rays in ``keep``)."""
    keep = np.ones(len(t), bool) if keep is None else keep
    hit, hit_ref = np.isfinite(t), np.isfinite(t_ref)
    missed = keep & hit_ref & ~hit
    invented = keep & ~hit_ref & hit
    assert not missed.any(), f"{what} missed {missed.sum()} rays, e.g. ray {np.argmax(missed)}"
    assert not invented.any(), f"{what} invented {invented.sum()} hits, e.g. ray {np.argmax(invented)}"
    err = dt_cells(t, t_ref, d, spacing)
    bad = keep & hit_ref & (err > tol_cells(t_ref, d, spacing))
    assert not bad.any(), f"{what}: {bad.sum()} rays off by up to {err[bad].max():.3g} cells"
    return err[keep & hit_ref]


def report(name, **figures):
    print(f"[stability] {name}: " + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                              for k, v in figures.items()))


def unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def embedded_cell(corners: dict, outside: float, size: int = 4) -> np.ndarray:
    """``size^3`` samples at ``outside``, the cell at samples 1..2 set from ``corners[i, j, k]``."""
    v = np.full((size,) * 3, outside, np.float64)
    for (i, j, k), value in corners.items():
        v[1 + k, 1 + j, 1 + i] = value
    return v


@pytest.fixture(scope="module")
def blobs17(mt):
    """Blobs (cube arrangement) on 17^3 samples: spacing 1/8, offset -1, both exact in float32."""
    return mt.data.blobs("cube", n=17)


def rays_at_box(rng, n, centre=0.0, size=1.0, distance=3.0):
    """Random float32 rays through the cube ``centre +- 0.8 size`` from ``distance * size`` away."""
    target = centre + size * rng.uniform(-0.8, 0.8, (n, 3))
    d = unit(rng.normal(size=(n, 3)))
    return f32(target - distance * size * d), f32(d)


# The saddle cell: f = -4 (x - 1/2)(y - 1/2) on the face z = 0, times (1 + z/2) (a true cubic along
# tilted rays). Its zero set is the two lines x = 1/2 and y = 1/2; a ray along (1, 1, dz) sees
# f = -(2s - 1)^2 (1 + z/2): a double root at the cell's centre line, the entry and exit below 0.
SADDLE = np.stack([np.array([[-1.0, 1.0], [1.0, -1.0]]), 1.5 * np.array([[-1.0, 1.0], [1.0, -1.0]])])


def saddle_rays(rng, n, dz=0.2):
    """Rays along (1, 1, dz) that cross the saddle cell's centre line x = y = 1/2 (float32-exact
    directions; the origins are chosen so that the entry point (0, 0, z) is exact too)."""
    z = np.round(rng.uniform(0.3, 0.6, n) * 1024) / 1024
    dzs = np.round(rng.uniform(-dz, dz, n) * 64) / 64
    d = np.stack([np.ones(n), np.ones(n), dzs], 1)
    o = np.stack([np.full(n, -1.0), np.full(n, -1.0), z - dzs], 1)
    return o, d


# ===========================================================================
# Part 1: failure modes of the other methods and of the baselines
# ===========================================================================

# -- neubauer ---------------------------------------------------------------


def test_neubauer_misses_two_crossings_in_one_cell(mt, rng):
    """Neubauer et al. only look for a sign change between a cell's entry and exit values.

    A ray through the saddle cell with iso slightly below the saddle value
    enters and leaves below the iso value and crosses it twice inside the cell
    (an in-and-out pair 0.13 cells apart): entry and exit have the same sign,
    so both crossings are missed.
    """
    o, d = saddle_rays(rng, 48)
    iso = -0.01
    r = ref(SADDLE, iso, o, d)
    assert np.all(r.n_crossings == 2) and np.all(r.cross_cell == 0)  # the pair sits in cell 0
    t_neu = trace(mt, SADDLE, iso, o, d, "neubauer")
    assert np.all(~np.isfinite(t_neu)), "neubauer found a crossing pair it cannot see"
    err = assert_first_crossing(trace(mt, SADDLE, iso, o, d), r.t_first, d)
    report("neubauer pair in one cell", rays=len(o), neubauer_missed=int(np.sum(~np.isfinite(t_neu))),
           interval_max_dt=float(err.max()))


def test_neubauer_returns_a_later_crossing(mt, rng):
    """Same pair in cell 0, then a third crossing in cell 1: Neubauer skips the pair and returns
    the third crossing, about 0.8 cells behind the first."""
    g = np.array([[-1.0, 1.0, 3.0], [1.0, -1.0, 3.0]])  # [y][x]; cell 0 is the saddle
    v = np.stack([g, 1.5 * g])
    iso = -0.1
    n = 32
    d = np.stack([np.ones(n), 0.5 + rng.uniform(-0.02, 0.02, n), rng.uniform(-0.1, 0.1, n)], 1)
    o = np.stack([np.zeros(n), 0.25 + rng.uniform(-0.02, 0.02, n), rng.uniform(0.2, 0.6, n)], 1) - d
    r = ref(v, iso, o, d)
    assert np.all(r.n_crossings == 3)
    cells = r.cross_cell.reshape(n, 3)  # three crossings per ray, grouped by ray
    assert np.all(cells == [0, 0, 1])
    h = mt.Isosurface(v, iso, method="neubauer").intersect(o, d)
    third = r.t_nth(2)
    assert np.all(h.cell == 1)
    assert np.all(dt_cells(h.t, third, d) < 0.02)  # the third crossing, to its 3-iteration accuracy
    assert np.all(dt_cells(h.t, r.t_first, d) > 0.5)
    assert_first_crossing(trace(mt, v, iso, o, d), r.t_first, d)
    report("neubauer later crossing", rays=n, neubauer_returned_third=n,
           neubauer_dt_to_first_min=float(dt_cells(h.t, r.t_first, d).min()))


# -- marmitt ----------------------------------------------------------------


def test_marmitt_stalls_on_a_strongly_curved_piece(mt, rng):
    """Marmitt et al. isolate a monotone piece (between the roots of f') and refine it by
    repeated linear interpolation (regula falsi). On a strongly curved piece one end never
    moves and the iterates creep towards the root.

    One cell with the corner (1, 1, 1) at 1 and the rest at 0: along the body diagonal f = s^3,
    at iso 1e-3 the root is at s = 0.1 while the chord from s = 0 to s = 1 lands at s = 0.001.
    """
    v = np.zeros((2, 2, 2))
    v[1, 1, 1] = 1.0
    iso = 1e-3
    n = 32
    jitter = np.zeros((n, 3))
    jitter[:, :2] = rng.uniform(-0.02, 0.02, (n, 2))
    o = np.array([-1.0, -1.0, -1.0]) + jitter
    d = np.tile([1.0, 1.0, 1.0], (n, 1))
    r = ref(v, iso, o, d)
    assert np.all(r.n_crossings == 1)
    e3 = dt_cells(trace(mt, v, iso, o, d, "marmitt", iterations=3), r.t_first, d)
    e10 = dt_cells(trace(mt, v, iso, o, d, "marmitt", iterations=10), r.t_first, d)
    assert np.all(np.isfinite(e3)) and np.all(e3 > 0.1), e3.min()
    assert np.all(e10 > 0.1), e10.min()  # ten iterations barely help
    err = assert_first_crossing(trace(mt, v, iso, o, d), r.t_first, d)
    report("marmitt curved piece", marmitt3_min_dt=float(e3.min()), marmitt10_min_dt=float(e10.min()),
           interval_max_dt=float(err.max()))


def test_marmitt_stalls_next_to_a_flat_extremum(mt, rng):
    """Two crossings 0.013 cells apart around a maximum just above the iso value (saddle cell,
    iso 1e-4 below the saddle). Marmitt brackets the first crossing between the cell entry and
    the maximum, where f is tiny: every chord lands next to the maximum and regula falsi
    converges linearly from there; even the 64-iteration cap leaves |dt| ~ 3e-3 cells.

    (Missing the pair because float32 misplaces the extremum was looked for and not found:
    over near-tangent rays with iso offsets 1e-2 .. 1e-7 below the saddle, Marmitt found the
    pair every time; the misplacement stays far below the pair's separation.)
    """
    o, d = saddle_rays(rng, 48)
    iso = -1e-4
    r = ref(SADDLE, iso, o, d)
    assert np.all(r.n_crossings == 2)
    assert not near_tangent(r, SADDLE, iso).excluded.any()  # clearly two crossings, not noise
    e3 = dt_cells(trace(mt, SADDLE, iso, o, d, "marmitt", iterations=3), r.t_first, d)
    e64 = dt_cells(trace(mt, SADDLE, iso, o, d, "marmitt", iterations=64), r.t_first, d)
    assert np.all(np.isfinite(e3)) and np.all(np.isfinite(e64))  # found, but far from the root
    assert np.all(e3 > 3e-3) and np.all(e64 > 1e-3), (e3.min(), e64.min())
    err = assert_first_crossing(trace(mt, SADDLE, iso, o, d), r.t_first, d)
    report("marmitt flat extremum", marmitt3_min_dt=float(e3.min()), marmitt64_min_dt=float(e64.min()),
           interval_max_dt=float(err.max()))


# -- march ------------------------------------------------------------------


@pytest.mark.parametrize("step", [0.5, 0.25, 0.05])
def test_march_steps_over_a_thin_sheet(mt, rng, step):
    """Fixed-step marching sees a crossing only where two consecutive samples straddle it.

    Samples -1, 1, -1 along x (3 x 2 x 2 grid) at iso 0.9: a sheet 0.1 cells thick around
    x = 1. Rays start inside the grid (so samples sit at multiples of the step from the
    origin): the march hits exactly when a sample falls inside the sheet, i.e. for about
    0.1 / step of the rays at steps above 0.1, and always at step 0.05.
    """
    v = np.tile(np.array([-1.0, 1.0, -1.0]), (2, 2, 1))
    iso = 0.9
    n = 80
    x0 = np.linspace(0.0, 0.9, n, endpoint=False) + 0.9 / n / 2
    o = np.stack([x0, rng.uniform(0.1, 0.9, n), rng.uniform(0.1, 0.9, n)], 1)
    d = f32(unit(np.stack([np.ones(n), rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n)], 1)))
    o = f32(o)
    r = ref(v, iso, o, d)
    assert np.all(r.n_crossings == 2)
    t1, t2 = r.t_first, r.t_nth(1)
    assert np.all((t2 - t1) * speed(d) < 0.11)  # the sheet is about 0.1 cells thick along the rays
    # Where the march samples: t_k = k * step / |d| from the origin (it starts inside the grid).
    k = np.arange(0, int(3 / step) + 2)
    t_k = k[None, :] * step / speed(d)[:, None]
    inside = (t_k >= t1[:, None]) & (t_k <= t2[:, None])
    margin = np.min(np.minimum(np.abs(t_k - t1[:, None]), np.abs(t_k - t2[:, None])), axis=1) * speed(d)
    clear = margin > 1e-4  # no sample within 1e-4 cells of the sheet's faces
    predicted = inside.any(axis=1)
    t_march = trace(mt, v, iso, o, d, "march", step=step)
    assert np.array_equal(np.isfinite(t_march)[clear], predicted[clear])
    assert clear.sum() >= n - 4
    if step > 0.1:
        assert np.sum(~np.isfinite(t_march)) >= n * (1 - 0.1 / step) - 8
    else:
        assert np.all(np.isfinite(t_march))
    assert_first_crossing(trace(mt, v, iso, o, d), t1, d)
    report(f"march step {step}", rays=n, march_missed=int(np.sum(~np.isfinite(t_march))))


# -- marching-cubes mesh (Mitsuba/Embree) -------------------------------------


def _face_saddle(a: float, sign: float) -> np.ndarray:
    # corners (0,0,0), (1,1,0) at +1, the rest (and everything outside the cell) at -a: the face
    # z = 1 (grid) is a bilinear saddle with centre value (1 - a) / 2, so the two corners are
    # joined through the face for a < 1 and split for a > 1. ``sign`` -1 swaps inside and outside.
    c = {(i, j, k): -a for i in (0, 1) for j in (0, 1) for k in (0, 1)}
    c[0, 0, 0] = c[1, 1, 0] = 1.0
    return sign * embedded_cell(c, -a)


def _body_diagonal(a: float, sign: float) -> np.ndarray:
    # opposite corners (0,0,0), (1,1,1) at +1, the rest at -a: the cell's centre value is
    # (2 - 6a) / 8, a tube joins the corners through the interior for a < 1/3.
    c = {(i, j, k): -a for i in (0, 1) for j in (0, 1) for k in (0, 1)}
    c[0, 0, 0] = c[1, 1, 1] = 1.0
    return sign * embedded_cell(c, -a)


# (name, volume, rays through, marching-cubes variant, failure: "misses" / "invents")
MESH_CASES = [
    ("face_joined", lambda: _face_saddle(0.6, 1.0), "face", "lorensen", "misses"),
    ("face_split_inverted", lambda: _face_saddle(1.5, -1.0), "face", "lorensen", "invents"),
    ("body_tunnel", lambda: _body_diagonal(0.2, 1.0), "body", "lorensen", "misses"),
    ("body_split_inverted", lambda: _body_diagonal(0.5, -1.0), "body", "lewiner", "invents"),
]


@pytest.mark.parametrize("name, make, through, variant, failure", MESH_CASES, ids=[c[0] for c in MESH_CASES])
def test_mesh_wrong_connectivity_at_ambiguous_cells(mt, rng, name, make, through, variant, failure):
    """Marching cubes decides each cell from the corner signs alone (Lorensen's table) or with
    face and interior tests (Lewiner's MC33). Where the two diagonal "inside" corners of a face
    are joined through the face by the trilinear interpolant (face saddle above iso), the
    classic table separates them, so rays through the face centre miss; swapping inside and
    outside makes it join corners the interpolant separates, so rays invent a hit. Inside the
    cell, the classic table never builds the tube that joins opposite corners, and scikit-image's
    Lewiner variant builds one where the interpolant has none once inside and outside are
    swapped. ``interval`` follows the interpolant in all four cases.
    """
    pytest.importorskip("skimage")
    from mitsuba_trilinear.bench import baselines

    v = make()
    n = 64
    if through == "face":  # perpendicular to the face z = 1 near its centre (1.5, 1.5)
        o = np.concatenate([1.5 + rng.uniform(-0.05, 0.05, (n, 2)), np.full((n, 1), -1.0)], 1)
        d = np.tile([0.0, 0.0, 1.0], (n, 1))
    else:  # across the body diagonal through the cell centre (1.5, 1.5, 1.5)
        d = np.tile(unit([1.0, -1.0, 0.0]), (n, 1))
        o = 1.5 + rng.uniform(-0.03, 0.03, (n, 3)) - 4 * d
    o, d = f32(o), f32(d)
    r = ref(v, 0.0, o, d)
    hit_ref = np.isfinite(r.t_first)
    assert hit_ref.all() if failure == "misses" else not hit_ref.any()
    mesh = baselines.mesh(SimpleNamespace(values=v.astype(np.float32), spacing=(1.0, 1.0, 1.0),
                                          offset=(0.0, 0.0, 0.0), iso=0.0), variant)
    ray, shift = mesh.make_rays(o, d, 0.0, np.inf)
    pi, _ = mesh.trace(ray)
    hit_mesh = np.isfinite(mesh.hit_t(pi, shift))
    agree = int(np.sum(hit_mesh == hit_ref))
    assert agree == 0, f"{variant} mesh agreed with the interpolant on {agree} rays"
    assert_first_crossing(trace(mt, v, 0.0, o, d), r.t_first, d)
    report(f"mesh {variant} {name}", rays=n, **{f"mesh_{failure}": n})


def test_mesh_lewiner_topology_right_but_off_at_the_face_centre(mt, rng):
    """Lewiner's variant joins the face saddle correctly, but its triangles cut the curved
    surface: along the face normal through the face centre the trilinear surface is at z = 0.75
    of the cell below, the mesh a third of a cell away."""
    pytest.importorskip("skimage")
    from mitsuba_trilinear.bench import baselines

    v = _face_saddle(0.6, 1.0)
    n = 32
    o = f32(np.concatenate([1.5 + rng.uniform(-0.02, 0.02, (n, 2)), np.full((n, 1), -1.0)], 1))
    d = np.tile([0.0, 0.0, 1.0], (n, 1))
    r = ref(v, 0.0, o, d)
    mesh = baselines.mesh(SimpleNamespace(values=v.astype(np.float32), spacing=(1.0, 1.0, 1.0),
                                          offset=(0.0, 0.0, 0.0), iso=0.0), "lewiner")
    ray, shift = mesh.make_rays(o, d, 0.0, np.inf)
    pi, _ = mesh.trace(ray)
    e = dt_cells(mesh.hit_t(pi, shift), r.t_first, d)
    assert np.all(np.isfinite(e)) and np.all(e > 0.2), e.min()
    assert_first_crossing(trace(mt, v, 0.0, o, d), r.t_first, d)
    report("mesh lewiner face centre", min_dt=float(e.min()), max_dt=float(e.max()))


# -- sdfgrid (Mitsuba's built-in shape) --------------------------------------


def _sdfgrid_vs_reference(values, iso, o, d, spacing, offset):
    from mitsuba_trilinear.bench import baselines

    sdf = baselines.sdfgrid(SimpleNamespace(values=values, spacing=spacing, offset=offset, iso=iso))
    ray, shift = sdf.make_rays(o, d, 0.0, np.inf)
    pi, _ = sdf.trace(ray)
    return sdf.hit_t(pi, shift)


@pytest.mark.parametrize("scale", [1.0, 1e5, 1e-7])
def test_sdfgrid_fixed_tolerance(mt, blobs17, scale):
    """Mitsuba's ``sdfgrid`` ends its Newton iteration once a step is shorter than a fixed
    tolerance in ray-parameter (world) units (1e-5 in Mitsuba's source). Scaling a scene *up*
    does not hurt: t stays resolved to float32 and |dt| in cells is the same at scale 1 and
    1e5. Scaling it *down* until a voxel is far shorter than the tolerance ends the iteration
    before it converges (every step is below the tolerance): at scale 1e-7 (voxels 1.25e-8
    long) the median |dt| is ~5e-3 cells and the worst ~0.2 cells, with no hit missed.
    ``interval`` measures its tolerances in cells and is unaffected."""
    v = blobs17.values
    iso = 0.6
    spacing = (float(blobs17.spacing[0]) * scale,) * 3
    offset = (-scale,) * 3
    o, d = rays_at_box(np.random.default_rng(3), 2000, 0.0, scale)
    r = ref(v, iso, o, d, spacing, offset)
    keep = ~near_tangent(r, v, iso).excluded
    e_sdf = dt_cells(_sdfgrid_vs_reference(v, iso, o, d, spacing, offset), r.t_first, d, spacing)[keep]
    hit = np.isfinite(r.t_first[keep])
    assert np.all(np.isfinite(e_sdf))  # no missed or invented hits at any scale
    med, worst = float(np.median(e_sdf[hit])), float(e_sdf[hit].max())
    if scale >= 1:
        assert worst < 1e-3 and med < 1e-5, (med, worst)
    else:
        assert med > 1e-3 and worst > 0.05, (med, worst)
    err = assert_first_crossing(trace(mt, v, iso, o, d, spacing=spacing, offset=offset), r.t_first, d, spacing, keep)
    report(f"sdfgrid scale {scale:g}", sdfgrid_median_dt=med, sdfgrid_max_dt=worst,
           interval_max_dt=float(err.max()))


def test_sdfgrid_far_from_the_origin(mt, blobs17):
    """A 2-unit volume placed 1e5 units from the origin, seen from 6 units away: ``sdfgrid``
    transforms the float32 world ray into its object space in float32, so the ray moves by
    ~ulp(1e5) ~ 8e-3 world units, 0.06 cells: hits are missed, invented and off by cells.

    ``Isosurface.intersect`` maps world to grid coordinates in float64 before it goes to
    float32, so ``interval`` is unaffected on this path (the ``trilinear`` *shape*, which
    gets float32 rays, is checked in the next test)."""
    v = blobs17.values
    iso = 0.6
    far = 1e5
    spacing = tuple(float(s) for s in blobs17.spacing)
    offset = (far - 1.0,) * 3
    o, d = rays_at_box(np.random.default_rng(3), 4000, far, 1.0)
    r = ref(v, iso, o, d, spacing, offset)
    keep = ~near_tangent(r, v, iso).excluded
    e_sdf = dt_cells(_sdfgrid_vs_reference(v, iso, o, d, spacing, offset), r.t_first, d, spacing)[keep]
    wrong_hits = int(np.sum(np.isinf(e_sdf)))
    med = float(np.median(e_sdf[np.isfinite(e_sdf) & np.isfinite(r.t_first[keep])]))
    assert wrong_hits >= 5 and med > 3e-3 and np.max(e_sdf[np.isfinite(e_sdf)]) > 1.0, (wrong_hits, med)
    err = assert_first_crossing(trace(mt, v, iso, o, d, spacing=spacing, offset=offset), r.t_first, d, spacing, keep)
    report("sdfgrid offset 1e5", sdfgrid_missed_or_invented=wrong_hits, sdfgrid_median_dt=med,
           interval_max_dt=float(err.max()))


def test_trilinear_shape_far_from_the_origin(mt, blobs17):
    """The renderer's path: the same volume, rays and float32 world rays as above, through
    ``TrilinearShape.intersect_preliminary``. A float32 ``world_to_grid @ ray.o`` would round
    8e5-sized products (spacing 1/8 at 1e5) and move the rays by ~0.06 cells as in sdfgrid;
    the shape subtracts the grid corner first, which is exact near the volume."""
    import mitsuba as mi

    v = blobs17.values
    iso = 0.6
    far = 1e5
    spacing = tuple(float(s) for s in blobs17.spacing)
    offset = (far - 1.0,) * 3
    o, d = rays_at_box(np.random.default_rng(3), 4000, far, 1.0)
    scene = mt.load_dict({"type": "scene", "vol": {
        "type": "trilinear", "data": v, "iso": iso,
        "to_world": mi.ScalarTransform4f().translate(list(offset)).scale(2.0)}})
    (shape,) = mt.iso_shapes(scene)
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a]) for a in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, a]) for a in range(3))))
    t = np.array(shape.intersect_preliminary(ray).t, np.float64)
    r = ref(v, iso, o, d, spacing, offset)
    keep = ~near_tangent(r, v, iso).excluded
    assert_first_crossing(t, r.t_first, d, spacing, keep, what="trilinear shape")


# -- analytic ---------------------------------------------------------------

# Saddle face z = 0 (corners -0.5 / 1.5) over a face z = 1 whose (1,1) corner differs: the xyz
# coefficient is non-zero, so along (1, 1, dz) the cubic's leading coefficient is ~dz.
NEAR_QUADRATIC = np.stack([np.array([[-0.5, 1.5], [1.5, -0.5]]), np.array([[-0.5, 1.5], [1.5, 0.5]])])


@pytest.mark.parametrize("dz", [0.0, 1e-4, 1e-3, 0.1])
def test_analytic_cancellation_in_nearly_quadratic_cubics(mt, rng, dz):
    """Schwarze's closed form normalises the cubic by its leading coefficient a3. Along
    (1, 1, dz) rays a3 ~ dz: for dz = 0 the cubic is a quadratic whose a3 = b3 - 3 b2 + 3 b1 - b0
    is float32 rounding noise (not exactly 0, so the quadratic fall-back is not taken), for
    small dz it is tiny but real. Either way A = a2 / a3 is huge and the formulas' terms
    (A^3 / 27 against C) cancel catastrophically: roots are missed or land ~0.6 cells away.
    At dz = 0.1 the closed form is fine. ``interval`` never divides by a coefficient."""
    n = 200
    z = rng.uniform(0.3, 0.6, n)
    jitter = rng.uniform(-0.1, 0.1, n)
    o = f32(np.stack([-1 + jitter, -1 - jitter, z], 1))
    d = f32(np.tile([1.0, 1.0, dz], (n, 1)))
    r = ref(NEAR_QUADRATIC, 0.0, o, d)
    assert np.all(np.isfinite(r.t_first))
    e = dt_cells(trace(mt, NEAR_QUADRATIC, 0.0, o, d, "analytic"), r.t_first, d)
    failed = e > tol_cells(r.t_first, d)
    if dz <= 1e-3:
        assert failed.sum() >= n // 4, failed.sum()
        assert np.isinf(e).sum() >= n // 10  # missed outright
    else:
        assert not failed.any(), e.max()
    err = assert_first_crossing(trace(mt, NEAR_QUADRATIC, 0.0, o, d), r.t_first, d)
    finite = e[np.isfinite(e)]
    report(f"analytic dz={dz:g}", rays=n, analytic_missed=int(np.isinf(e).sum()),
           analytic_off=int(np.sum(failed & np.isfinite(e))), analytic_max_dt=float(finite.max()),
           interval_max_dt=float(err.max()))


# ===========================================================================
# Part 2: the interval policy (docs/stability.md)
# ===========================================================================

# -- tangent rays -------------------------------------------------------------


def test_tangent_touch_at_a_dyadic_point_is_reported(mt, rng):
    """Rays along (1, 1, dz) through the saddle cell touch f = 0 at s = 1/2 (from below), rays
    along (1, -1, dz) at s = 1/2 from above. s = 1/2 is the first bisection point: the leaf that
    ends there has b3 == 0 exactly, and a zero at a leaf end counts. The float64 reference sees
    a double root (|f| < 1e-12 at its extremum); from below it reports the touch as a crossing
    pair within 1e-8, from above (f >= 0 counts as inside) nothing."""
    n = 24
    o_up, d_up = saddle_rays(rng, n)
    o_dn = o_up.copy()
    o_dn[:, 1] = 2.0  # enters at (0, 1, z), leaves at (1, 0, z + dz)
    d_dn = d_up * np.array([1.0, -1.0, 1.0])
    for o, d, below in ((o_up, d_up, True), (o_dn, d_dn, False)):
        r = ref(SADDLE, 0.0, o, d)
        assert np.all(r.min_extremum() < 1e-12)  # a tangency, not a crossing
        t_touch = np.full(n, 1.5)  # the cell's centre line, half-way from (0, ., .) to (1, ., .)
        if below:
            assert np.all(np.abs(r.t_first - t_touch) < 1e-8)
        else:
            assert not np.isfinite(r.t_first).any()
        t = trace(mt, SADDLE, 0.0, o, d)
        assert np.all(dt_cells(t, t_touch, d) <= tol_cells(t_touch, d))
        report(f"tangent dyadic ({'below' if below else 'above'})", rays=n, reported=int(np.isfinite(t).sum()),
               max_dt=float(dt_cells(t, t_touch, d).max()))


def test_tangent_ray_missing_by_1e3_is_not_reported(mt, rng):
    """The same touching rays with the iso value moved 1e-3 (of a value range of 3) to the
    other side: no crossing in the reference, no hit."""
    o, d = saddle_rays(rng, 24)
    for iso, sign in ((1e-3, 1.0), (-1e-3, -1.0)):
        o2, d2 = o.copy(), d.copy()
        if sign < 0:  # the (1, -1, dz) rays, touching from above
            o2[:, 1] = 2.0
            d2[:, 1] = -1.0
        r = ref(SADDLE, iso, o2, d2)
        assert not np.isfinite(r.t_first).any()
        t = trace(mt, SADDLE, iso, o2, d2)
        assert not np.isfinite(t).any(), f"{np.isfinite(t).sum()} invented hits at iso {iso}"


@pytest.mark.parametrize("iso", [-1e-3, -1e-5, -1e-7])
def test_tangent_close_pair_reports_the_first(mt, rng, iso):
    """Moving the iso value below the saddle by 1e-3, 1e-5, 1e-7 splits the touch into two
    crossings ~0.04, 4e-3 and 4e-4 cells apart, all wider than a depth-14 leaf (6e-5 of the
    segment, ~9e-5 cells here). ``interval`` reports the first one. (At 1e-7 f peaks at
    3e-8 of the value range, ~float32 noise: the reference's near-tangent test flags these
    rays, and ``interval`` still gets them.)"""
    o, d = saddle_rays(rng, 24)
    r = ref(SADDLE, iso, o, d)
    assert np.all(r.n_crossings == 2)
    sep = (r.t_nth(1) - r.t_first) * speed(d)
    assert np.all(sep > 3e-4)
    assert np.all(near_tangent(r, SADDLE, iso).excluded == (iso > -3e-5))
    err = assert_first_crossing(trace(mt, SADDLE, iso, o, d), r.t_first, d)
    report(f"tangent pair iso {iso:g}", min_separation_cells=float(sep.min()), max_dt=float(err.max()))


def test_tangent_touch_elsewhere_is_either_way_but_never_wrong(mt, rng):
    """A saddle at a non-dyadic position: corners -5, 10, 5, -5 give f = 1 at (0.4, 0.6) (iso
    1, exact in float32). Rays through the saddle in random directions touch the iso value
    there (from below or from above, by the sign of dx * dy); as float32 rays they pass within
    ~1e-8 of it, so the reference sees either nothing or a crossing pair ~1e-8 apart. Near the
    touch point |f - iso| is below float32 noise for ~2e-4 cells on either side, so whether a
    bisection point lands on a positive rounding is chance: about 40 % are reported. Every
    reported hit is within 1e-3 cells of the touch point; nothing else is reported."""
    g = np.array([[-5.0, 10.0], [5.0, -5.0]])
    v = np.stack([g, g])
    iso = 1.0
    n = 400
    ang = rng.uniform(0.1, np.pi / 2 - 0.1, n)
    sgn = rng.choice([1.0, -1.0], n)
    d = f32(np.stack([np.cos(ang), sgn * np.sin(ang), rng.uniform(-0.5, 0.5, n)], 1))
    p = np.stack([np.full(n, 0.4), np.full(n, 0.6), rng.uniform(0.3, 0.7, n)], 1)
    o = f32(p - 3 * d)
    t_touch = np.sum((p - o) * d, 1) / np.sum(d * d, 1)
    r = ref(v, iso, o, d)
    assert np.all(r.min_extremum() < 1e-6)  # all tangent within float64 evaluation of float32 rays
    assert np.all(~np.isfinite(r.t_first) | (dt_cells(r.t_first, t_touch, d) < 1e-6))
    t = trace(mt, v, iso, o, d)
    hit = np.isfinite(t)
    assert np.all(dt_cells(t[hit], t_touch[hit], d[hit]) <= 1e-3)
    report("tangent non-dyadic", rays=n, reported=int(hit.sum()),
           max_dt_to_touch=float(dt_cells(t[hit], t_touch[hit], d[hit]).max()) if hit.any() else 0.0)


# -- iso values equal to sample values ------------------------------------------


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int32])
def test_iso_equal_to_sample_values_quantised(mt, blobs17, rng, dtype):
    """round(4 * blobs) takes the values 0..4; at iso 2 a fifth of the non-zero samples equal
    the iso value exactly. Centring keeps them exactly equal in the kernel (corner - iso is an
    exact 0). Random rays and axis-aligned rays along every grid line (through the samples
    themselves): the first hit is the reference's first crossing, with no near-tangent
    exclusion."""
    q = np.round(4 * blobs17.values.astype(np.float64))
    assert np.sum(q == 2.0) > 400
    iso = 2.0
    sp, off = tuple(blobs17.spacing), tuple(blobs17.offset)
    o1, d1 = rays_at_box(rng, 3000)
    # grid lines in world coordinates: sample i sits at -1 + i / 8
    ij = np.array([(a, b) for a in range(17) for b in range(17)], np.float64) / 8 - 1
    o2, d2 = [], []
    for axis in range(3):
        other = [a for a in range(3) if a != axis]
        for start, step in ((-2.0, 1.0), (2.0, -1.0)):
            o = np.zeros((len(ij), 3))
            o[:, other[0]], o[:, other[1]], o[:, axis] = ij[:, 0], ij[:, 1], start
            dd = np.zeros((len(ij), 3))
            dd[:, axis] = step
            o2.append(o)
            d2.append(dd)
    o = np.concatenate([o1, *o2])
    d = np.concatenate([d1, *d2])
    r = ref(q, iso, o, d, sp, off)
    t = trace(mt, q.astype(dtype), iso, o, d, spacing=sp, offset=off)
    err = assert_first_crossing(t, r.t_first, d, sp)
    report(f"quantised {np.dtype(dtype).name}", rays=len(o), hits=int(np.isfinite(t).sum()), max_dt=float(err.max()))


def test_flat_cells_at_iso(mt, rng):
    """Samples 1, 2, 2, 3 along x (iso 2): the cells x in [1, 2] have f == 0 everywhere. Coming
    from below (from -x) the first point with f >= iso is x = 1: both the reference and
    ``interval`` report it. Coming from above (from +x), ``interval`` reports the first point
    where f == iso, x = 2 (the entry of the flat region); the reference, which counts f >= iso
    as inside, reports the exit x = 1 where f drops below."""
    v = np.tile(np.array([1.0, 2.0, 2.0, 3.0]), (3, 3, 1))
    iso = 2.0
    n = 32
    yz = rng.uniform(0.6, 1.4, (n, 2))
    tilt = rng.uniform(-0.15, 0.15, (n, 2))
    for sign, x_hit, x_ref in ((1.0, 1.0, 1.0), (-1.0, 2.0, 1.0)):
        d = f32(unit(np.concatenate([np.full((n, 1), sign), tilt], 1)))
        start = -1.0 if sign > 0 else 4.0
        o = f32(np.concatenate([np.full((n, 1), start), yz], 1))
        t_expect = (x_hit - o[:, 0]) / d[:, 0]
        r = ref(v, iso, o, d)
        assert np.allclose(r.t_first, (x_ref - o[:, 0]) / d[:, 0], atol=1e-9)
        t = trace(mt, v, iso, o, d)
        e = dt_cells(t, t_expect, d)
        assert np.all(e <= tol_cells(t_expect, d)), e.max()


def test_single_sample_at_iso(mt):
    """A 3^3 grid whose centre sample equals the iso value. (i) All other samples below: f <= 0
    with a single zero. Rays through the centre sample report it (as does the reference: f >=
    iso counts as a crossing); rays passing 1e-3 cells away report nothing. (ii) All other
    samples above: f >= 0. Rays through the centre report it (the exact zero at a cell corner
    is a leaf end value), the reference reports nothing (f never drops below iso); rays 1e-3
    away report nothing."""
    dirs = np.array([[sx, sy * 0.5, sz * 0.25] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], np.float64)
    dirs = np.concatenate([dirs, dirs[:, [1, 2, 0]], dirs[:, [2, 0, 1]]])
    centre = np.array([1.0, 1.0, 1.0])
    o = centre - 4 * dirs  # exact in float32: the ray meets the sample at t = 4
    side = np.cross(dirs, [0.3, 0.5, 0.7])
    o_off = o + 1e-3 * unit(side)
    for others in (0.0, 2.0):
        v = np.full((3, 3, 3), others)
        v[1, 1, 1] = 1.0
        iso = 1.0
        t = trace(mt, v, iso, o, dirs)
        assert np.all(dt_cells(t, np.full(len(o), 4.0), dirs) <= 1e-6), t
        r = ref(v, iso, o, dirs)
        if others < iso:
            assert np.all(np.abs(r.t_first - 4.0) < 1e-12)
        else:
            assert not np.isfinite(r.t_first).any()
        assert not np.isfinite(trace(mt, v, iso, o_off, dirs)).any()
        assert not np.isfinite(ref(v, iso, o_off, dirs).t_first).any()


# -- cubics that degenerate to lower degree -------------------------------------


def test_degenerate_linear_and_quadratic_rays(mt, rng):
    """Random 5^3 samples in [-1, 1] at iso 0. Along axis-aligned rays f is linear in every
    cell, along rays in a grid plane or at a constant z inside cells it is quadratic, along
    grid lines linear again. ``interval`` bounds the cubic's Bernstein coefficients whatever
    its degree; it matches the reference (rays within float32 noise of tangency excluded, fewer
    than 2 %). ``analytic`` misses on the same quadratic rays (its leading coefficient is
    rounding noise: see test_analytic_cancellation_in_nearly_quadratic_cubics)."""
    v = rng.uniform(-1, 1, (5, 5, 5))
    n = 300
    groups = []
    # axis-aligned, through cell interiors
    for axis in range(3):
        o = rng.uniform(0.05, 3.95, (n, 3))
        o[:, axis] = -1.0
        dd = np.zeros((n, 3))
        dd[:, axis] = 1.0
        groups.append(("axis", o, dd))
    # in the grid plane z = 2 and at a constant non-integer z
    for z in (2.0, None):
        ang = rng.uniform(0, 2 * np.pi, n)
        dd = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)
        pz = np.full((n, 1), z) if z else rng.uniform(0.1, 3.9, (n, 1))
        p = np.concatenate([rng.uniform(0.5, 3.5, (n, 2)), pz], 1)
        groups.append(("plane" if z else "flat", p - 6 * dd, dd))
    # along grid lines (y, z integers)
    jk = np.array([(j, k) for j in range(5) for k in range(5)], np.float64)
    groups.append(("line", np.concatenate([np.full((25, 1), -1.0), jk], 1), np.tile([1.0, 0, 0], (25, 1))))
    for name, o, d in groups:
        o, d = f32(o), f32(unit(d))
        r = ref(v.astype(np.float32), 0.0, o, d)
        keep = ~near_tangent(r, v.astype(np.float32), 0.0).excluded
        assert keep.mean() > 0.98
        err = assert_first_crossing(trace(mt, v.astype(np.float32), 0.0, o, d), r.t_first, d, keep=keep)
        report(f"degenerate {name}", rays=len(o), excluded=int((~keep).sum()), max_dt=float(err.max()))


def test_linear_field_matches_the_plane(mt, rng):
    """A linear field f = x + 2y - 3z is reproduced exactly by trilinear interpolation: every
    cubic degenerates to a line and the hit is the plane's intersection, t = (iso - f(o)) / (grad . d)."""
    k, j, i = np.meshgrid(np.arange(4.0), np.arange(4.0), np.arange(4.0), indexing="ij")
    v = i + 2 * j - 3 * k
    iso = 0.7
    n = 500
    o, d = rays_at_box(rng, n, 1.5, 1.5)
    grad = np.array([1.0, 2.0, -3.0])
    t_plane = (iso - o @ grad) / (d @ grad)
    p = o + t_plane[:, None] * d
    inside = np.all((p >= 0) & (p <= 3), axis=1) & (t_plane >= 0)
    r = ref(v, iso, o, d)
    # the plane is the whole surface: the reference agrees wherever the plane point is in the box
    assert np.array_equal(np.isfinite(r.t_first), inside)
    t_expect = np.where(inside, t_plane, np.inf)
    assert_first_crossing(trace(mt, v, iso, o, d), t_expect, d)


def test_constant_field(mt, rng):
    """A constant field: equal to the iso value, f == 0 everywhere and every ray that enters the
    box reports a hit at its entry (the first point where f == iso; the reference, which needs
    f to change sides of the iso value, reports none). Not equal: no cell brackets the iso
    value, no hit."""
    v = np.full((4, 4, 4), 0.3)
    n = 200
    o, d = rays_at_box(rng, n, 1.5, 2.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (0 - o) / d, (3 - o) / d
    t_enter = np.max(np.minimum(ta, tb), axis=1)
    t_exit = np.min(np.maximum(ta, tb), axis=1)
    enters = (t_enter <= t_exit) & (t_exit >= 0)
    assert enters.sum() > n // 2 and (~enters).sum() > 0
    t = trace(mt, v, 0.3, o, d)
    assert not np.isfinite(ref(v, 0.3, o, d).t_first).any()
    assert_first_crossing(t, np.where(enters, np.maximum(t_enter, 0.0), np.inf), d)
    for iso in (0.3 + 1e-6, 0.3 - 1e-6, 1.0):
        assert not np.isfinite(trace(mt, v, iso, o, d)).any()


# -- huge value offsets -----------------------------------------------------------


def test_huge_offset_float64(mt, blobs17, rng):
    """1e6 + 1e-2 * blobs as float64, iso 1e6 + 1e-2 * 0.6: the kernel centres the samples on
    their mid-range in float64 before going to float32, so it sees 1e-2 * (blobs - mid) and
    returns the same hits as the blobs at iso 0.6 (same hit set, |dt| a few 1e-6 cells)."""
    b = blobs17.values.astype(np.float64)
    big = 1e6 + 1e-2 * b
    iso_b = 1e6 + 1e-2 * 0.6
    sp, off = tuple(blobs17.spacing), tuple(blobs17.offset)
    o, d = rays_at_box(rng, 3000)
    r = ref(big, iso_b, o, d, sp, off)
    keep = ~near_tangent(ref(b, 0.6, o, d, sp, off), b, 0.6).excluded  # the same field up to the affine map
    t_big = trace(mt, big, iso_b, o, d, spacing=sp, offset=off)
    t_small = trace(mt, b, 0.6, o, d, spacing=sp, offset=off)
    err = assert_first_crossing(t_big, r.t_first, d, sp, keep)
    assert np.array_equal(np.isfinite(t_big), np.isfinite(t_small))
    diff = dt_cells(t_big, t_small, d, sp)
    assert np.all(diff <= tol_cells(t_small, d, sp))
    # quantised on top of the offset: a sample equal to the iso value stays exactly equal
    q = np.round(4 * b)
    t_q = trace(mt, 1e6 + 1e-2 * q, 1e6 + 1e-2 * 2.0, o, d, spacing=sp, offset=off)
    t_q_small = trace(mt, q, 2.0, o, d, spacing=sp, offset=off)
    assert np.array_equal(np.isfinite(t_q), np.isfinite(t_q_small))
    assert np.all(dt_cells(t_q, t_q_small, d, sp) <= tol_cells(t_q_small, d, sp))
    report("huge offset float64", rays=len(o), max_dt_ref=float(err.max()),
           max_dt_vs_unshifted=float(diff[np.isfinite(diff)].max()))


def test_huge_offset_float32_input(mt, blobs17, rng):
    """The same data given as float32 cannot hold the differences: the spacing of float32 at
    1e6 is 0.0625, and every sample 1e6 + [0, 0.01] rounds to exactly 1e6. The kernel sees a
    constant field: an iso value that rounds to 1e6 as well (here 1e6 + 0.006) gives a hit at the
    box entry for every ray that enters the box, one that rounds elsewhere (1e6 + 0.04 ->
    1e6 + 0.0625) gives no hit at all. Pass such data as float64."""
    big32 = (1e6 + 1e-2 * blobs17.values.astype(np.float64)).astype(np.float32)
    assert np.all(big32 == np.float32(1e6))
    sp, off = tuple(blobs17.spacing), tuple(blobs17.offset)
    o, d = rays_at_box(rng, 300)
    lo, hi = np.array(off), np.array(off) + 16 * np.array(sp)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - o) / d, (hi - o) / d
    t_enter = np.max(np.minimum(ta, tb), axis=1)
    assert np.all(t_enter <= np.min(np.maximum(ta, tb), axis=1))  # every ray passes the box
    t = trace(mt, big32, 1e6 + 1e-2 * 0.6, o, d, spacing=sp, offset=off)
    assert_first_crossing(t, t_enter, d, sp)
    assert not np.isfinite(trace(mt, big32, 1e6 + 0.04, o, d, spacing=sp, offset=off)).any()
