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
from ..scene.rendering import pass_seed
from ..scene.tiles import TileBlocks, render_tile
from .cluster import WorkerPool


def _tile_task(scene, item: tuple[int, Window, int, int]) -> np.ndarray:
    _, window, spp, seed = item
    return render_tile(scene, window, spp, seed)


def tile_blocks(pool: WorkerPool, windows: Sequence[Window], passes: int, retries: int = 2,
                on_retry: Callable[[str, int, str], None] | None = None) -> TileBlocks:
    """A ``blocks`` source for :func:`~mitsuba_trilinear.scene.tiles.tiled_passes` whose tiles the
    pool's workers render (a failed tile is tried again up to ``retries`` times).

    At the first pass's call the tiles of all ``passes`` passes are handed to the pool
    (their seeds are :func:`~mitsuba_trilinear.scene.rendering.pass_seed`'s), so that a
    worker goes on with the next pass's tiles while the driver waits for the slowest
    tile of a pass or stitches it."""
    state: dict = {}

    def blocks(pass_index: int, spp: int, seed: int) -> list[np.ndarray]:
        if not state:
            state["seed"] = seed  # pass 0's seed is the render's own
            items = [(p, w, spp, pass_seed(seed, p)) for p in range(passes) for w in windows]
            labels = [f"pass {p} tile {k} (rows {w.y}-{w.y + w.height - 1})"
                      for p in range(passes) for k, w in enumerate(windows)]
            state["results"] = pool.map(_tile_task, items, labels=labels, retries=retries, ordered=False,
                                        on_retry=on_retry)
            state["done"] = {}
        if pass_seed(state["seed"], pass_index) != seed:
            raise ValueError(f"tile_blocks: pass {pass_index} has seed {seed}, not the planned one")
        done, wanted = state["done"], range(pass_index * len(windows), (pass_index + 1) * len(windows))
        while not all(i in done for i in wanted):
            i, block = next(state["results"])
            done[i] = block
        return [done.pop(i) for i in wanted]

    return blocks
