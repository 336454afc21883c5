"""The tiles of one render on a pool of Ray workers (see :mod:`.cluster` and
:mod:`mitsuba_trilinear.scene.tiles`).

Each worker loads the scene once (the pool's ``setup`` returns it) and renders the
tiles it is given with :func:`~mitsuba_trilinear.scene.tiles.render_tile`; the driver
stitches each pass's tiles into the film and develops it, so the image equals the
single-process render bit for bit.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from ..plugins.integrators.wavefront import Window
from ..scene.tiles import TileBlocks, render_tile
from .cluster import WorkerPool


def _tile_task(scene, item: tuple[Window, int, int]) -> np.ndarray:
    window, spp, seed = item
    return render_tile(scene, window, spp, seed)


def tile_blocks(pool: WorkerPool, windows: Sequence[Window], retries: int = 2,
                on_retry: Callable[[str, int, str], None] | None = None) -> TileBlocks:
    """A ``blocks`` source for :func:`~mitsuba_trilinear.scene.tiles.tiled_passes` whose tiles the
    pool's workers render (a failed tile is tried again up to ``retries`` times)."""

    def blocks(pass_index: int, spp: int, seed: int) -> list[np.ndarray]:
        out: list = [None] * len(windows)
        labels = [f"pass {pass_index} tile {k} (rows {w.y}-{w.y + w.height - 1})" for k, w in enumerate(windows)]
        items = [(w, spp, seed) for w in windows]
        for i, block in pool.map(_tile_task, items, labels=labels, retries=retries, ordered=False, on_retry=on_retry):
            out[i] = block
        return out

    return blocks
