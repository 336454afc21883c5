"""Kernel hits scored against the float64 reference: the accuracy tests' metrics
(missed, invented and wrong hits, |dt| in cells, near-tangent exclusion), also
used by the bench tests to check that both share one definition of tangency.
See tests/test_accuracy.py for the definitions and tolerances."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mitsuba_trilinear.grid.reference import near_tangent, ulp32


@dataclass
class Comparison:
    name: str
    n: int
    o: np.ndarray
    d: np.ndarray
    t_ref: np.ndarray
    t_ker: np.ndarray
    dt: np.ndarray  # cells (nan where not both hit)
    tol: np.ndarray  # per-ray max-dt tolerance (cells)
    ulp_cells: np.ndarray
    excluded: np.ndarray
    min_ext: np.ndarray
    tau: np.ndarray
    fn: np.ndarray
    fp: np.ndarray
    wrong: np.ndarray
    both: np.ndarray
    extra: dict = field(default_factory=dict)
    median_with_cond: bool = False  # grazing sets: the median may include the root's conditioning

    @property
    def checked(self):
        return self.both & ~self.excluded

    @property
    def median_dt(self):
        m = self.checked
        return float(np.median(self.dt[m])) if m.any() else 0.0

    @property
    def max_dt(self):
        m = self.checked
        return float(np.max(self.dt[m])) if m.any() else 0.0

    @property
    def median_tol(self):
        m = self.checked
        if not m.any():
            return 1e-5
        tol = max(1e-5, 2 * float(np.median(self.ulp_cells[m])))
        if self.median_with_cond:
            tol = max(tol, float(np.median((self.tol - 1e-3 - 4 * self.ulp_cells)[m])))
        return tol

    @property
    def over_tol(self):
        return self.checked & (self.dt > self.tol)

    def rays(self, mask, k=5, key=None) -> str:
        idx = np.nonzero(mask)[0]
        if key is not None and idx.size:
            idx = idx[np.argsort(-key[idx])]
        lines = []
        for i in idx[:k]:
            lines.append(
                f"    ray {i}: o={self.o[i].astype(np.float32).tolist()} d={self.d[i].astype(np.float32).tolist()} "
                f"t_ref={self.t_ref[i]!r} t_kernel={self.t_ker[i]!r} dt_cells={self.dt[i]:.3g} "
                f"tol={self.tol[i]:.3g} min_ext={self.min_ext[i]:.3g} tau={self.tau[i]:.3g}"
            )
        return "\n".join(lines)

    def summary(self) -> str:
        return (
            f"[{self.name}] rays={self.n} ref_hits={int(np.isfinite(self.t_ref).sum())} "
            f"kernel_hits={int(np.isfinite(self.t_ker).sum())} excluded={int(self.excluded.sum())} "
            f"({self.excluded.mean():.3%}) FN={int(self.fn.sum())} FP={int(self.fp.sum())} "
            f"wrong={int(self.wrong.sum())} median_dt={self.median_dt:.3g} max_dt={self.max_dt:.3g} "
            f"over_tol={int(self.over_tol.sum())}"
        )

    def report(self) -> str:
        parts = [self.summary()]
        for label, mask in (("missed", self.fn), ("invented", self.fp), ("wrong", self.wrong),
                            ("over tolerance", self.over_tol & ~self.wrong)):
            if mask.any():
                parts.append(f"  {label}:\n" + self.rays(mask, key=np.nan_to_num(self.dt, nan=0.0)))
        return "\n".join(parts)


def compare(name, hits, ref, values, iso, o, d, tmin=0.0, tmax=np.inf) -> Comparison:
    n = ref.n_rays
    t_ref = ref.t_first
    t_ker = np.asarray(hits.t, dtype=np.float64)
    assert t_ker.shape == (n,), f"hits.t has shape {t_ker.shape}, expected ({n},)"
    hr, hk = np.isfinite(t_ref), np.isfinite(t_ker)
    speed = np.linalg.norm(ref.directions_grid, axis=1)

    # The one definition of "within float32 noise of tangency" (shared with the bench).
    tangency = near_tangent(ref, values, iso)
    excluded, min_ext, tau, noise_f = tangency.excluded, tangency.min_ext, tangency.tau, tangency.noise_f

    both = hr & hk
    dt = np.full(n, np.nan)
    dt[both] = np.abs(t_ker[both] - t_ref[both]) * speed[both]
    ulp_cells = ulp32(t_ref) * speed
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = noise_f / ref.slope_first_cells
    tol = 1e-3 + 4 * ulp_cells + np.nan_to_num(cond, nan=np.inf)

    # Hits must respect [tmin, tmax] for every ray, excluded or not.
    lo = np.broadcast_to(np.asarray(tmin, dtype=np.float64), (n,))
    hi = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,))
    outside = hk & ((t_ker < lo) | (t_ker > hi))
    assert not outside.any(), f"[{name}] {int(outside.sum())} kernel hits outside [tmin, tmax]"

    with np.errstate(invalid="ignore"):
        wrong = both & ~excluded & (dt > 0.5)
    return Comparison(
        name=name, n=n, o=o, d=d, t_ref=t_ref, t_ker=t_ker, dt=dt, tol=tol, ulp_cells=ulp_cells,
        excluded=excluded, min_ext=min_ext, tau=tau,
        fn=hr & ~hk & ~excluded, fp=hk & ~hr & ~excluded, wrong=wrong, both=both,
    )


def check(cmp: Comparison, max_excluded=0.01, min_checked=50):
    """Assert the accuracy requirements; the message lists the worst rays."""
    print(cmp.summary())
    assert cmp.checked.sum() >= min_checked, f"too few rays checked ({int(cmp.checked.sum())}): {cmp.summary()}"
    assert cmp.excluded.mean() <= max_excluded, f"too many near-tangent rays excluded\n{cmp.report()}"
    assert not cmp.fn.any(), f"missed hits\n{cmp.report()}"
    assert not cmp.fp.any(), f"invented hits\n{cmp.report()}"
    assert not cmp.wrong.any(), f"wrong roots\n{cmp.report()}"
    assert cmp.median_dt <= cmp.median_tol, f"median |dt| {cmp.median_dt:.3g} > {cmp.median_tol:.3g}\n{cmp.report()}"
    assert not cmp.over_tol.any(), f"|dt| over tolerance\n{cmp.report()}"
