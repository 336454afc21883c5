"""Samples read a slab at a time, so that large memory-mapped scans never sit in memory whole.

A loader hands a memory-mapped array over as the Volume's samples (raw files,
``.npy``, uncompressed NIfTI); whoever walks them in order (brick ranges, the
bricks the device stores) reads a few z rows at a time with
:func:`for_each_slab`, and the pages read are dropped from the process
afterwards: the file stays in the page cache, but the resident set only grows
by a slab per thread.
"""

from __future__ import annotations

import mmap
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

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


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _starts(nz: int, step: int, only) -> list[int]:
    return list(range(0, max(nz - 1, 1), step)) if only is None else [int(k) * step for k in only]


def for_each_slab(values: np.ndarray, rows: int, step: int, work: Callable[[int, np.ndarray], None],
                  only=None) -> None:
    """``work(z0, values[z0:z0 + rows])`` for ``z0 = 0, step, 2 step, ...`` while ``z0 < nz - 1``
    (consecutive slabs overlap by ``rows - step`` rows), or for the slabs numbered in
    ``only``, on a thread per
    core (numpy's reductions release the GIL), the slab a view rather than a copy:
    ``work`` reads it and writes its own part of the results. Mapped pages are released
    after every slab (a page another thread still reads is read again from the page
    cache: the maps are read-only)."""
    starts = _starts(values.shape[0], step, only)
    mapped = mapping(values) is not None

    def run(z0: int) -> None:
        work(z0, values[z0:z0 + rows])
        if mapped:
            release(values)

    threads = min(usable_cores(), len(starts))
    if threads <= 1:
        for z0 in starts:
            run(z0)
        return
    with ThreadPoolExecutor(threads) as pool:
        for done in pool.map(run, starts):  # re-raises the first failure
            pass
