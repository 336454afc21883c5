"""Accuracy of one method on one ray set against the float64 reference.

The reference (:func:`mitsuba_trilinear.grid.reference.reference_crossings`) is
fed the float32-rounded rays, samples and iso value that the method sees.
Per ray, with ``t_ref`` the reference's first crossing and ``t`` the method's:

* ``fn`` (missed): the reference crosses, the method reports no hit;
* ``fp`` (invented): the method hits, the reference has no crossing;
* ``wrong``: both hit but ``|dt| > 0.5`` cell, where ``|dt| = |t - t_ref| *
  |d / spacing|`` is measured in cells (a later crossing, or a spurious one
  before the first);
* ``median_dt`` / ``p99_dt`` / ``max_dt``: |dt| in cells over the rays where
  both hit (wrong roots included);
* ``abs_f_median`` / ``abs_f_max``: ``|f - iso|`` of the trilinear
  interpolant, in float64, at the method's hit point, in data units.

Rays within float32 noise of tangency (:func:`mitsuba_trilinear.grid.reference.
near_tangent`, the definition the accuracy tests use) may legitimately go
either way: they are left out of all the figures above and counted apart
(``excluded``, and ``excluded_fn`` / ``excluded_fp`` / ``excluded_wrong``
for what the method did on them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..grid.reference import Reference, Tangency, cell_of_points, near_tangent, trilinear

#: |dt| above this many cells is a wrong root rather than an inaccurate one.
WRONG_CELLS = 0.5


@dataclass
class Accuracy:
    n_rays: int
    ref_hits: int
    hits: int
    excluded: int
    fn: int
    fp: int
    wrong: int
    excluded_fn: int
    excluded_fp: int
    excluded_wrong: int
    median_dt: float | None
    p99_dt: float | None
    max_dt: float | None
    abs_f_median: float | None
    abs_f_max: float | None
    dt: np.ndarray  # |dt| (cells) of the checked rays where both hit: for pooling

    @property
    def failures(self) -> int:
        return self.fn + self.fp + self.wrong

    @property
    def checked(self) -> int:
        return self.n_rays - self.excluded

    def record(self) -> dict:
        out = {k: getattr(self, k) for k in (
            "n_rays", "ref_hits", "hits", "excluded", "fn", "fp", "wrong", "excluded_fn", "excluded_fp",
            "excluded_wrong", "median_dt", "p99_dt", "max_dt", "abs_f_median", "abs_f_max")}
        out["checked"] = self.checked
        out["failures"] = self.failures
        return out


def _stat(a, fn):
    return float(fn(a)) if a.size else None


def evaluate(t, ref: Reference, values, iso, tangency: Tangency | None = None) -> Accuracy:
    """Compare per-ray hit parameters ``t`` (inf on a miss) with ``ref``.

    ``values``/``iso`` are what the reference was computed from (float32
    samples, float32 iso value); ``tangency`` defaults to
    ``near_tangent(ref, values, iso)``.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape != (ref.n_rays,):
        raise ValueError(f"t: expected {ref.n_rays} values, got shape {t.shape}")
    t = np.where(np.isnan(t), np.inf, t)
    if tangency is None:
        tangency = near_tangent(ref, values, iso)
    excl = tangency.excluded
    t_ref = ref.t_first
    hr, hk = np.isfinite(t_ref), np.isfinite(t)
    speed = np.linalg.norm(ref.directions_grid, axis=1)
    both = hr & hk
    dt = np.full(ref.n_rays, np.nan)
    dt[both] = np.abs(t[both] - t_ref[both]) * speed[both]
    with np.errstate(invalid="ignore"):
        wrong_all = both & (dt > WRONG_CELLS)
    fn_all, fp_all = hr & ~hk, hk & ~hr
    keep = both & ~excl
    dts = dt[keep]

    # |f - iso| at the method's own hit point
    abs_f = np.zeros(0)
    if hk.any():
        g = ref.origins_grid[hk] + t[hk, None] * ref.directions_grid[hk]
        nz, ny, nx = ref.shape
        g = np.clip(g, 0.0, np.array([nx - 1, ny - 1, nz - 1], dtype=np.float64))
        with np.errstate(invalid="ignore"):
            f = trilinear(values, g, cell_of_points(ref.shape, g)) - float(iso)
        abs_f = np.abs(f[~excl[hk]])
        abs_f = abs_f[np.isfinite(abs_f)]
    return Accuracy(
        n_rays=int(ref.n_rays),
        ref_hits=int(hr.sum()),
        hits=int(hk.sum()),
        excluded=int(excl.sum()),
        fn=int((fn_all & ~excl).sum()),
        fp=int((fp_all & ~excl).sum()),
        wrong=int((wrong_all & ~excl).sum()),
        excluded_fn=int((fn_all & excl).sum()),
        excluded_fp=int((fp_all & excl).sum()),
        excluded_wrong=int((wrong_all & excl).sum()),
        median_dt=_stat(dts, np.median),
        p99_dt=_stat(dts, lambda a: np.percentile(a, 99)),
        max_dt=_stat(dts, np.max),
        abs_f_median=_stat(abs_f, np.median),
        abs_f_max=_stat(abs_f, np.max),
        dt=dts,
    )


def weighted_percentile(values: np.ndarray, weights: np.ndarray, q: float) -> float | None:
    """The smallest value whose cumulative weight reaches ``q`` percent of the total."""
    if values.size == 0:
        return None
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    k = int(np.searchsorted(cum, q / 100.0 * cum[-1], side="left"))
    return float(values[order][min(k, values.size - 1)])


def pooled(parts: list[Accuracy]) -> dict:
    """Sums and pooled |dt| statistics over several evaluations (e.g. all families).

    The |dt| median and p99 weight every evaluation equally (each ray by
    1 / its evaluation's ray count), so that a large ray set (camera rays)
    does not drown the small stress families; the max is over all rays.
    """
    use = [p for p in parts if p.dt.size]
    dts = np.concatenate([p.dt for p in use]) if use else np.zeros(0)
    weights = np.concatenate([np.full(p.dt.size, 1.0 / p.dt.size) for p in use]) if use else np.zeros(0)
    out = {k: int(sum(getattr(p, k) for p in parts)) for k in (
        "n_rays", "ref_hits", "hits", "excluded", "fn", "fp", "wrong", "excluded_fn", "excluded_fp",
        "excluded_wrong")}
    out["checked"] = out["n_rays"] - out["excluded"]
    out["failures"] = out["fn"] + out["fp"] + out["wrong"]
    out["failure_rate"] = out["failures"] / out["checked"] if out["checked"] else None
    out["median_dt"] = weighted_percentile(dts, weights, 50)
    out["p99_dt"] = weighted_percentile(dts, weights, 99)
    out["max_dt"] = _stat(dts, np.max)
    return out
