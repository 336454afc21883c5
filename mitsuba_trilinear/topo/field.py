"""The field whose topology is computed: the samples as the kernel draws them (float32), in
float64, with ties broken by simulation of simplicity.

Equal samples (plateaus of CT air, integer data, masks) make critical points degenerate. The
rule: of two equal samples, the one with the larger flat index ``(z * ny + y) * nx + x`` is
the higher. It is realised as a perturbation: a group of ``k`` equal samples ``w`` rises from
``w`` in index order by uneven steps of at most ``h``, with ``k h`` at most 1/1000 of the gap
to the next larger sample value (more only where float64 cannot resolve that, and never more than half
the gap). Every sample value then differs, strict orders between different values are kept,
and a value exactly equal to samples counts those samples as above it.
"""

from __future__ import annotations

import numpy as np

#: Share of the gap to the next larger sample value that a tie group may spread over.
TIE_SPREAD = 1e-3


def perturbed(values: np.ndarray) -> np.ndarray:
    """``values`` (3-D, ``[z, y, x]``) rounded to float32, in float64, ties broken (see the module).

    Raises ``ValueError`` when a tie group is too large for float64 to order (more than about
    2^28 equal float32 samples).
    """
    f = np.asarray(values, dtype=np.float32).astype(np.float64)
    flat = f.ravel()
    order = np.argsort(flat, kind="stable")  # equal values keep index order
    ordered = flat[order]
    starts = np.flatnonzero(np.concatenate(([True], ordered[1:] != ordered[:-1])))
    sizes = np.diff(np.append(starts, flat.size))
    if np.all(sizes == 1):
        return f
    distinct = ordered[starts]
    gaps = np.diff(distinct)
    # above the largest value nothing is left to keep in order: a float32 step of room
    gap = np.append(gaps, 2 * float(np.spacing(np.float32(abs(distinct[-1])))))
    ulp = np.spacing(np.abs(distinct) + gap)
    step = np.minimum(0.5 * gap / sizes, np.maximum(TIE_SPREAD * gap / sizes, 4 * ulp))
    if np.any((sizes > 1) & (step < 2 * ulp)):
        raise ValueError(f"values: a group of {int(sizes.max())} equal samples is too large to order")
    group = np.repeat(np.arange(starts.size), sizes)
    # uneven rises within a group (a fixed pseudo-random sequence, the same on every run): an
    # even ramp would be linear in the index, and a linear part gives cells with exactly
    # coinciding saddles, which no float computation can place
    rise = np.random.default_rng(0).uniform(0.5, 1.0, flat.size)
    total = np.cumsum(rise)
    within = total - np.repeat(total[starts], sizes)
    out = np.empty_like(flat)
    out[order] = ordered + step[group] * within
    return out.reshape(f.shape)
