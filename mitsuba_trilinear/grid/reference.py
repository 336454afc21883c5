"""Independent float64 reference for ray / trilinear-isosurface intersection.

Pure numpy, no drjit, no code shared with the kernel (it lives in the package
so that the benchmark in :mod:`mitsuba_trilinear.bench` can use it; it shares
only the input checks, :func:`~mitsuba_trilinear.hits.validated_rays` and
:func:`~mitsuba_trilinear.checks.as_triple`). It is meant to be
slow-but-sure: every crossing of every ray is found.

Conventions
-----------
* ``values`` has shape ``(nz, ny, nx)`` and is indexed ``values[k, j, i]``.
  Sample ``(i, j, k)`` sits at world ``offset + (i*sx, j*sy, k*sz)``.
* Inside a cell the field is the trilinear interpolant of its 8 corners.
* A ray is ``o + t*d``; ``d`` need not be unit length and ``t`` is measured in
  units of ``d``.
* A *crossing* is a ``t`` in ``[tmin, tmax]`` (and inside the grid box) where
  ``f - iso`` changes sign; ``f >= iso`` counts as "inside". Cells touching a
  non-finite sample never produce crossings.

Method
------
The ray is mapped to grid coordinates ``g = (x - offset) / spacing`` (``t`` is
unchanged, the grid-space direction is ``d / spacing``), clipped to the box
``[0, n-1]^3`` and to ``[tmin, tmax]``, and cut at every grid-plane crossing
into pieces, each inside one cell. In a piece, with ``s = t - t_start``, the
local cell coordinates are linear in ``s``, so the trilinear interpolant is a
cubic in ``s`` whose power coefficients are formed exactly by nesting the three
linear interpolations (x, then y, then z). Each piece is cut at the real roots
of the cubic's derivative into monotone sub-pieces; a sub-piece whose end
values differ in sign holds exactly one crossing, found by float64 bisection
(60 halvings, far below 1e-14 cells).

Values at piece boundaries are taken once (from the piece that starts there)
and shared by both neighbouring pieces, so a sign change that happens exactly
at a boundary, or within rounding of it, is counted exactly once.

Besides the crossings the reference reports the local extrema of ``f`` along
each ray — interior critical points of the cubics and "kinks" at piece
boundaries where the directional derivative changes sign — so that tests can
recognise rays that pass within floating-point noise of tangency;
:func:`near_tangent` is that test (the one definition of "float32 noise of
tangency" used by the accuracy tests and the benchmark).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..checks import as_triple
from ..hits import validated_rays

__all__ = ["Reference", "reference_crossings", "to_grid", "trilinear", "trilinear_gradient", "cell_of_points",
           "near_tangent", "Tangency", "field_stats", "f32", "iso32", "ulp32", "EPS32"]

_BISECTIONS = 60


def _triple(x, name: str) -> np.ndarray:
    return np.array(as_triple(x, name))


def to_grid(points, spacing=(1, 1, 1), offset=(0, 0, 0)) -> np.ndarray:
    """World points (N, 3) -> grid coordinates (float64)."""
    return (np.asarray(points, dtype=np.float64) - _triple(offset, "offset")) / _triple(spacing, "spacing")


def cell_of_points(values_shape, g) -> np.ndarray:
    """Integer cell (i, j, k) containing grid points ``g`` (N, 3), clipped to the grid."""
    nz, ny, nx = values_shape
    hi = np.array([nx - 2, ny - 2, nz - 2])
    return np.clip(np.floor(g), 0, hi).astype(np.int64)


def _corners(v: np.ndarray, cell: np.ndarray):
    """The 8 corner values c[dk][dj][di] of cells (N, 3) = (i, j, k)."""
    i, j, k = cell[:, 0], cell[:, 1], cell[:, 2]
    return [[[v[k + dk, j + dj, i + di] for di in (0, 1)] for dj in (0, 1)] for dk in (0, 1)]


def _cell_and_local(values, g, cell=None):
    """The corner values of the cell holding each grid point ``g`` (N, 3) (or of ``cell``) and
    the point's local coordinates ``ux, uy, uz`` in that cell, in float64."""
    v = np.asarray(values, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    if cell is None:
        cell = cell_of_points(v.shape, g)
    u = g - cell
    return _corners(v, cell), u[:, 0], u[:, 1], u[:, 2]


def trilinear(values, g, cell=None) -> np.ndarray:
    """Trilinear interpolant (float64) at grid points ``g`` (N, 3), in ``cell`` (default: containing cell)."""
    c, ux, uy, uz = _cell_and_local(values, g, cell)
    e = [[c[dk][dj][0] + (c[dk][dj][1] - c[dk][dj][0]) * ux for dj in (0, 1)] for dk in (0, 1)]
    q = [e[dk][0] + (e[dk][1] - e[dk][0]) * uy for dk in (0, 1)]
    return q[0] + (q[1] - q[0]) * uz


def trilinear_gradient(values, g, cell=None, spacing=(1, 1, 1)) -> np.ndarray:
    """Gradient (N, 3) of the trilinear interpolant at grid points ``g``, in world units.

    ``spacing`` converts d/d(grid) into d/d(world). With the default spacing the
    result is the gradient in grid (cell) units.
    """
    c, ux, uy, uz = _cell_and_local(values, g, cell)
    wx = (1 - ux, ux)
    wy = (1 - uy, uy)
    wz = (1 - uz, uz)
    gx = sum((c[dk][dj][1] - c[dk][dj][0]) * wy[dj] * wz[dk] for dj in (0, 1) for dk in (0, 1))
    gy = sum((c[dk][1][di] - c[dk][0][di]) * wx[di] * wz[dk] for di in (0, 1) for dk in (0, 1))
    gz = sum((c[1][dj][di] - c[0][dj][di]) * wx[di] * wy[dj] for di in (0, 1) for dj in (0, 1))
    return np.stack([gx, gy, gz], axis=1) / _triple(spacing, "spacing")


@dataclass
class Reference:
    """All crossings and local extrema of a batch of rays (flat, grouped by ray, increasing t)."""

    n_rays: int
    shape: tuple  # (nz, ny, nx)
    origins_grid: np.ndarray  # (N, 3) float64
    directions_grid: np.ndarray  # (N, 3) float64
    t_enter: np.ndarray  # (N,) start of the clipped t-range (inf where empty)
    t_exit: np.ndarray  # (N,) end of the clipped t-range (-inf where empty)
    f_enter: np.ndarray  # (N,) f - iso at t_enter (nan where empty / NaN cell)
    f_exit: np.ndarray  # (N,) f - iso at t_exit
    t_bad: np.ndarray  # (N,) t where the ray first enters a cell touching a non-finite sample (inf if never)
    cross_ray: np.ndarray  # (C,) ray index of each crossing
    cross_t: np.ndarray  # (C,) t of each crossing
    cross_slope: np.ndarray  # (C,) df/dt at the crossing (per unit t)
    cross_cell: np.ndarray  # (C,) flat cell index ((k*(ny-1) + j)*(nx-1) + i)
    ext_ray: np.ndarray  # (E,) ray index of each local extremum of f along the ray
    ext_t: np.ndarray  # (E,) its t
    ext_f: np.ndarray  # (E,) f - iso there

    # ---- per-ray summaries -------------------------------------------------
    @property
    def n_crossings(self) -> np.ndarray:
        return np.bincount(self.cross_ray, minlength=self.n_rays)

    def _first_index(self) -> np.ndarray:
        """Index into cross_* of each ray's first crossing, -1 where none."""
        idx = np.full(self.n_rays, -1, dtype=np.int64)
        if self.cross_ray.size:
            first = np.r_[True, self.cross_ray[1:] != self.cross_ray[:-1]]
            idx[self.cross_ray[first]] = np.nonzero(first)[0]
        return idx

    def _at_first(self, per_crossing: np.ndarray, fill: float) -> np.ndarray:
        """(N,) ``per_crossing`` at each ray's first crossing, ``fill`` where none."""
        idx = self._first_index()
        out = np.full(self.n_rays, fill)
        ok = idx >= 0
        out[ok] = per_crossing[idx[ok]]
        return out

    @property
    def t_first(self) -> np.ndarray:
        """(N,) t of each ray's first crossing, inf where none."""
        return self._at_first(self.cross_t, np.inf)

    @property
    def slope_first(self) -> np.ndarray:
        """(N,) df/dt at the first crossing, per unit t (nan where none)."""
        return self._at_first(self.cross_slope, np.nan)

    @property
    def slope_first_cells(self) -> np.ndarray:
        """(N,) |df/ds| at the first crossing with s the grid-space arc length (cell units)."""
        speed = np.linalg.norm(self.directions_grid, axis=1)
        return np.abs(self.slope_first) / speed

    @property
    def cell_first(self) -> np.ndarray:
        """(N,) flat cell index of the first crossing, -1 where none."""
        return self._at_first(self.cross_cell, -1).astype(np.int64)

    def t_nth(self, n: int) -> np.ndarray:
        """(N,) t of each ray's n-th crossing (n = 0 is the first), inf where there are fewer."""
        idx = self._first_index()
        out = np.full(self.n_rays, np.inf)
        counts = self.n_crossings
        ok = (idx >= 0) & (counts > n)
        out[ok] = self.cross_t[idx[ok] + n]
        return out

    def crossings(self, ray: int) -> np.ndarray:
        """All crossing t of one ray."""
        return self.cross_t[self.cross_ray == ray]

    @property
    def crossings_list(self) -> list:
        """All crossings as a list of arrays, one per ray."""
        splits = np.searchsorted(self.cross_ray, np.arange(1, self.n_rays))
        return np.split(self.cross_t, splits)

    def point_grid(self, t) -> np.ndarray:
        """Grid coordinates of ``o + t d`` for per-ray ``t`` (N,)."""
        t = np.asarray(t, dtype=np.float64)
        return self.origins_grid + t[:, None] * self.directions_grid

    def min_extremum(self, t_limit=None) -> np.ndarray:
        """(N,) min |f - iso| over the local extrema of f with t <= t_limit (per ray; inf if none)."""
        out = np.full(self.n_rays, np.inf)
        if self.ext_ray.size == 0:
            return out
        sel = np.ones(self.ext_ray.size, dtype=bool)
        if t_limit is not None:
            lim = np.broadcast_to(np.asarray(t_limit, dtype=np.float64), (self.n_rays,))
            sel = self.ext_t <= lim[self.ext_ray]
        np.minimum.at(out, self.ext_ray[sel], np.abs(self.ext_f[sel]))
        return out


def _cubic_eval(c, s):
    c0, c1, c2, c3 = c
    return ((c3 * s + c2) * s + c1) * s + c0


def _cubic_deriv(c, s):
    _, c1, c2, c3 = c
    return (3.0 * c3 * s + 2.0 * c2) * s + c1


def reference_crossings(
    values,
    iso,
    origins,
    directions,
    spacing=(1, 1, 1),
    offset=(0, 0, 0),
    tmin=0.0,
    tmax=np.inf,
    chunk: int = 2048,
) -> Reference:
    """Every crossing of ``f = iso`` along each ray, in float64.

    ``origins``/``directions`` are (N, 3) world-space arrays; ``tmin``/``tmax``
    are scalars or (N,) arrays. Returns a :class:`Reference`.
    """
    v = np.asarray(values, dtype=np.float64) - float(iso)
    if v.ndim != 3 or min(v.shape) < 2:
        raise ValueError(f"values: expected a 3-D array with >= 2 samples per axis, got {v.shape}")
    nz, ny, nx = v.shape
    nvec = np.array([nx, ny, nz], dtype=np.float64)
    sp = _triple(spacing, "spacing")
    off = _triple(offset, "offset")
    o, d, TMIN, TMAX = validated_rays(origins, directions, tmin, tmax)
    O = (o - off) / sp
    D = d / sp
    N = O.shape[0]

    t_enter = np.full(N, np.inf)
    t_exit = np.full(N, -np.inf)
    f_enter = np.full(N, np.nan)
    f_exit = np.full(N, np.nan)
    t_bad = np.full(N, np.inf)
    parts = {k: [] for k in ("cross_ray", "cross_t", "cross_slope", "cross_cell", "ext_ray", "ext_t", "ext_f")}

    for start in range(0, N, chunk):
        stop = min(N, start + chunk)
        res = _chunk(v, nvec, O[start:stop], D[start:stop], TMIN[start:stop], TMAX[start:stop])
        t_enter[start:stop] = res.t_enter
        t_exit[start:stop] = res.t_exit
        f_enter[start:stop] = res.f_enter
        f_exit[start:stop] = res.f_exit
        t_bad[start:stop] = res.t_bad
        for key in parts:
            part = getattr(res, key)
            parts[key].append(part + start if key.endswith("_ray") else part)

    def cat(key, dtype):
        return np.concatenate(parts[key]).astype(dtype) if parts[key] else np.zeros(0, dtype)

    return Reference(
        n_rays=N,
        shape=v.shape,
        origins_grid=O,
        directions_grid=D,
        t_enter=t_enter,
        t_exit=t_exit,
        f_enter=f_enter,
        f_exit=f_exit,
        t_bad=t_bad,
        cross_ray=cat("cross_ray", np.int64),
        cross_t=cat("cross_t", np.float64),
        cross_slope=cat("cross_slope", np.float64),
        cross_cell=cat("cross_cell", np.int64),
        ext_ray=cat("ext_ray", np.int64),
        ext_t=cat("ext_t", np.float64),
        ext_f=cat("ext_f", np.float64),
    )


@dataclass
class _Chunk:
    """:func:`_chunk`'s part of a :class:`Reference` (ray indices local to the chunk)."""

    t_enter: np.ndarray
    t_exit: np.ndarray
    f_enter: np.ndarray
    f_exit: np.ndarray
    t_bad: np.ndarray
    cross_ray: np.ndarray
    cross_t: np.ndarray
    cross_slope: np.ndarray
    cross_cell: np.ndarray
    ext_ray: np.ndarray
    ext_t: np.ndarray
    ext_f: np.ndarray


def _chunk(v, nvec, O, D, TMIN, TMAX) -> _Chunk:
    R = O.shape[0]
    _, ny, nx = v.shape
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # ---- clip to the box [0, n-1]^3 and to [tmin, tmax] ------------------
        lo = TMIN.copy()
        hi = TMAX.copy()
        for a in range(3):
            da, oa = D[:, a], O[:, a]
            moving = da != 0
            inside = (oa >= 0) & (oa <= nvec[a] - 1)
            ta = (0.0 - oa) / da
            tb = (nvec[a] - 1 - oa) / da
            lo = np.maximum(lo, np.where(moving, np.minimum(ta, tb), np.where(inside, -np.inf, np.inf)))
            hi = np.minimum(hi, np.where(moving, np.maximum(ta, tb), np.where(inside, np.inf, -np.inf)))
        valid = (lo < hi) & np.isfinite(lo) & np.isfinite(hi)
        t_enter = np.where(valid, lo, np.inf)
        t_exit = np.where(valid, hi, -np.inf)

        # ---- every grid-plane crossing strictly inside the clipped range ------
        cols = [np.where(valid, lo, np.inf)[:, None]]
        for a in range(3):
            m = np.arange(int(nvec[a]), dtype=np.float64)
            tp = (m[None, :] - O[:, a, None]) / D[:, a, None]
            keep = (tp > lo[:, None]) & (tp < hi[:, None]) & valid[:, None]
            cols.append(np.where(keep, tp, np.inf))
        cols.append(np.where(valid, hi, np.inf)[:, None])
        T = np.concatenate(cols, axis=1)
        T.sort(axis=1)
        width = int(np.isfinite(T).sum(axis=1).max()) if R else 0
        empty_i = np.zeros(0, np.int64)
        empty_f = np.zeros(0)
        if width < 2:
            return _Chunk(t_enter, t_exit, np.full(R, np.nan), np.full(R, np.nan), np.full(R, np.inf),
                          empty_i, empty_f, empty_f, empty_i, empty_i, empty_f, empty_f)
        T = T[:, :width]

        # ---- pieces (one cell each), grouped by ray in increasing t ----------
        pm = np.isfinite(T[:, 1:])
        rows, _ = np.nonzero(pm)
        t0 = T[:, :-1][pm]
        t1 = T[:, 1:][pm]
        L = t1 - t0
        o = O[rows]
        d = D[rows]
        tm = 0.5 * (t0 + t1)
        cell = np.clip(np.floor(o + tm[:, None] * d), 0, nvec - 2).astype(np.int64)
        P0 = o + t0[:, None] * d - cell

        # ---- the cubic f(s), s = t - t0, by nested linear interpolation -------
        c = _corners(v, cell)
        px, py, pz = P0[:, 0], P0[:, 1], P0[:, 2]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        # along x: e[dk][dj] = a0 + a1 s
        e = []
        for dk in (0, 1):
            row = []
            for dj in (0, 1):
                c0, c1 = c[dk][dj][0], c[dk][dj][1]
                delta = c1 - c0
                row.append((c0 + delta * px, delta * dx))
            e.append(row)
        # along y: q[dk] = b0 + b1 s + b2 s^2
        q = []
        for dk in (0, 1):
            (a00, a01), (a10, a11) = e[dk][0], e[dk][1]
            b0, b1 = a10 - a00, a11 - a01  # linear difference
            q.append((a00 + b0 * py, a01 + b0 * dy + b1 * py, b1 * dy))
        # along z: f = k0 + k1 s + k2 s^2 + k3 s^3
        (q00, q01, q02), (q10, q11, q12) = q
        w0, w1, w2 = q10 - q00, q11 - q01, q12 - q02
        k0 = q00 + w0 * pz
        k1 = q01 + w0 * dz + w1 * pz
        k2 = q02 + w1 * dz + w2 * pz
        k3 = w2 * dz
        coef = (k0, k1, k2, k3)
        good = np.isfinite(k0) & np.isfinite(k1) & np.isfinite(k2) & np.isfinite(k3)
        for plane in c:
            for line in plane:
                for corner in line:
                    good &= np.isfinite(corner)
        t_bad = np.full(R, np.inf)
        np.minimum.at(t_bad, rows[~good], t0[~good])

        f_start = k0
        f_end = _cubic_eval(coef, L)
        npcs = rows.size
        first_of_ray = np.r_[True, rows[1:] != rows[:-1]]
        last_of_ray = np.r_[rows[1:] != rows[:-1], True]

        # shared boundary values: start of piece p+1 (if finite) else end of piece p
        nxt_start = np.r_[f_start[1:], np.nan]
        g_end = np.where(last_of_ray | ~np.isfinite(nxt_start), f_end, nxt_start)
        prv_end = np.r_[np.nan, g_end[:-1]]
        g_start = np.where(first_of_ray, f_start, np.where(np.isfinite(f_start), f_start, prv_end))

        # ---- critical points of the cubic inside (0, L) ----------------------
        A, B, C = 3.0 * k3, 2.0 * k2, k1
        disc = B * B - 4.0 * A * C
        sq = np.sqrt(np.maximum(disc, 0.0))
        qq = -0.5 * (B + np.where(B >= 0, 1.0, -1.0) * sq)
        r1 = qq / A
        r2 = C / qq
        has_real = disc >= 0
        r1 = np.where(has_real & (r1 > 0) & (r1 < L) & good, r1, np.nan)
        r2 = np.where(has_real & (r2 > 0) & (r2 < L) & good, r2, np.nan)
        ra = np.fmin(r1, r2)
        rb = np.fmax(r1, r2)
        ra_ok = np.isfinite(ra)
        rb_ok = np.isfinite(rb) & (rb != ra)
        va = _cubic_eval(coef, ra)
        vb = _cubic_eval(coef, rb)
        # breakpoints with carry-forward of invalid ones
        s1 = np.where(ra_ok, ra, 0.0)
        v1 = np.where(ra_ok, va, g_start)
        s2 = np.where(rb_ok, rb, s1)
        v2 = np.where(rb_ok, vb, v1)
        S = np.stack([np.zeros(npcs), s1, s2, L], axis=1)
        V = np.stack([g_start, v1, v2, g_end], axis=1)

        # ---- crossings: sign changes across monotone sub-pieces ---------------
        vlo, vhi = V[:, :-1], V[:, 1:]
        cross = (np.isfinite(vlo) & np.isfinite(vhi) & ((vlo >= 0) != (vhi >= 0))) & good[:, None]
        pi, sub = np.nonzero(cross)
        a = S[pi, sub]
        b = S[pi, sub + 1]
        inside0 = vlo[pi, sub] >= 0
        cc = tuple(k[pi] for k in coef)
        for _ in range(_BISECTIONS):
            mid = 0.5 * (a + b)
            same = (_cubic_eval(cc, mid) >= 0) == inside0
            a = np.where(same, mid, a)
            b = np.where(same, b, mid)
        sroot = 0.5 * (a + b)
        cross_t = t0[pi] + sroot
        cross_slope = _cubic_deriv(cc, sroot)
        ci = cell[pi]
        cross_cell = (ci[:, 2] * (ny - 1) + ci[:, 1]) * (nx - 1) + ci[:, 0]
        cross_ray = rows[pi]

        # ---- local extrema: interior critical points (simple roots) and kinks --
        ext_int = good & (disc > 0)
        e_ray = [rows[ext_int & np.isfinite(r1)], rows[ext_int & np.isfinite(r2)]]
        e_t = [(t0 + r1)[ext_int & np.isfinite(r1)], (t0 + r2)[ext_int & np.isfinite(r2)]]
        e_f = [_cubic_eval(coef, r1)[ext_int & np.isfinite(r1)], _cubic_eval(coef, r2)[ext_int & np.isfinite(r2)]]
        dl = _cubic_deriv(coef, L)  # derivative at the end of piece p
        dr_next = np.r_[k1[1:], np.nan]  # derivative at the start of piece p+1
        good_next = np.r_[good[1:], False]
        kink = ~last_of_ray & good & good_next & (dl * dr_next <= 0)
        e_ray.append(rows[kink])
        e_t.append(t1[kink])
        e_f.append(g_end[kink])
        ext_ray = np.concatenate(e_ray)
        ext_t = np.concatenate(e_t)
        ext_f = np.concatenate(e_f)
        order = np.lexsort((ext_t, ext_ray))

        # ---- values at the ends of the clipped range ---------------------------
        f_enter = np.full(R, np.nan)
        f_exit = np.full(R, np.nan)
        f_enter[rows[first_of_ray]] = np.where(good, f_start, np.nan)[first_of_ray]
        f_exit[rows[last_of_ray]] = np.where(good, f_end, np.nan)[last_of_ray]

    return _Chunk(t_enter, t_exit, f_enter, f_exit, t_bad, cross_ray, cross_t, cross_slope, cross_cell,
                  ext_ray[order], ext_t[order], ext_f[order])


# ---------------------------------------------------------------------------
# float32 noise of tangency
# ---------------------------------------------------------------------------

#: Unit roundoff of float32.
EPS32 = 2.0**-24


def f32(a) -> np.ndarray:
    """Round to float32 (what a float32 kernel sees) and return as float64."""
    return np.asarray(a, dtype=np.float64).astype(np.float32).astype(np.float64)


def iso32(iso) -> float:
    """The iso value as a float32 kernel sees it."""
    return float(np.float32(iso))


def ulp32(x) -> np.ndarray:
    """Spacing of float32 numbers at |x| (0 where x is not finite), as float64."""
    x = np.abs(np.asarray(x, dtype=np.float64))
    x = np.where(np.isfinite(x), x, 0.0)
    return np.spacing(x.astype(np.float32)).astype(np.float64)


@np.errstate(invalid="ignore")
def field_stats(values, iso):
    """``(range, vmax, G)``: value range of the finite samples, ``max(|f|, |iso|)``, and
    an upper bound of ``|grad f|`` in cell units (largest sample differences per axis)."""
    v = np.asarray(values, dtype=np.float64)
    fin = v[np.isfinite(v)]
    vrange = float(fin.max() - fin.min()) if fin.size else 1.0
    vmax = float(max(np.abs(fin).max() if fin.size else 0.0, abs(iso)))
    comps = []
    for axis in range(3):
        diff = np.abs(np.diff(v, axis=axis))
        diff = diff[np.isfinite(diff)]
        comps.append(diff.max() if diff.size else 0.0)
    G = float(np.sqrt(np.sum(np.square(comps))))
    return max(vrange, 1e-30), vmax, G


@dataclass
class Tangency:
    """Result of :func:`near_tangent` (all arrays per ray)."""

    excluded: np.ndarray  # bool: within float32 noise of tangency (either answer is right)
    tau: np.ndarray  # the |f - iso| threshold used
    noise_f: np.ndarray  # float32 noise of f itself (for root-resolution tolerances)
    min_ext: np.ndarray  # min |f - iso| over local extrema before the second crossing


def _end_slack(ref: Reference, t_end, pos, entering: bool) -> np.ndarray:
    """How far (cells, along the ray) float32 can move the clipped range's end at ``t_end``.

    Two ulps of ``t`` along the direction, plus the origin's rounding ``pos``
    (world -> grid, zero where exact) across the face the ray passes there,
    stretched by 1 / sin of the grazing angle between ray and face (a ray
    nearly parallel to a box face enters or leaves it at a poorly determined
    ``t``).
    """
    d = ref.directions_grid
    speed = np.linalg.norm(d, axis=1)
    hi = np.array(ref.shape[::-1], dtype=np.float64) - 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (0.0 - ref.origins_grid) / d
        t_hi = (hi - ref.origins_grid) / d
        side = np.minimum(t_lo, t_hi) if entering else np.maximum(t_lo, t_hi)
        side = np.where(d == 0, -np.inf if entering else np.inf, side)
        axis = np.argmax(side, axis=1) if entering else np.argmin(side, axis=1)
        rows = np.arange(len(d))
        sine = np.abs(d[rows, axis]) / speed
        across = np.where(sine > 0, pos / sine, np.inf)
        # Only where the end is a box face, not tmin / tmax.
        at_face = np.isclose(side[rows, axis], t_end, rtol=1e-12, atol=0.0)
        across = np.where(at_face, across, 0.0)
    slack = 2 * ulp32(t_end) * speed + across
    return np.where(np.isfinite(t_end), slack, 0.0)


def _end_slope(ref: Reference, values, t_end) -> np.ndarray:
    """``|df/ds|`` (s: arc length in cells) where the clipped range ends, 0 where it is empty."""
    ok = np.isfinite(t_end)
    out = np.zeros(ref.n_rays)
    if ok.any():
        nz, ny, nx = ref.shape
        d = ref.directions_grid[ok]
        g = np.clip(ref.origins_grid[ok] + t_end[ok, None] * d, 0.0, [nx - 1, ny - 1, nz - 1])
        with np.errstate(invalid="ignore"):
            grad = trilinear_gradient(values, g, cell_of_points(ref.shape, g))
            slope = np.abs(np.sum(grad * d, axis=1)) / np.linalg.norm(d, axis=1)
        out[ok] = np.where(np.isfinite(slope), slope, 0.0)
    return out


def near_tangent(ref: Reference, values, iso) -> Tangency:
    """Rays that come within float32 noise of touching the surface.

    ``ref`` must have been computed from what the float32 kernel is given:
    float32-rounded rays and bounds, float32 samples and ``iso32(iso)``. With

    * ``range`` = max - min of the finite samples,
    * ``G`` = an upper bound of ``|grad f|`` in cell units,
    * ``pos`` = ``2^-24 |o_grid|`` (one rounding of the world->grid origin; dropped
      where that conversion is exact in float32) ``+ 4 * 2^-24 * max(n)`` (a few
      ulps of grid-sized coordinates after re-basing at the box entry),
    * ``tau`` = ``1e-5 * range + G * pos + 2 * 2^-24 * max(|f|, |iso|)``,

    a ray is excluded when a local extremum of ``f - iso`` along it (interior
    critical point of a cell's cubic, or a kink at a face) has ``|f - iso| <
    tau`` before its second crossing, when ``|f - iso| < tau + |df/ds| *
    slack`` at an end of the clipped range (``slack``: how far float32 can move
    that end along the ray, see :func:`_end_slack`), or when the first crossing lies
    within 4 float32 ulps of ``t`` of those ends.
    """
    vrange, vmax, G = field_stats(values, iso)
    og = ref.origins_grid
    conversion_exact = np.all(f32(og) == og, axis=1)
    moved = np.where(conversion_exact, 0.0, EPS32 * np.linalg.norm(og, axis=1))  # origin rounding
    pos = moved + 4 * EPS32 * max(ref.shape)
    tau = 1e-5 * vrange + G * pos + 2 * EPS32 * vmax
    noise_f = 8 * EPS32 * vmax + G * pos
    tau_enter = tau + _end_slope(ref, values, ref.t_enter) * _end_slack(ref, ref.t_enter, moved, entering=True)
    tau_exit = tau + _end_slope(ref, values, ref.t_exit) * _end_slack(ref, ref.t_exit, moved, entering=False)

    t_ref = ref.t_first
    hr = np.isfinite(t_ref)
    min_ext = ref.min_extremum(np.minimum(ref.t_nth(1), ref.t_exit))
    with np.errstate(invalid="ignore"):
        near_end = (np.abs(ref.f_enter) < tau_enter) | ((np.abs(ref.f_exit) < tau_exit) & (ref.n_crossings <= 1))
        near_end |= hr & (
            (t_ref - ref.t_enter <= 4 * ulp32(ref.t_enter)) | (ref.t_exit - t_ref <= 4 * ulp32(ref.t_exit))
        )
    return Tangency(excluded=(min_ext < tau) | near_end, tau=tau, noise_f=noise_f, min_ext=min_ext)
