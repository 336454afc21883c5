"""The frames of an animation rendered by a pool of Ray workers (see :mod:`.cluster`).

Each worker loads the scene once (the ``setup`` callable, which returns an
:class:`~mitsuba_trilinear.scene.animation.Animator` and the metadata every frame
carries) and renders the frames it is given with
:func:`~mitsuba_trilinear.scene.animation.render_frame`, the function the
sequential command uses, with the same seeds: each frame is the sequential
command's frame. The driver receives each frame as it finishes and hands it to
``on_frame`` (which writes it), so an interrupted run keeps every finished frame.

Test hook: the environment variable ``MITSUBA_TRILINEAR_FAIL_FRAMES`` (handed to
the workers by :func:`~.cluster.cluster`) makes chosen frames fail, to exercise
retries: ``"2"`` fails frame 2 on every try, ``"2:PATH"`` only while the file
``PATH`` does not exist (the failing try creates it, so the frame fails once);
several specs are separated by commas.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Sequence

from ..io.images import Image
from ..scene.animation import Animator, Frame, Plan, render_frame
from .cluster import WorkerPool

FAIL_HOOK = "MITSUBA_TRILINEAR_FAIL_FRAMES"

#: What ``setup`` returns on each worker: the loaded scene's animator and the frames' common metadata.
WorkerState = tuple[Animator, dict]


class InjectedFailure(RuntimeError):
    """The failure :data:`FAIL_HOOK` asks for."""


def _injected_failure(index: int) -> None:
    for spec in filter(None, os.environ.get(FAIL_HOOK, "").split(",")):
        frame, _, marker = spec.partition(":")
        if int(frame) != index:
            continue
        if not marker:
            raise InjectedFailure(f"frame {index}: failure injected by {FAIL_HOOK}")
        path = Path(marker)
        if not path.exists():
            path.touch()
            raise InjectedFailure(f"frame {index}: one failure injected by {FAIL_HOOK}")


def _render_task(state: WorkerState, item: tuple[Plan, Frame, int | None]) -> tuple[dict, dict]:
    animator, metadata = state
    plan, frame, spp = item
    _injected_failure(frame.index)
    image = render_frame(animator, plan, frame, spp=spp, **metadata)
    return image.channels, image.metadata  # plain data: numpy channels and strings


def render_frames(setup: Callable[[], WorkerState], plan: Plan, frames: Sequence[Frame], *, workers: int,
                  spp: int | None = None, retries: int = 2, on_frame: Callable[[Frame, Image], Any],
                  on_retry: Callable[[str, int, str], None] | None = None,
                  on_ready: Callable[[list[int]], None] | None = None) -> list[int]:
    """Render ``frames`` of ``plan`` on ``workers`` Ray workers of the current cluster; call
    ``on_frame(frame, image)`` as each finishes. A frame that fails is tried again up to
    ``retries`` times (``on_retry(label, try, error)`` hears of each failed try);
    :class:`~.cluster.TaskFailed` when one fails on every try. ``on_ready(threads)`` is called
    once every worker has loaded the scene, with their drjit thread counts (also returned)."""
    items = [(plan, frame, spp) for frame in frames]
    with WorkerPool(setup, workers) as pool:
        if on_ready is not None:
            on_ready(list(pool.threads))
        for i, (channels, metadata) in pool.map(_render_task, items, labels=[f"frame {f.index}" for f in frames],
                                                retries=retries, ordered=False, on_retry=on_retry):
            on_frame(frames[i], Image(channels, metadata))
        return list(pool.threads)
