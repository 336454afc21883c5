"""Acceleration data: which cells can hold the isosurface.

A cell can contain a crossing of the iso value only if ``min(corners) <= iso
<= max(corners)`` (the trilinear interpolant is a convex combination of its 8
corners). The per-cell minimum and maximum depend on the volume only and are
computed once; a new iso value then only recomputes one bit per cell.
Cells touching a non-finite sample get NaN bounds, so their bit is never set.
"""

from __future__ import annotations

import numpy as np


def cell_ranges(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell ``(min, max)`` of the 8 corner samples, shape ``(nz-1, ny-1, nx-1)``.

    Non-finite samples are replaced by NaN first; ``np.minimum``/``np.maximum``
    propagate NaN, which then fails every comparison with the iso value.
    """
    v = np.where(np.isfinite(values), values, np.nan).astype(np.float32, copy=False)
    lo = hi = None
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                corner = v[dz : v.shape[0] - 1 + dz, dy : v.shape[1] - 1 + dy, dx : v.shape[2] - 1 + dx]
                lo = corner.copy() if lo is None else np.minimum(lo, corner)
                hi = corner.copy() if hi is None else np.maximum(hi, corner)
    return lo, hi


def occupancy_bits(cell_min: np.ndarray, cell_max: np.ndarray, iso: float) -> np.ndarray:
    """Pack "cell brackets ``iso``" into uint32 words: cell ``c`` is bit ``c & 31`` of word ``c >> 5``.

    ``c`` is the flat cell index ``(k*(ny-1) + j)*(nx-1) + i``; the same packing
    serves bricks (flat brick index) with their ranges from :func:`brick_ranges`.
    """
    iso32 = np.float32(iso)
    return pack_bits((cell_min <= iso32) & (iso32 <= cell_max))


def vertex_gradients(values: np.ndarray) -> np.ndarray:
    """Central-difference gradient per sample in grid units, shape ``(nz, ny, nx, 3)`` as (x, y, z).

    One-sided differences on the boundary. Samples next to non-finite data get
    NaN, which the normal computation replaces by the analytic gradient.
    """
    v = np.where(np.isfinite(values), values, np.nan).astype(np.float64)
    gz, gy, gx = np.gradient(v)
    return np.stack([gx, gy, gz], axis=-1).astype(np.float32)


def brick_ranges(cell_min: np.ndarray, cell_max: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-brick ``(min, max)`` over blocks of ``size^3`` cells (macrocells), shape
    ``ceil((n-1) / size)`` per axis ``[z, y, x]``.

    NaN cells (touching non-finite samples) are ignored here (``fmin``/``fmax``):
    they are inactive on their own, and must not switch off their brick's
    other cells. A brick of only NaN cells gets NaN bounds and stays off.
    """
    lo, hi = cell_min, cell_max
    for axis in range(3):
        starts = np.arange(0, lo.shape[axis], size)
        lo = np.fmin.reduceat(lo, starts, axis=axis)
        hi = np.fmax.reduceat(hi, starts, axis=axis)
    return lo, hi


def pack_bits(flags: np.ndarray) -> np.ndarray:
    """Pack booleans (flattened C order) into uint32 words, bit ``c & 31`` of word ``c >> 5``."""
    packed = np.packbits(np.ascontiguousarray(flags).ravel(), bitorder="little")
    packed = np.pad(packed, (0, (-packed.size) % 4))
    return packed.view("<u4").astype(np.uint32)
