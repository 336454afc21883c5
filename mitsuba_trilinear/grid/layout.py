"""Device layout of the samples: blocks of 4 x 4 x 4, for memory locality.

The kernel reads the 8 corners of a cell at a time, and neighbouring rays of
a packet read neighbouring cells. In plain ``[z, y, x]`` order the corners
of one cell lie on 4 cache lines up to ``nx * ny`` samples apart; in blocks
of 4^3 samples (64 floats, 4 cache lines, x fastest within a block) a cell
and its neighbours mostly share a few lines. This measured 1.14-1.19x on
camera rays at 256^3 (no change at 64^3, where everything fits in L2).

Each axis is padded up to a multiple of 4 (the padding is never read as a
cell corner); :func:`padding_samples` says how many samples that adds.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

BLOCK = 4


def padded_shape(shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """``[z, y, x]`` shape rounded up to whole blocks."""
    return tuple(-(-n // BLOCK) * BLOCK for n in shape)


def padding_samples(shape: tuple[int, int, int]) -> int:
    """Samples the blocked layout stores beyond ``shape`` (zeros)."""
    return int(np.prod(padded_shape(shape))) - int(np.prod(shape))


def blocked(values: np.ndarray) -> np.ndarray:
    """``values [z, y, x]`` in block order, flattened (float32)."""
    nz, ny, nx = values.shape
    pz, py, px = padded_shape(values.shape)
    padded = np.zeros((pz, py, px), np.float32)
    padded[:nz, :ny, :nx] = values
    b = BLOCK
    return np.ascontiguousarray(padded.reshape(pz // b, b, py // b, b, px // b, b).transpose(0, 2, 4, 1, 3, 5)).ravel()


def sample_index(res: tuple[int, int, int], x: mi.UInt32, y: mi.UInt32, z: mi.UInt32) -> mi.UInt32:
    """Index of sample ``(x, y, z)`` in the blocked array (``res = (nx, ny, nz)``)."""
    nx, ny, _ = res
    bnx, bny = -(-nx // BLOCK), -(-ny // BLOCK)
    block = ((z >> 2) * bny + (y >> 2)) * bnx + (x >> 2)
    return block * 64 + (((z & 3) * 4 + (y & 3)) * 4 + (x & 3))


def corner_indices(res: tuple[int, int, int], cell: mi.Vector3i) -> list:
    """Indices of the 8 corners of ``cell`` (ordered by bits x | y << 1 | z << 2) in the blocked array.

    ``res = (nx, ny, nz)``; ``cell`` must lie in the grid (``0 <= cell <= n - 2``).
    """
    nx, ny, _ = res
    bnx, bny = -(-nx // BLOCK), -(-ny // BLOCK)
    c = mi.Vector3u(cell)
    local = c & 3
    base = sample_index(res, c.x, c.y, c.z)
    # +1 along an axis stays in the block, or (from its last sample) enters the next one.
    step_x = dr.select(local.x == 3, mi.UInt32(64 - 3), mi.UInt32(1))
    step_y = dr.select(local.y == 3, mi.UInt32(bnx * 64 - 3 * 4), mi.UInt32(4))
    step_z = dr.select(local.z == 3, mi.UInt32(bnx * bny * 64 - 3 * 16), mi.UInt32(16))
    out = []
    for corner in range(8):
        index = base
        if corner & 1:
            index = index + step_x
        if corner & 2:
            index = index + step_y
        if corner & 4:
            index = index + step_z
        out.append(index)
    return out
