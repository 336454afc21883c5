"""Samples read a slab at a time, so that large memory-mapped scans never sit in memory whole.

A loader hands a memory-mapped array over as the Volume's samples (raw files,
``.npy``, uncompressed NIfTI); whoever walks them in order (brick ranges, the
bricks the device stores) reads a copy of a few z rows at a time with
:func:`slabs`, and the pages read are dropped from the process afterwards: the
file stays in the page cache, but the resident set only grows by one slab.
"""

from __future__ import annotations

import mmap
from typing import Iterator

import numpy as np


def mapping(values: np.ndarray) -> mmap.mmap | None:
    """The memory map under ``values`` (a ``np.memmap`` or a view of one), or None."""
    obj = values
    while obj is not None:
        m = getattr(obj, "_mmap", None)
        if isinstance(m, mmap.mmap):
            return m
        if isinstance(obj, mmap.mmap):
            return obj
        obj = getattr(obj, "base", None)
    return None


def release(values: np.ndarray) -> None:
    """Drop the pages of ``values``' memory map from this process (nothing for plain arrays)."""
    m = mapping(values)
    if m is not None and hasattr(mmap, "MADV_DONTNEED"):
        try:
            m.madvise(mmap.MADV_DONTNEED)
        except (OSError, ValueError):  # a closed or foreign map: the pages just stay
            pass


def slabs(values: np.ndarray, rows: int, step: int | None = None,
          only=None) -> Iterator[tuple[int, np.ndarray]]:
    """``(z0, values[z0:z0 + rows])`` as copies, for ``z0 = 0, step, 2 step, ...`` while
    ``z0 < nz - 1`` (consecutive slabs overlap by ``rows - step`` rows; ``step``
    defaults to ``rows``), or only the slabs numbered in ``only``. Mapped pages are
    released after every slab."""
    step = rows if step is None else step
    nz = values.shape[0]
    mapped = mapping(values) is not None
    starts = range(0, max(nz - 1, 1), step) if only is None else (int(k) * step for k in only)
    for z0 in starts:
        slab = np.array(values[z0:z0 + rows])
        if mapped:
            release(values)
        yield z0, slab
