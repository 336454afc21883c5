"""Rendering scenes with isosurface shapes: in one call, or in passes with progress.

:func:`render` refuses to render isosurface shapes with an integrator that is
not one of this package's (:func:`check_renderable`); it is one
``mi.render`` call. :func:`render_passes` renders the samples in equal
passes (:func:`plan_passes`), reports progress after each, and on Ctrl-C
keeps the passes done if asked to; :func:`render_image` returns the result
as an :class:`~mitsuba_trilinear.io.images.Image` with metadata (what the
command line writes; it shows itself in Jupyter).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Callable, TextIO

import drjit as dr
import mitsuba as mi
import numpy as np

from .._version import __version__
from ..checks import as_int
from ..io.images import Image, as_channels, film_channel_names
from ..plugins import register
from ..plugins.base import iso_shapes
from ..progress import Progress, duration
from .policy import integrator_name, is_ours, param_strings, refusal


def iso_metadata(scene: mi.Scene) -> dict[str, str]:
    """Strings describing the scene's trilinear shapes, for image metadata.

    ``iso``, ``method``, ``normals`` and ``inside`` are comma-separated, one
    entry per shape; ``iso_shapes`` names the shapes. Empty without shapes.
    """
    shapes = iso_shapes(scene)
    if not shapes:
        return {}

    def join(values) -> str:
        return ", ".join(str(v) for v in values)

    return {
        "iso_shapes": join(getattr(s, "shape_id", s.id()) for s in shapes),
        "iso": join(f"{s.iso:g}" for s in shapes),
        "method": join(getattr(s.isosurface, "method", "") for s in shapes),
        "normals": join(getattr(s.isosurface, "options", {}).get("normals", "") for s in shapes),
        "inside": join(getattr(s, "inside", "") for s in shapes),
    }


def render_metadata(scene: mi.Scene, spp: int, seconds: float, /, **extra) -> dict[str, str]:
    """Image metadata of a finished render: ``extra`` (e.g. ``scene=...``), spp, time, versions, shapes."""
    return {
        **param_strings(extra),
        "spp": str(spp),
        "render_time_s": f"{seconds:.3f}",
        "integrator": integrator_name(scene.integrator()),
        "variant": mi.variant(),
        "mitsuba_trilinear_version": __version__,
        "mitsuba_version": mi.__version__,
        **iso_metadata(scene),
    }


def check_renderable(scene: mi.Scene) -> None:
    """Raise :class:`IsoIntegratorError` if trilinear shapes meet an integrator that cannot see them."""
    if not isinstance(scene, mi.Scene):
        raise TypeError(f"scene: expected a mitsuba Scene, got {type(scene).__name__}")
    if not iso_shapes(scene):
        return
    integrator = scene.integrator()
    if integrator is None or not is_ours(integrator):
        raise refusal(integrator_name(integrator))


def _render_arguments(scene: mi.Scene, spp, seed, sensor) -> mi.Sensor:
    """Validate what :func:`render` and :func:`render_passes` are given; return the sensor."""
    register()
    check_renderable(scene)
    if spp is not None:
        as_int(spp, "spp", minimum=1)
    as_int(seed, "seed", minimum=0, maximum=2**32 - 1)
    if isinstance(sensor, mi.Sensor):
        return sensor
    index = as_int(sensor, "sensor", minimum=0)
    if index >= len(scene.sensors()):
        raise ValueError(f"sensor: index {index} out of range; the scene has {len(scene.sensors())} sensor(s)")
    return scene.sensors()[index]


def _render_once(scene: mi.Scene, spp: int, seed: int, sensor: mi.Sensor) -> mi.TensorXf:
    try:
        image = mi.render(scene, spp=spp, seed=seed, sensor=sensor)
        dr.eval(image)  # render now, not at the first use of the result
        dr.sync_thread()
    except Exception as exc:
        # Ctrl-C while Python integrator code runs inside mi.render reaches
        # us wrapped by drjit.custom as a RuntimeError
        if _caused_by_interrupt(exc):
            raise KeyboardInterrupt from None
        raise
    return image


def _caused_by_interrupt(exc: BaseException) -> bool:
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def render(scene: mi.Scene, spp: int | None = None, seed: int = 0, sensor: int | mi.Sensor = 0) -> mi.TensorXf:
    """Render ``scene`` with its own integrator; refuse one that cannot see its isosurfaces.

    ``spp=None`` keeps the sensor's sample count. One ``mi.render`` call;
    :func:`render_passes` splits a render to report progress.
    """
    chosen = _render_arguments(scene, spp, seed, sensor)
    return _render_once(scene, 0 if spp is None else int(spp), int(seed), chosen)


#: A render is split into at least this many passes (fewer only if spp is smaller).
MIN_PASSES = 16

#: Seed stride between passes (odd, so distinct for 2**32 passes; pass 0 uses the seed itself).
_SEED_STRIDE = 0x9E3779B9


def pass_seed(seed: int, index: int) -> int:
    """The seed of pass ``index`` of a render with ``seed`` (:func:`render_passes`)."""
    return (int(seed) + index * _SEED_STRIDE) % 2**32


class SinglePassNote(UserWarning):
    """A render could not be split into passes (its sampler constrains sample counts)."""


def plan_passes(spp: int, independent: bool = True) -> tuple[int, int]:
    """``(samples per pass, passes)`` for ``spp`` samples per pixel.

    For the ``independent`` sampler: the largest pass size dividing ``spp``
    that gives at least ``min(spp, MIN_PASSES)`` passes. Passes are all the
    same size because each new sample count compiles new kernels. Other
    samplers (stratified, multijitter, ...) tie their sample pattern to the
    total count, so they render in one pass.
    """
    spp = as_int(spp, "spp", minimum=1)
    if not independent:
        return spp, 1
    passes = min(spp, MIN_PASSES)
    while spp % passes:
        passes += 1
    return spp // passes, passes


@dataclass(frozen=True)
class RenderProgress:
    """What :func:`render_passes` reports before the first pass and after each one."""

    passes_done: int
    passes: int
    spp_done: int
    spp: int
    elapsed_s: float
    #: Seconds left, from the passes after the first (which includes JIT
    #: compilation); ``None`` until such a pass is done.
    eta_s: float | None


@dataclass(frozen=True)
class PassesResult:
    """The mean of the passes :func:`render_passes` completed."""

    #: ``(height, width, channels)`` float32: every channel the film develops, AOVs included.
    image: np.ndarray
    names: list[str]
    spp: int
    passes: int
    seconds: float
    #: True when a ``KeyboardInterrupt`` stopped the render early (``keep_partial=True``).
    interrupted: bool = False


def render_passes(
    scene: mi.Scene,
    spp: int | None = None,
    seed: int = 0,
    sensor: int | mi.Sensor = 0,
    progress: Callable[[RenderProgress], None] | None = None,
    keep_partial: bool = False,
    render_pass: Callable[[int, int, int], mi.TensorXf] | None = None,
) -> PassesResult:
    """Render ``spp`` samples per pixel as equal passes (see :func:`plan_passes`) and average them.

    Pass ``i`` uses its own seed, derived from ``seed`` (pass 0 uses ``seed``
    itself). ``render_pass(i, spp_per_pass, pass_seed)`` renders a pass (the
    developed film), one ``mi.render`` call by default (:mod:`.tiles` renders it
    in tiles). ``progress`` is called before the first pass and after each.
    A ``KeyboardInterrupt`` propagates, unless ``keep_partial`` is set and a
    pass is done: then the mean of the finished passes comes back with
    ``interrupted=True``. The sensor's sample count is restored afterwards.
    Refuses what :func:`render` refuses.
    """
    chosen = _render_arguments(scene, spp, seed, sensor)
    sampler = chosen.sampler()
    saved_count = sampler.sample_count()
    total = saved_count if spp is None else int(spp)
    independent = sampler.class_name() == "IndependentSampler"
    per_pass, passes = plan_passes(total, independent)
    if not independent and total > 1:
        warnings.warn(f"the {sampler.class_name()} constrains sample counts, so the render is one pass "
                      "(progress shows only its end)", SinglePassNote, stacklevel=2)

    start = time.perf_counter()
    first_pass_s = 0.0
    done = spp_done = 0
    total_image = None
    names: list[str] = []
    interrupted = False

    def report() -> None:
        if progress is None:
            return
        elapsed = time.perf_counter() - start
        eta = None
        if done == passes:
            eta = 0.0
        elif done >= 2:
            eta = (elapsed - first_pass_s) / (done - 1) * (passes - done)
        progress(RenderProgress(done, passes, spp_done, total, elapsed, eta))

    try:
        report()
        for index in range(passes):
            seed_i = pass_seed(seed, index)
            if render_pass is None:
                image = _render_once(scene, per_pass, seed_i, chosen)
            else:
                image = render_pass(index, per_pass, seed_i)
                sampler.set_sample_count(per_pass)
            total_image = image if total_image is None else total_image + image
            dr.eval(total_image)
            if index == 0:
                first_pass_s = time.perf_counter() - start
                names = _channel_names(chosen.film(), image.shape[2])
            done += 1
            spp_done += sampler.sample_count()  # what the sampler made of the request
            report()
    except KeyboardInterrupt:
        if not keep_partial or done == 0:
            raise
        interrupted = True
    finally:
        sampler.set_sample_count(saved_count)
    mean = np.array(total_image, dtype=np.float32) / np.float32(done)
    return PassesResult(mean, names, spp_done, done, time.perf_counter() - start, interrupted)


def _channel_names(film: mi.Film, count: int) -> list[str]:
    names = film_channel_names(film)
    # iso_aov without a nested integrator returns only its AOV channels,
    # which come last in the film
    return names[len(names) - count:] if len(names) >= count else names


def render_image(
    scene: mi.Scene,
    /,
    spp: int | None = None,
    seed: int = 0,
    sensor: int | mi.Sensor = 0,
    progress: bool | Callable[[RenderProgress], None] = False,
    keep_partial: bool = False,
    render_pass: Callable[[int, int, int], mi.TensorXf] | None = None,
    **metadata,
) -> Image:
    """Render like :func:`render_passes` and return an :class:`~mitsuba_trilinear.io.images.Image`.

    The image shows itself in Jupyter, and ``image.write("out.exr")`` writes
    the EXR and PNG. ``progress=True`` draws a :class:`RenderBar` on stderr
    (also where stderr is not a terminal, e.g. in Jupyter); a callable
    receives each :class:`RenderProgress`. ``metadata``
    entries (e.g. ``scene="x.xml"``) join :func:`render_metadata`'s, with
    ``seed`` and ``passes``, and ``interrupted="true"`` for a render that
    ``keep_partial`` cut short.
    """
    if progress is True:
        with RenderBar() as bar:
            result = render_passes(scene, spp, seed, sensor, bar, keep_partial, render_pass)
    else:
        result = render_passes(scene, spp, seed, sensor, progress or None, keep_partial, render_pass)
    extra = {**metadata, "seed": int(seed), "passes": result.passes}
    if result.interrupted:
        extra["interrupted"] = True
    info = render_metadata(scene, result.spp, result.seconds, **extra)
    return Image(as_channels(result.image, result.names), info)


class RenderBar(Progress):
    """Draws each :class:`RenderProgress` of :func:`render_passes` as a bar: passes, spp, time, ETA.

    ``show``: as for :class:`~mitsuba_trilinear.progress.Progress` (``True``:
    wherever ``stream`` goes, ``None``: only on a terminal).
    """

    def __init__(self, stream: TextIO | None = None, show: bool | None = True) -> None:
        super().__init__("rendering", "passes", stream=stream, show=show)

    def __call__(self, p: RenderProgress) -> None:
        if p.passes_done == p.passes:
            eta = "done"
        else:
            eta = "ETA --" if p.eta_s is None else f"ETA {duration(p.eta_s)}"
        self.update(p.passes_done, f"{p.spp_done}/{p.spp} spp, {duration(p.elapsed_s)}, {eta}", total=p.passes)
