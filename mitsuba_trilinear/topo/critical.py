"""Critical points of the piecewise-trilinear field over a grid, with what each does to the
topology of the level sets inside the grid box.

The field is trilinear in each cell: linear along every axis-parallel line, bilinear on every
face. Its critical points (in the sense of stratified Morse theory on the box, strata: cell
interiors, open faces, edges, vertices) are therefore:

* **vertices** -- read from the six neighbours alone: in each octant around a vertex the
  field's first-order part is ``sum_i (f(neighbour_i) - f(v)) |u_i|``, so the part of a small
  sphere where ``f > f(v)`` (the *upper link*) is the join of the upper neighbours along the
  three axes. A vertex is critical where, along every axis, both neighbours lie on one side
  (``index`` = the axes whose two neighbours are lower);
* **face saddles** -- the saddle of a face's bilinear patch, when one diagonal of the face is
  above the other; it is critical unless the field rises into one of the two cells beside the
  face and falls into the other (``index`` 1 where it rises into both, 2 where it falls into both);
* **body saddles** -- up to two per cell, where the trilinear gradient vanishes (a quadratic
  in one coordinate); a trilinear has no interior extrema, and the Hessian's sign pattern
  gives ``index`` 1 or 2;
* edges carry none: the field is linear along them.

Points on the box's faces, edges and corners have half (quarter, eighth) links; they count
where the field falls into the box (for superlevel sets) or rises into it (sublevel sets),
and are marked ``boundary``. For each point the change it makes to the Euler characteristic
of the superlevel set ``{f >= c}`` (and of the sublevel set) when ``c`` passes its value is
``1 - chi(upper link)`` (``1 - chi(lower link)``); the merges of components it causes are
edges between the vertices whose components it joins. ``tests/test_topology.py`` checks that
the changes over all points sum to the Euler characteristic of the box, 1.

Ties between samples are broken beforehand (:mod:`.field`), so every comparison is strict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Layers of the grid handled at once (bounds the memory of the face and cell passes).
SLAB = 16


@dataclass
class CriticalSet:
    """What :func:`critical_set` finds. Positions are grid coordinates ``(x, y, z)``."""

    position: np.ndarray  # (M, 3) float64
    value: np.ndarray  # (M,) float64, of the tie-broken field
    kind: np.ndarray  # (M,) "minimum" | "maximum" | "saddle"
    index: np.ndarray  # (M,) int8
    location: np.ndarray  # (M,) "vertex" | "face" | "body"
    boundary: np.ndarray  # (M,) bool: on the grid box's boundary
    upper_change: np.ndarray  # (M,) int8: Euler characteristic change of {f >= c}
    lower_change: np.ndarray  # (M,) int8: the same for {f <= c}
    upper_merges: tuple[np.ndarray, np.ndarray, np.ndarray]  # vertex a, vertex b, level
    lower_merges: tuple[np.ndarray, np.ndarray, np.ndarray]


class _Parts:
    """Critical points and merges collected part by part, joined at the end."""

    def __init__(self) -> None:
        self.points: list[tuple] = []
        self.upper: list[tuple] = []
        self.lower: list[tuple] = []

    def add(self, position, value, kind, index, location, boundary, up, low) -> None:
        if len(value):
            self.points.append((position, value, kind, index, location, boundary, up, low))

    def merges(self, side: list, a, b, level) -> None:
        if len(level):
            side.append((np.asarray(a, np.int64), np.asarray(b, np.int64), np.asarray(level, np.float64)))

    def result(self) -> CriticalSet:
        def join(parts, k, empty):
            return np.concatenate([p[k] for p in parts]) if parts else empty

        p = self.points
        cols = [join(p, 0, np.zeros((0, 3))), join(p, 1, np.zeros(0)), join(p, 2, np.zeros(0, "<U7")),
                join(p, 3, np.zeros(0, np.int8)), join(p, 4, np.zeros(0, "<U6")), join(p, 5, np.zeros(0, bool)),
                join(p, 6, np.zeros(0, np.int8)), join(p, 7, np.zeros(0, np.int8))]
        merges = [tuple(join(side, k, np.zeros(0, np.int64 if k < 2 else np.float64)) for k in range(3))
                  for side in (self.upper, self.lower)]
        return CriticalSet(*cols, upper_merges=merges[0], lower_merges=merges[1])


def critical_set(f: np.ndarray) -> CriticalSet:
    """The critical points of the trilinear field of the tie-broken samples ``f`` (``[z, y, x]``,
    float64, all values distinct; see :func:`.field.perturbed`)."""
    if f.ndim != 3 or min(f.shape) < 2:
        raise ValueError(f"values: expected a 3-D array with >= 2 samples per axis, got shape {f.shape}")
    parts = _Parts()
    _vertices(f, parts)
    for axis in range(3):
        _faces(f, axis, parts)
    _bodies(f, parts)
    return parts.result()


# -- vertices ---------------------------------------------------------------------------------

def _vertices(f: np.ndarray, parts: _Parts) -> None:
    up = np.zeros((3,) + f.shape, np.int8)  # upper neighbours along each axis
    have = np.zeros((3,) + f.shape, np.int8)  # neighbours along each axis (1 on the box's faces)
    for axis in range(3):
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        lo, hi = tuple(lo), tuple(hi)
        rising = f[hi] > f[lo]
        up[axis][lo] += rising  # the next neighbour is higher
        up[axis][hi] += ~rising  # the previous neighbour is higher
        have[axis][lo] += 1
        have[axis][hi] += 1
    low = have - up
    # the upper link is the join of the upper neighbour sets: reduced chi = prod(count - 1)
    upper_change = -np.prod(up.astype(np.int16) - 1, axis=0).astype(np.int8)
    lower_change = -np.prod(low.astype(np.int16) - 1, axis=0).astype(np.int8)
    critical = (upper_change != 0) | (lower_change != 0)
    z, y, x = np.nonzero(critical)
    u, lw, hv = up[:, z, y, x], low[:, z, y, x], have[:, z, y, x]
    boundary = np.any(hv == 1, axis=0)
    index = np.sum(lw == 2, axis=0).astype(np.int8)
    tangential = np.sum(hv == 2, axis=0)
    kind = np.where(index == 0, "minimum", np.where(index == tangential, "maximum", "saddle"))
    corner = tangential == 0  # a corner of the box: by its neighbours alone
    kind[corner] = np.where(np.all(u[:, corner] == 0, axis=0), "maximum", "minimum")
    index[corner & (kind == "maximum")] = 0
    parts.add(np.stack([x, y, z], axis=1).astype(np.float64), f[z, y, x], kind.astype("<U7"), index,
              np.full(len(z), "vertex"), boundary, upper_change[z, y, x], lower_change[z, y, x])
    # a disconnected upper link: exactly the two neighbours along one axis are higher
    shape = f.shape
    for side, count in ((parts.upper, up), (parts.lower, low)):
        for axis in range(3):
            others = [a for a in range(3) if a != axis]
            split = (count[axis] == 2) & (count[others[0]] == 0) & (count[others[1]] == 0)
            zz, yy, xx = np.nonzero(split)
            at = [zz, yy, xx]
            prev, nxt = list(at), list(at)
            prev[axis], nxt[axis] = at[axis] - 1, at[axis] + 1
            parts.merges(side, np.ravel_multi_index(prev, shape), np.ravel_multi_index(nxt, shape), f[zz, yy, xx])


# -- face saddles -----------------------------------------------------------------------------

def _bilinear(c00, c01, c10, c11, u, w):
    return c00 * (1 - u) * (1 - w) + c01 * u * (1 - w) + c10 * (1 - u) * w + c11 * u * w


def _faces(f: np.ndarray, normal: int, parts: _Parts) -> None:
    """Saddles of the faces whose normal is array axis ``normal``."""
    g = np.moveaxis(f, normal, 0)  # layers along the normal; axes (a, b) span the faces
    axes = [normal] + [a for a in range(3) if a != normal]
    layers = g.shape[0]
    for t0 in range(0, layers, SLAB):
        t1 = min(t0 + SLAB, layers)
        a00, a01, a10, a11 = g[t0:t1, :-1, :-1], g[t0:t1, :-1, 1:], g[t0:t1, 1:, :-1], g[t0:t1, 1:, 1:]
        first = (np.minimum(a00, a11) > np.maximum(a01, a10))  # diagonal 00-11 above 01-10
        second = (np.minimum(a01, a10) > np.maximum(a00, a11))
        tt, ii, jj = np.nonzero(first | second)
        if not len(tt):
            continue
        c00, c01, c10, c11 = (c[tt, ii, jj] for c in (a00, a01, a10, a11))
        high = first[tt, ii, jj]
        d = c00 - c01 - c10 + c11
        lower_max = np.where(high, np.maximum(c01, c10), np.maximum(c00, c11))
        upper_min = np.where(high, np.minimum(c00, c11), np.minimum(c01, c10))
        s = np.clip((c00 * c11 - c01 * c10) / d, lower_max, upper_min)
        u = np.clip((c00 - c10) / d, 0.0, 1.0)  # along b
        w = np.clip((c00 - c01) / d, 0.0, 1.0)  # along a
        t = tt + t0
        rises, sides = np.zeros(len(t), np.int8), np.zeros(len(t), np.int8)
        for step in (1, -1):  # into the cell beyond the face, then the one before it
            there = (t + step >= 0) & (t + step < layers)
            tn = np.clip(t + step, 0, layers - 1)
            slope = _bilinear(g[tn, ii, jj] - c00, g[tn, ii, jj + 1] - c01, g[tn, ii + 1, jj] - c10,
                              g[tn, ii + 1, jj + 1] - c11, u, w)
            rises += there & (slope > 0)
            sides += there
        falls = sides - rises
        up_change, low_change = rises - 1, falls - 1
        keep = (up_change != 0) | (low_change != 0)
        grid = np.zeros((len(t), 3))
        grid[:, axes[0]], grid[:, axes[1]], grid[:, axes[2]] = t, ii + w, jj + u
        boundary = sides == 1
        index = np.where(boundary | (rises == 2), 1, 2).astype(np.int8)
        k = keep
        parts.add(grid[k][:, ::-1], s[k], np.full(k.sum(), "saddle"), index[k], np.full(k.sum(), "face"),
                  boundary[k], up_change[k].astype(np.int8), low_change[k].astype(np.int8))

        def flat(ti, ai, bi):
            idx = [None, None, None]
            idx[axes[0]], idx[axes[1]], idx[axes[2]] = ti, ai, bi
            return np.ravel_multi_index(idx, f.shape)

        # corners on the upper diagonal join in {f >= s} where the field falls into every cell beside
        for side, where, diag_high in ((parts.upper, rises == 0, high), (parts.lower, falls == 0, ~high)):
            m = where
            first_pair = diag_high[m]  # the diagonal 00-11
            ta, ia, ja = t[m], ii[m], jj[m]
            a = np.where(first_pair, flat(ta, ia, ja), flat(ta, ia, ja + 1))
            b = np.where(first_pair, flat(ta, ia + 1, ja + 1), flat(ta, ia + 1, ja))
            parts.merges(side, a, b, s[m])


# -- body saddles -----------------------------------------------------------------------------

def _cell_terms(c):
    """Coefficients of ``f = a + bx x + by y + bz z + exy xy + eyz yz + exz xz + k xyz`` from the
    corners ``c[i, j, l]`` (offsets along z, y, x)."""
    a = c[0][0][0]
    bx, by, bz = c[0][0][1] - a, c[0][1][0] - a, c[1][0][0] - a
    exy = c[0][1][1] - c[0][1][0] - c[0][0][1] + a
    eyz = c[1][1][0] - c[1][0][0] - c[0][1][0] + a
    exz = c[1][0][1] - c[1][0][0] - c[0][0][1] + a
    k = c[1][1][1] - c[1][1][0] - c[1][0][1] - c[0][1][1] + c[1][0][0] + c[0][1][0] + c[0][0][1] - a
    return a, bx, by, bz, exy, eyz, exz, k


def _cell_value(t, x, y, z):
    a, bx, by, bz, exy, eyz, exz, k = t
    return a + bx * x + by * y + bz * z + exy * x * y + eyz * y * z + exz * x * z + k * x * y * z


def _cell_gradient(t, x, y, z):
    _, bx, by, bz, exy, eyz, exz, k = t
    return (bx + exy * y + exz * z + k * y * z, by + exy * x + eyz * z + k * x * z, bz + eyz * y + exz * x + k * x * y)


def _corners(block: np.ndarray):
    return [[[block[i:block.shape[0] - 1 + i, j:block.shape[1] - 1 + j, l:block.shape[2] - 1 + l]
              for l in (0, 1)] for j in (0, 1)] for i in (0, 1)]


def _seeds(c) -> list[tuple[np.ndarray, np.ndarray]]:
    """First guesses of the body saddles of the cells with corners ``c[i][j][l]`` (arrays of
    one shape; offsets along z, y, x): eliminate x and y (the first two gradient equations are
    linear in them), leaving a quadratic in z. Returns flat cell indices and ``(x, y, z)``
    guesses near the cell."""
    _, bx, by, bz, exy, eyz, exz, k = _cell_terms(c)
    g = bz * k - exz * eyz
    a2, a1 = k * g, 2 * exy * g
    a0 = bz * exy * exy - exy * (eyz * bx + exz * by) + k * bx * by
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        disc = a1 * a1 - 4 * a2 * a0
        q = -0.5 * (a1 + np.copysign(np.sqrt(np.where(disc >= 0, disc, np.nan)), a1))
        quadratic = np.abs(a2) > 0
        # where the two roots nearly meet, the discriminant is rounding noise: both sides of
        # the parabola's vertex as well
        tight = (np.abs(disc) <= 1e-6 * (a1 * a1 + 4 * np.abs(a2 * a0))) & quadratic
        vertex = np.where(tight, -a1 / (2 * a2), np.nan)
        half = np.sqrt(np.abs(disc)) / (2 * np.abs(a2))
        roots = [np.where(quadratic, q / a2, -a0 / a1), np.where(quadratic, a0 / q, np.nan),
                 vertex - half, vertex + half]
    out = []
    for zr in roots:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            m = exy + k * zr
            x = -(by + eyz * zr) / m
            y = -(bx + exz * zr) / m
        near = np.isfinite(x) & np.isfinite(y) & np.isfinite(zr)
        for v in (x, y, zr):
            near &= (v > -0.05) & (v < 1.05)
        out.append((np.flatnonzero(near), np.stack([x[near], y[near], zr[near]], axis=1)))
    return out


#: The three eliminations: the quadratic's variable is array axis ``perm[0]``.
_PERMUTATIONS = ((0, 1, 2), (1, 0, 2), (2, 1, 0))

#: Cells whose corner values span more than this many times their smallest edge difference
#: (a plateau's tie-break beside real data) are searched from all eight corners too.
STIFF = 1e6


def _guesses(c, flips=(False, False, False)) -> tuple[np.ndarray, np.ndarray]:
    """Guesses of every elimination for the corners ``c``, seen with the axes ``flips`` (z, y, x)
    reversed; as flat cell indices and ``(x, y, z)`` in the unflipped cell."""
    cells, guesses = [], []
    for perm in _PERMUTATIONS:
        view = [[[None, None] for _ in (0, 1)] for _ in (0, 1)]
        for i, j, l in np.ndindex(2, 2, 2):
            o = [i, j, l]  # offsets along the view's axes
            src = [0, 0, 0]
            src[perm[0]], src[perm[1]], src[perm[2]] = o
            src = [1 - v if flip else v for v, flip in zip(src, flips)]
            view[i][j][l] = c[src[0]][src[1]][src[2]]
        for cell, p in _seeds(view):
            local = [None, None, None]  # coordinates along the array axes z, y, x
            local[perm[0]], local[perm[1]], local[perm[2]] = p[:, 2], p[:, 1], p[:, 0]
            local = [1 - v if flip else v for v, flip in zip(local, flips)]
            cells.append(cell)
            guesses.append(np.stack([local[2], local[1], local[0]], axis=1))
    return np.concatenate(cells), np.concatenate(guesses)


def _bodies(f: np.ndarray, parts: _Parts) -> None:
    """Body saddles, slab by slab. The elimination is ill-conditioned where ``exy + k z``
    nearly vanishes at a root, so it is done with z, y and x as the quadratic's variable, and
    for stiff cells (:data:`STIFF`) from each corner too; every guess is polished by Newton
    steps on grad f = 0 in the cell, kept if inside, and counted once."""
    nz = f.shape[0]
    for z0 in range(0, nz - 1, SLAB):
        z1 = min(z0 + SLAB, nz - 1)
        full = _corners(f[z0:z1 + 1])
        shape = full[0][0][0].shape
        # df/dx is bilinear in (y, z), so over the cell it lies between its values at the four
        # x-edges: the edge differences. Where those four share a sign (on any axis) the
        # gradient cannot vanish in the cell: most cells of smooth data.
        x_edges = [full[i][j][1] - full[i][j][0] for i in (0, 1) for j in (0, 1)]
        y_edges = [full[i][1][l] - full[i][0][l] for i in (0, 1) for l in (0, 1)]
        z_edges = [full[1][j][l] - full[0][j][l] for j in (0, 1) for l in (0, 1)]
        possible = np.ones(shape, bool)
        for edges in (x_edges, y_edges, z_edges):
            rising = np.all([e > 0 for e in edges], axis=0)
            falling = np.all([e < 0 for e in edges], axis=0)
            possible &= ~(rising | falling)
        cells = np.flatnonzero(possible)
        if not len(cells):
            continue
        c = [[[v.ravel()[cells] for v in row] for row in plane] for plane in full]
        terms = _cell_terms(c)
        key, p = _guesses(c)
        flat = c
        values = np.stack([v for plane in flat for row in plane for v in row])
        edges = np.concatenate([np.abs(flat[0][j][l] - flat[1][j][l])[None] for j in (0, 1) for l in (0, 1)] +
                               [np.abs(flat[i][0][l] - flat[i][1][l])[None] for i in (0, 1) for l in (0, 1)] +
                               [np.abs(flat[i][j][0] - flat[i][j][1])[None] for i in (0, 1) for j in (0, 1)])
        stiff = np.flatnonzero(np.ptp(values, axis=0) > STIFF * edges.min(axis=0))
        if len(stiff):
            sub = [[[v[stiff] for v in row] for row in plane] for plane in flat]
            more = [_guesses(sub, flips) for flips in np.ndindex(2, 2, 2) if any(flips)]
            key = np.concatenate([key] + [stiff[k] for k, _ in more])
            p = np.concatenate([p] + [g for _, g in more])
        t = tuple(v.ravel()[key] for v in terms)
        p = _polish(t, p)
        inside = np.all((p > 0) & (p < 1), axis=1)
        key, p, t = key[inside], p[inside], tuple(v[inside] for v in t)
        # A root found from two guesses: same cell, same Hessian sign, and close (Newton settles
        # only to a few digits where the root is nearly degenerate; a nearly double root's twin
        # has the other sign).
        a, b, c = _mixed(t, p[:, 0], p[:, 1], p[:, 2])
        sign = np.sign(a * b * c)
        order = np.lexsort((p[:, 2], p[:, 1], p[:, 0], sign, key))
        key, p, t, sign = key[order], p[order], tuple(v[order] for v in t), sign[order]
        again = np.zeros(len(key), bool)
        again[1:] = (key[1:] == key[:-1]) & (sign[1:] == sign[:-1]) & np.all(np.abs(p[1:] - p[:-1]) < 1e-4, axis=1)
        if np.any(~again):
            keep = ~again
            cz, cy, cx = np.unravel_index(cells[key[keep]], shape)
            _body_points(f, parts, tuple(v[keep] for v in t), cz + z0, cy, cx, *p[keep].T)


def _mixed(t, x, y, z):
    """The Hessian's off-diagonal entries ``f_xy, f_xz, f_yz`` (its diagonal is zero)."""
    _, _, _, _, exy, eyz, exz, k = t
    return exy + k * z, exz + k * y, eyz + k * x


def _polish(t, p: np.ndarray, steps: int = 8) -> np.ndarray:
    """Newton steps towards grad f = 0 from ``p`` (``(x, y, z)`` rows); rows that do not
    settle become NaN. The Hessian [[0, a, b], [a, 0, c], [b, c, 0]] has the inverse
    [[-c^2, bc, ac], [bc, -b^2, ab], [ac, ab, -a^2]] / (2abc)."""
    x, y, z = (p[:, n].copy() for n in range(3))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(steps):
            gx, gy, gz = _cell_gradient(t, x, y, z)
            a, b, c = _mixed(t, x, y, z)
            d = 2 * a * b * c
            x = x + (c * c * gx - b * c * gy - a * c * gz) / d
            y = y + (-b * c * gx + b * b * gy - a * b * gz) / d
            z = z + (-a * c * gx - a * b * gy + a * a * gz) / d
            lost = ~((x > -1) & (x < 2) & (y > -1) & (y < 2) & (z > -1) & (z < 2))
            x[lost] = y[lost] = z[lost] = np.nan  # wandered off: not this cell's root
        scale = np.abs(np.stack(t[1:])).max(axis=0)
        g = np.abs(np.stack(_cell_gradient(t, x, y, z))).max(axis=0)
        settled = g <= 1e-12 * np.maximum(scale, 1e-300)
    return np.where(settled[:, None], np.stack([x, y, z], axis=1), np.nan)


def _body_points(f, parts, t, cz, cy, cx, px, py, pz) -> None:
    fxy, fxz, fyz = _mixed(t, px, py, pz)
    det = 2 * fxy * fxz * fyz
    ok = det != 0  # nondegenerate
    if not ok.any():
        return
    t = tuple(v[ok] for v in t)
    cz, cy, cx, px, py, pz, det = cz[ok], cy[ok], cx[ok], px[ok], py[ok], pz[ok], det[ok]
    fxy, fxz, fyz = fxy[ok], fxz[ok], fyz[ok]
    s = _cell_value(t, px, py, pz)
    # det > 0: eigenvalues (+, -, -), index 2, the upper link is two points (a merge above)
    index = np.where(det > 0, 2, 1).astype(np.int8)
    up_change = np.where(det > 0, -1, 1).astype(np.int8)
    position = np.stack([cx + px, cy + py, cz + pz], axis=1)
    parts.add(position, s, np.full(len(s), "saddle"), index, np.full(len(s), "body"), np.zeros(len(s), bool),
              up_change, -up_change)
    hessian = np.zeros((len(s), 3, 3))
    hessian[:, 0, 1] = hessian[:, 1, 0] = fxy
    hessian[:, 0, 2] = hessian[:, 2, 0] = fxz
    hessian[:, 1, 2] = hessian[:, 2, 1] = fyz
    eigval, eigvec = np.linalg.eigh(hessian)
    start = np.stack([px, py, pz], axis=1)
    for side, sel, col, sign in ((parts.upper, det > 0, 2, 1.0), (parts.lower, det < 0, 0, -1.0)):
        if not sel.any():
            continue
        # the lone eigen-direction of the link's two points: the largest (smallest) eigenvalue
        direction = eigvec[sel][:, :, col]
        ends = [_climb(tuple(v[sel] for v in t), start[sel] + e * _step(start[sel], direction) * direction, sign)
                for e in (1.0, -1.0)]
        base = np.stack([cz[sel], cy[sel], cx[sel]])
        a, b = (np.ravel_multi_index(tuple(base + end[:, ::-1].T), f.shape) for end in ends)
        parts.merges(side, a, b, s[sel])


def _step(start: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """A step along ``direction`` small against the cell, and short of its faces."""
    room = np.minimum(start, 1 - start).min(axis=1)
    return np.minimum(1e-4, 0.5 * room)[:, None]


def _climb(t, p: np.ndarray, sign: float) -> np.ndarray:
    """The cell corner (offsets, ``(x, y, z)`` order) reached from ``p`` by moving along one axis
    at a time towards higher (``sign`` 1) or lower (-1) values: the field is linear along each
    such segment, so it only rises (falls) on the way."""
    p = p.copy()
    free = np.ones(p.shape, bool)
    rows = np.arange(len(p))
    for _ in range(3):
        g = sign * np.stack(_cell_gradient(t, p[:, 0], p[:, 1], p[:, 2]), axis=1)
        axis = np.argmax(np.where(free, np.abs(g), -1.0), axis=1)
        p[rows, axis] = np.where(g[rows, axis] >= 0, 1.0, 0.0)
        free[rows, axis] = False
    return p.astype(np.int64)
