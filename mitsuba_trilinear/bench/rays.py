"""Ray families: ``family(volume, n, rng) -> (origins, directions, tmin, tmax)``.

All arrays are float64 holding float32 numbers (world space; what a float32
kernel is given, so the float64 reference sees the very same rays):
``origins``/``directions`` (N, 3), ``tmin``/``tmax`` (N,). N is about ``n``
(grazing and near-tangent families return the rays they could construct,
at most ``n``).

=================  ===========================================================
``camera``         one pinhole camera on a sphere around the volume, looking at
                   its centre, image covering the grid box (the throughput set)
``axis``           directions exactly +-x, +-y, +-z; origins on interior grid
                   planes or lines (or the box faces), outside or inside
``grazing``        parallel rays within 1e-1 .. 1e-4 cells of a silhouette (the
                   hit/miss boundary found by bisection with the reference)
``near_tangent``   rays tangent to the surface (double roots): silhouette rays
                   bisected to float64 precision, and rays Newton-shifted
                   sideways until a local extremum of f along them equals iso
``edges_corners``  integer grid-space directions through lattice points (cell
                   corners), and rays through grid lines (cell edges); exact
                   where world <-> grid is exact in float32
``inside``         origins uniform in the grid box, random directions
``far``            origins 1000 box diagonals away, aimed at the box
``scaled``         camera-like rays with directions scaled by 1e-3 or 1e3
=================  ===========================================================
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..grid.reference import f32, reference_crossings, trilinear_gradient, iso32


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_unit(rng, n) -> np.ndarray:
    return unit(rng.normal(size=(n, 3)))


def _bounds(n, tmin=0.0, tmax=np.inf):
    return np.full(n, float(tmin)), np.full(n, float(tmax))


def _to_world(vol, g):
    return np.asarray(g) * np.asarray(vol.spacing) + np.asarray(vol.offset)


def _to_grid(vol, p):
    return (np.asarray(p) - np.asarray(vol.offset)) / np.asarray(vol.spacing)


def _grid_n(vol) -> np.ndarray:
    nz, ny, nx = vol.values.shape
    return np.array([nx, ny, nz])


def _hits(vol, o, d, tmax=np.inf) -> np.ndarray:
    ref = reference_crossings(vol.values, iso32(vol.iso), o, d, vol.spacing, vol.offset, tmax=tmax)
    return np.isfinite(ref.t_first)


# ---------------------------------------------------------------------------


def camera(vol, n, rng, distance: float = 2.5):
    """``sqrt(n)``^2 rays of one pinhole camera at ``distance`` box radii from the centre."""
    lo, hi = vol.box
    centre = 0.5 * (lo + hi)
    radius = 0.5 * np.linalg.norm(hi - lo)
    res = max(2, int(round(np.sqrt(n))))
    w = random_unit(rng, 1)[0]
    eye = centre + distance * radius * w
    fwd = -w
    up = unit(np.cross(fwd, random_unit(rng, 1)[0]))
    right = np.cross(fwd, up)
    tan_half = np.tan(np.arcsin(1.0 / distance)) * 1.02
    px = ((np.arange(res) + 0.5) / res * 2 - 1) * tan_half
    X, Y = np.meshgrid(px, px)
    d = unit(fwd + X.reshape(-1, 1) * right + Y.reshape(-1, 1) * up)
    o = np.repeat(eye[None], d.shape[0], axis=0)
    return (f32(o), f32(d), *_bounds(d.shape[0]))


def axis(vol, n, rng):
    """Axis-aligned rays; 3/4 on interior grid planes or lines, 1/4 on the box faces."""
    nn = _grid_n(vol)
    og = np.empty((n, 3))
    dg = np.zeros((n, 3))
    ax = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    kind = rng.integers(0, 4, n)  # 0: plane, 1: line, 2: box face, 3: plane, origin inside
    for r in range(n):
        a = ax[r]
        a1, a2 = [b for b in range(3) if b != a]
        og[r, a1] = rng.uniform(0, nn[a1] - 1)
        og[r, a2] = rng.uniform(0, nn[a2] - 1)
        if kind[r] in (0, 1, 3):
            og[r, a1] = rng.integers(0, nn[a1])
        if kind[r] == 1:
            og[r, a2] = rng.integers(0, nn[a2])
        if kind[r] == 2:
            og[r, a1] = rng.choice([0, nn[a1] - 1])
        og[r, a] = rng.uniform(0, nn[a] - 1) if kind[r] == 3 else (-1.5 if sign[r] > 0 else nn[a] + 0.5)
        dg[r, a] = sign[r]
    o = f32(_to_world(vol, og))
    d = f32(dg * np.asarray(vol.spacing))
    return (o, d, *_bounds(n))


def _silhouettes(vol, m, rng, samples: int = 24, iterations: int = 44):
    """Up to ``m`` silhouette points: (pivot, u, w, b*) with rays ``pivot + b u - R w`` (dir w)
    hitting for b just below b* and missing just above (or the reverse)."""
    lo, hi = vol.box
    R = float(np.linalg.norm(hi - lo))
    w = random_unit(rng, m)
    u = unit(np.cross(w, random_unit(rng, m)))
    pivot = lo + rng.uniform(0.2, 0.8, (m, 3)) * (hi - lo)
    bs = np.linspace(-0.5 * R, 0.5 * R, samples)
    o = (pivot[:, None, :] + bs[None, :, None] * u[:, None, :] - R * w[:, None, :]).reshape(-1, 3)
    d = np.repeat(w, samples, axis=0)
    hit = _hits(vol, o, d, tmax=2 * R).reshape(m, samples)
    change = hit[:, 1:] != hit[:, :-1]
    has = change.any(axis=1)
    k = np.argmax(change, axis=1)
    sel = np.nonzero(has)[0]
    lo_b, hi_b = bs[k[sel]], bs[k[sel] + 1]
    hit_lo = hit[sel, k[sel]]
    for _ in range(iterations):
        mid = 0.5 * (lo_b + hi_b)
        h = _hits(vol, pivot[sel] + mid[:, None] * u[sel] - R * w[sel], w[sel], tmax=2 * R)
        same = h == hit_lo
        lo_b = np.where(same, mid, lo_b)
        hi_b = np.where(same, hi_b, mid)
    # orient u so that b < b* hits
    flip = ~hit_lo
    u_sel = np.where(flip[:, None], -u[sel], u[sel])
    b_star = np.where(flip, -0.5 * (lo_b + hi_b), 0.5 * (lo_b + hi_b))
    return pivot[sel], u_sel, w[sel], b_star, R


def grazing(vol, n, rng):
    """Rays offset by +-{1e-1, 1e-2, 1e-3, 1e-4} cells from silhouettes (both sides)."""
    m = max(8, n // 4)
    pivot, u, w, b_star, R = _silhouettes(vol, m, rng, iterations=30)
    k = b_star.size
    if k == 0:
        return _empty()
    per = int(np.ceil(n / k))
    offs = np.array([1e-1, 1e-2, 1e-3, 1e-4]) * vol.cell_size
    idx = np.repeat(np.arange(k), per)[:n]
    off = offs[rng.integers(0, offs.size, idx.size)] * rng.choice([-1.0, 1.0], idx.size)
    o = pivot[idx] + (b_star[idx] + off)[:, None] * u[idx] - R * w[idx]
    return (f32(o), f32(w[idx]), *_bounds(idx.size))


def _newton_tangent(vol, n, rng, rounds: int = 5):
    """Random rays shifted sideways until their closest local extremum of f touches iso."""
    lo, hi = vol.box
    size = hi - lo
    target = lo + rng.uniform(size=(n, 3)) * size
    o = 0.5 * (lo + hi) + 1.5 * np.linalg.norm(size) * random_unit(rng, n)
    d = unit(target - o)
    iso = iso32(vol.iso)
    sp = np.asarray(vol.spacing, dtype=np.float64)
    keep = np.ones(n, dtype=bool)
    for _ in range(rounds):
        ref = reference_crossings(vol.values, iso, o, d, vol.spacing, vol.offset)
        if ref.ext_ray.size == 0:
            return o[:0], d[:0]
        # the extremum with the smallest |f - iso| per ray
        order = np.lexsort((np.abs(ref.ext_f), ref.ext_ray))
        first = np.r_[True, ref.ext_ray[order][1:] != ref.ext_ray[order][:-1]]
        best = order[first]
        rays = ref.ext_ray[best]
        has = np.zeros(n, dtype=bool)
        has[rays] = True
        keep &= has
        e = np.zeros(n)
        t = np.zeros(n)
        e[rays] = ref.ext_f[best]
        t[rays] = ref.ext_t[best]
        g_grid = ref.origins_grid + t[:, None] * ref.directions_grid
        with np.errstate(invalid="ignore"):  # NaN (not finite) next to non-finite samples: not ok below
            grad = trilinear_gradient(vol.values, g_grid, spacing=vol.spacing)  # world units
            grad -= np.sum(grad * d, axis=1, keepdims=True) * d  # sideways only
            g2 = np.sum(grad * grad, axis=1)
        ok = keep & (g2 > 0)
        step = np.where(ok, -e / np.where(ok, g2, 1.0), 0.0)
        # never jump more than a cell per round
        limit = float(np.min(sp))
        glen = np.sqrt(np.where(ok, g2, 1.0))
        step = np.clip(step * glen, -limit, limit) / glen
        o = o + step[:, None] * np.where(ok[:, None], grad, 0.0)  # NaN gradients next to NaN samples
        keep &= ok
    ref = reference_crossings(vol.values, iso, o, d, vol.spacing, vol.offset)
    fin = vol.values[np.isfinite(vol.values)]
    tight = ref.min_extremum() < 1e-7 * max(float(fin.max() - fin.min()), 1e-30)
    sel = keep & tight
    return o[sel], d[sel]


def near_tangent(vol, n, rng):
    """Tangent rays: half at silhouettes (bisected to float64 precision), half Newton-shifted."""
    m = max(8, n // 2)
    pivot, u, w, b_star, R = _silhouettes(vol, m, rng, iterations=52)
    o1 = pivot + b_star[:, None] * u - R * w
    o2, d2 = _newton_tangent(vol, max(8, n - o1.shape[0]), rng)
    o = np.concatenate([o1, o2])[:n]
    d = np.concatenate([w, d2])[:n]
    if o.shape[0] == 0:
        return _empty()
    return (f32(o), f32(d), *_bounds(o.shape[0]))


def edges_corners(vol, n, rng):
    """Half through lattice points with integer grid directions, half through grid lines."""
    nn = _grid_n(vol)
    m = n // 2
    dc = rng.integers(-2, 3, size=(m, 3)).astype(np.float64)
    dc[np.all(dc == 0, axis=1)] = (1.0, 1.0, 1.0)
    pc = rng.integers(0, nn, size=(m, 3)).astype(np.float64)
    reach = np.ceil(np.max(nn) / np.min(np.where(dc != 0, np.abs(dc), np.inf), axis=1)) + 1
    oc = pc - reach[:, None] * dc
    oc[: m // 4] = pc[: m // 4]  # some start exactly on a corner
    k = n - m
    de = np.empty((k, 3))
    de[:, 0] = rng.choice([-2.0, -1.0, 1.0, 2.0], k)
    de[:, 1] = rng.choice([-2.0, -1.0, 1.0, 2.0], k)
    de[:, 2] = rng.integers(-32, 33, k) / 32.0
    pe = np.empty((k, 3))
    pe[:, :2] = rng.integers(0, nn[:2], size=(k, 2))
    pe[:, 2] = rng.uniform(0, nn[2] - 1, k)
    perm = rng.permutation(3)
    de, pe = de[:, perm], pe[:, perm]
    pe[:, perm[2]] = np.round(pe[:, perm[2]] * 32) / 32  # dyadic: exact in float32
    oe = pe - np.max(nn) * de
    og = np.concatenate([oc, oe])
    dg = np.concatenate([dc, de])
    o = f32(_to_world(vol, og))
    d = f32(dg * np.asarray(vol.spacing))
    return (o, d, *_bounds(n))


def inside(vol, n, rng):
    lo, hi = vol.box
    o = lo + rng.uniform(size=(n, 3)) * (hi - lo)
    return (f32(o), f32(random_unit(rng, n)), *_bounds(n))


def far(vol, n, rng):
    lo, hi = vol.box
    size = float(np.linalg.norm(hi - lo))
    o = 0.5 * (lo + hi) + 1000.0 * size * random_unit(rng, n)
    target = lo + rng.uniform(size=(n, 3)) * (hi - lo)
    return (f32(o), f32(unit(target - o)), *_bounds(n))


def scaled(vol, n, rng):
    o, d, tmin, tmax = camera(vol, n, rng, distance=1.8)
    s = np.where(rng.uniform(size=d.shape[0]) < 0.5, 1e-3, 1e3)
    return o, f32(d * s[:, None]), tmin, tmax


def _empty():
    z = np.zeros((0, 3))
    return z, z.copy(), np.zeros(0), np.zeros(0)


#: name -> family function, in report order.
FAMILIES: dict[str, Callable] = {
    "camera": camera,
    "axis": axis,
    "grazing": grazing,
    "near_tangent": near_tangent,
    "edges_corners": edges_corners,
    "inside": inside,
    "far": far,
    "scaled": scaled,
}
