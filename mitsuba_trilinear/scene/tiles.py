"""One render split into tiles: bands of the film rendered alone (here or on Ray workers,
see :mod:`mitsuba_trilinear.distributed.tiles`), stitched into the film, developed once.

A tile renders the same samples as the whole film would for its pixels, plus those of
the pixels around it that the reconstruction filter reaches from outside, and its film
sums are added in the same order (:mod:`mitsuba_trilinear.plugins.integrators.wavefront`);
the stitched image therefore equals the single-process render bit for bit, with the
``independent`` sampler and the same seed.
"""

from __future__ import annotations

from typing import Callable, Sequence

import mitsuba as mi
import numpy as np

from ..checks import as_int
from ..plugins.integrators.wavefront import Window, base_seed, render_block, renders_windows
from .policy import integrator_name

#: ``blocks(pass_index, spp_per_pass, pass_seed) -> [block of each tile]``: float32 arrays ``[h, w, channels]``.
TileBlocks = Callable[[int, int, int], Sequence[np.ndarray]]


def tile_windows(width: int, height: int, count: int) -> list[Window]:
    """``count`` horizontal bands covering a ``width`` x ``height`` film, as equal as can be."""
    count = as_int(count, "tiles", minimum=1)
    if count > height:
        raise ValueError(f"tiles: {count} tiles need a film at least {count} pixels high, got {height}")
    edges = [round(k * height / count) for k in range(count + 1)]
    return [Window(0, edges[k], width, edges[k + 1] - edges[k]) for k in range(count)]


def check_tileable(scene: mi.Scene, sensor: mi.Sensor) -> None:
    """Raise ``ValueError`` unless the scene's integrator and sampler can render tiles."""
    integrator = scene.integrator()
    if not renders_windows(integrator):
        raise ValueError(f"tiles: integrator {integrator_name(integrator)!r} cannot render tiles; "
                         "use iso_path, iso_direct, iso_aov or iso_volpath")
    base_seed(sensor.sampler())  # the independent sampler, or a one-line error


def render_tile(scene: mi.Scene, window: Window, spp: int, seed: int, sensor: int = 0) -> np.ndarray:
    """The accumulated film channels (``[h, w, channels]`` float32, not developed) of one tile."""
    chosen = scene.sensors()[sensor]
    return np.array(render_block(scene.integrator(), scene, chosen, seed, spp, window), dtype=np.float32)


def stitch(windows: Sequence[Window], blocks: Sequence[np.ndarray], width: int, height: int) -> mi.TensorXf:
    """The whole crop's accumulated channels from the blocks of ``windows``."""
    channels = blocks[0].shape[2]
    whole = np.zeros((height, width, channels), dtype=np.float32)
    for w, block in zip(windows, blocks):
        if block.shape != (w.height, w.width, channels):
            raise ValueError(f"tile {w}: block of shape {block.shape}, expected {(w.height, w.width, channels)}")
        whole[w.y:w.y + w.height, w.x:w.x + w.width] = block
    return mi.TensorXf(whole)


def tiled_passes(scene: mi.Scene, sensor: mi.Sensor, windows: Sequence[Window],
                 blocks: TileBlocks | None = None) -> Callable[[int, int, int], mi.TensorXf]:
    """A ``render_pass`` for :func:`~mitsuba_trilinear.scene.rendering.render_passes` that renders
    each pass as ``windows``: their blocks come from ``blocks`` (e.g. Ray workers), by default
    rendered here one after the other; stitched, then developed by the scene's integrator."""
    check_tileable(scene, sensor)
    index = scene.sensors().index(sensor) if sensor in scene.sensors() else 0
    width, height = (int(v) for v in sensor.film().crop_size())

    def local(pass_index: int, spp: int, seed: int) -> list[np.ndarray]:
        return [render_tile(scene, w, spp, seed, index) for w in windows]

    source = blocks or local

    def render_pass(pass_index: int, spp: int, seed: int) -> mi.TensorXf:
        whole = stitch(windows, source(pass_index, spp, seed), width, height)
        return scene.integrator().render(scene, sensor, seed, spp, block=whole)

    return render_pass
