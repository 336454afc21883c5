"""Renders of the package's sampling integrators: one wavefront of camera samples, film
accumulation that gives the same bytes run after run, and windows of the film (tiles)
that equal the same pixels of the whole render.

Mitsuba's C++ ``SamplingIntegrator.render`` splats each sample into the film with atomic
additions from every thread. With a filter wider than a pixel (the default gaussian) a
pixel receives samples from several threads, whose order of addition changes from run to
run, and so do the last bits of a few per cent of the pixels. Here the film is summed
in a fixed order (:func:`_accumulate`), so a render
depends only on its scene, seed and sample count, whatever the threads.

A sample's random numbers come from the sensor's sampler as in Mitsuba. For the
``independent`` sampler they depend only on the sample's index in the wavefront of the
whole film: :class:`KeyedSampler` draws the same numbers for any subset of those indices,
so a window rendered alone (with the samples of the pixels around it that its filter
reaches) holds the same values, bit for bit, as those pixels of the whole render.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ...frozen import collector_paused


@dataclass(frozen=True)
class Window:
    """Film pixels ``[x, x + width) x [y, y + height)`` of the sensor's crop (crop-relative)."""

    x: int
    y: int
    width: int
    height: int


class KeyedSampler(mi.Sampler):
    """Mitsuba's ``independent`` sampler for an arbitrary set of its wavefront's samples.

    Mitsuba seeds sample ``i`` of a wavefront with a PCG32 generator whose state and
    stream come from TEA(base seed + seed, i). This sampler does the same with ``keys[j]``
    in place of ``i`` for its own lane ``j``, so it draws, per key, what the independent
    sampler would draw for the whole film.
    """

    DRJIT_STRUCT = {"rng": mi.PCG32}

    # drjit's loops copy the sampler (its ``rng`` is loop state) by calling this without arguments.
    def __init__(self, base_seed: int = 0, sample_count: int = 1, keys: mi.UInt32 | None = None) -> None:
        props = mi.Properties("independent")
        props["sample_count"] = int(sample_count)
        super().__init__(props)
        self.base_seed = int(base_seed)
        self.keys = mi.UInt32(0) if keys is None else mi.UInt32(keys)
        self.rng = mi.PCG32()

    def seed(self, seed, wavefront_size: int = 0xFFFFFFFF) -> None:
        v0, v1 = mi.sample_tea_32(mi.UInt32(self.base_seed) + mi.UInt32(seed), self.keys)
        self.rng = mi.PCG32(dr.width(self.keys))
        self.rng.seed(v0, v1)

    def next_1d(self, active=True) -> mi.Float:
        return self.rng.next_float32(active)

    def next_2d(self, active=True) -> mi.Point2f:
        x = self.next_1d(active)
        return mi.Point2f(x, self.next_1d(active))

    def to_string(self) -> str:
        return f"KeyedSampler[base_seed={self.base_seed}, lanes={dr.width(self.keys)}]"


def base_seed(sampler: mi.Sampler) -> int:
    """The ``seed`` property of an ``independent`` sampler (Python sees it only in its description)."""
    match = re.search(r"base_seed = (\d+)", str(sampler))
    if sampler.class_name() != "IndependentSampler" or match is None:
        raise ValueError(f"a film window needs the 'independent' sampler, got {sampler.class_name()}")
    return int(match.group(1))


def reach(film: mi.Film) -> int:
    """How many pixels away from its own pixel a sample's filter reaches (0 for the box filter)."""
    rfilter = film.rfilter()
    if rfilter.is_box_filter():
        return 0
    # A sample at u in [p, p + 1) reaches the pixel centres within the filter's radius.
    return int(rfilter.radius() + 0.5)


def render_block(integrator: mi.SamplingIntegrator, scene: mi.Scene, sensor: mi.Sensor, seed, spp: int,
                 window: Window | None = None) -> mi.TensorXf:
    """The film's accumulated channels (``[h, w, channels]``, weight channel included, not
    developed) of the crop, or of ``window`` with the same samples as the whole crop.

    ``spp`` 0 keeps the sensor's sample count. The channels are those
    ``film.prepare(integrator.aov_names())`` announces.
    """
    film = sensor.film()
    sampler = sensor.sampler()
    if spp:
        sampler.set_sample_count(int(spp))
    spp = sampler.sample_count()
    channel_count = film.prepare(integrator.aov_names())
    crop_w, crop_h = (int(v) for v in film.crop_size())
    border = int(film.rfilter().border_size()) if film.sample_border() else 0
    grid_w, grid_h = crop_w + 2 * border, crop_h + 2 * border  # pixels that receive samples
    grid_x0 = -border  # crop-relative position of the sampled grid
    out = window or Window(0, 0, crop_w, crop_h)
    if out.width < 1 or out.height < 1 or out.x < 0 or out.y < 0 or out.x + out.width > crop_w \
            or out.y + out.height > crop_h:
        raise ValueError(f"window {out} lies outside the film's crop ({crop_w}x{crop_h})")

    # -- Lanes: the sampled pixels whose filter reaches the output pixels --
    r = reach(film)
    lo_x = max(out.x - r - grid_x0, 0) if window else 0
    lo_y = max(out.y - r - grid_x0, 0) if window else 0
    hi_x = min(out.x + out.width + r - grid_x0, grid_w) if window else grid_w
    hi_y = min(out.y + out.height + r - grid_x0, grid_h) if window else grid_h
    lane_w, lane_h = hi_x - lo_x, hi_y - lo_y
    count = lane_w * lane_h * spp
    if count >= 2**32:
        raise ValueError(f"{count} samples in one wavefront exceed 2^32: render fewer samples per pass")
    # Sizes and offsets enter the kernels as opaque values, so that another window or
    # sample count reuses the compiled kernels.
    lane = dr.arange(mi.UInt32, count)
    pixel = lane // dr.opaque(mi.UInt32, spp)
    width = dr.opaque(mi.UInt32, lane_w)
    gx, gy = pixel % width + dr.opaque(mi.UInt32, lo_x), pixel // width + dr.opaque(mi.UInt32, lo_y)

    sampler.set_samples_per_wavefront(spp)
    if window is None:
        sampler.seed(seed, count)
    else:  # the whole film's sample indices, so that the window draws the same numbers
        spp_o = dr.opaque(mi.UInt32, spp)
        sampler = KeyedSampler(base_seed(sampler), spp, (gy * dr.opaque(mi.UInt32, grid_w) + gx) * spp_o + lane % spp_o)
        sampler.seed(seed, count)

    # -- Camera rays, as Mitsuba's SamplingIntegrator.render makes them --
    crop_offset = mi.ScalarPoint2f(film.crop_offset())
    pos = mi.Point2f(mi.Float(gx), mi.Float(gy)) + _opaque_point(crop_offset + float(grid_x0))
    sample_pos = pos + sampler.next_2d()
    adjusted = dr.fma(sample_pos, 1.0 / mi.ScalarVector2f(film.crop_size()),
                      -crop_offset / mi.ScalarVector2f(film.crop_size()))
    aperture = sampler.next_2d() if sensor.needs_aperture_sample() else mi.Point2f(0.5)
    time = mi.Float(sensor.shutter_open())
    if sensor.shutter_open_time() > 0:
        time += sampler.next_1d() * sensor.shutter_open_time()
    wavelength_sample = sampler.next_1d() if mi.is_spectral else mi.Float(0.0)
    ray, ray_weight = sensor.sample_ray_differential(time, wavelength_sample, adjusted, aperture)
    if ray.has_differentials:
        ray.scale_differential(dr.rsqrt(float(spp)))

    # -- The integrator's samples, as film channels --
    spec, valid, aovs = integrator.sample(scene, sampler, ray, sensor.get_medium(), mi.Bool(True))
    spec = mi.unpolarized_spectrum(ray_weight * spec)
    alpha = dr.select(valid, 1.0, 0.0)
    if mi.has_flag(film.flags(), mi.FilmFlags.Special):
        channels = list(film.prepare_sample(spec, ray.wavelengths, channel_count, 1.0, alpha, mi.Bool(True)))
    else:
        if mi.is_spectral:
            rgb = mi.spectrum_to_srgb(spec, ray.wavelengths)
        elif mi.is_monochromatic:
            rgb = mi.Color3f(spec.x)
        else:
            rgb = mi.Color3f(spec)
        channels = [rgb.x, rgb.y, rgb.z]
        channels += [alpha, mi.Float(1.0)] if mi.has_flag(film.flags(), mi.FilmFlags.Alpha) else [mi.Float(1.0)]
        channels += list(aovs)
    if len(channels) != channel_count:
        raise ValueError(f"{type(integrator).__name__}: {len(channels)} sample channels, film expects {channel_count}")
    put_at = pos if r == 0 else sample_pos  # the box filter ignores the offset, as Mitsuba does

    # -- Film: the sums in a fixed order --
    values = _accumulate(film, put_at, channels, out, r, Window(lo_x + grid_x0, lo_y + grid_x0, lane_w, lane_h), spp)
    return mi.TensorXf(values, shape=(out.height, out.width, channel_count))


def _opaque_point(p) -> mi.Point2f:
    return mi.Point2f(dr.opaque(mi.Float, float(p[0])), dr.opaque(mi.Float, float(p[1])))


@dr.syntax
def _accumulate(film: mi.Film, put_at: mi.Point2f, channels: list, out: Window, r: int,
                lanes: Window, spp: int) -> mi.Float:
    """Channel-interleaved sums over the ``out`` pixels of filter weight x sample channels.

    The samples lie in the pixels of ``lanes`` (crop-relative), ``spp`` consecutive
    lanes per pixel, row by row. Each reaches the pixels within ``r`` of its own whose
    centres lie within the filter's radius, with Mitsuba's image-block weights (the
    filter at the pixel centre minus the sample position; weight 1 at its own pixel
    for the box filter). Two kernels, each summing in a fixed order: one lane per
    sampled pixel reads its samples once, in order, and sums them into one partial
    sum per pixel it reaches (offsets row by row); then each output pixel adds the
    partial sums its neighbours ``q - d`` sent it, in the same order of offsets. So
    every bit of a pixel depends on its samples only, whatever the threads, and a
    window sums exactly as the whole film does. A zero weight adds nothing (a NaN
    sample does not reach pixels its filter does not).
    """
    n_channels, count = len(channels), dr.width(put_at)
    crop_offset = mi.ScalarPoint2f(film.crop_offset())
    lane = dr.arange(mi.UInt32, count)
    pixel = lane // dr.opaque(mi.UInt32, spp)
    width = dr.opaque(mi.UInt32, lanes.width)
    # the sample's own pixel centre in film coordinates
    centre = (mi.Point2f(mi.Float(pixel % width), mi.Float(pixel // width))
              + _opaque_point(crop_offset + mi.ScalarVector2f(lanes.x + 0.5, lanes.y + 0.5)))
    weights_x, weights_y = [], []  # per offset: each sample's weight along the axis
    if r > 0:
        rfilter, radius = film.rfilter(), film.rfilter().radius()
        for i in range(-r, r + 1):
            for weights, rel in ((weights_x, centre.x + float(i) - put_at.x), (weights_y, centre.y + float(i) - put_at.y)):
                weights.append(dr.select(dr.abs(rel) <= radius, rfilter.eval(rel), 0.0))
    dr.eval(channels, weights_x, weights_y)  # read by gathers below

    # -- Partial sums: per sampled pixel, what its samples give each pixel they reach --
    # (sizes as opaque values, so that another window, film or sample count reuses the kernels)
    side = 2 * r + 1
    offsets = side * side  # (dx, dy) = (i - r, j - r) is offset j * side + i
    per_pixel = dr.opaque(mi.UInt32, spp)
    first = dr.arange(mi.UInt32, lanes.width * lanes.height) * per_pixel
    sums = [mi.Float(0.0) for _ in range(offsets * n_channels)]
    k = mi.UInt32(0)
    # (what the loop only reads stays out of its state: drjit would trace it twice)
    while dr.hint(k < per_pixel, exclude=[channels, first, per_pixel, weights_x, weights_y]):
        sample = first + k
        values = [channels[c] if dr.width(channels[c]) == 1 else dr.gather(mi.Float, channels[c], sample)
                  for c in range(n_channels)]
        wx = [dr.gather(mi.Float, w, sample) for w in weights_x] or [mi.Float(1.0)]
        wy = [dr.gather(mi.Float, w, sample) for w in weights_y] or [mi.Float(1.0)]
        for o in range(offsets):
            weight = wx[o % side] * wy[o // side]
            for c in range(n_channels):
                sums[o * n_channels + c] += dr.select(weight != 0.0, weight * values[c], 0.0)
        k += 1
    dr.eval(sums)  # read by gathers below

    # -- Each output pixel: the partial sums of its neighbours, offsets in order --
    q = dr.arange(mi.UInt32, out.width * out.height)
    qx = mi.Int32(q % dr.opaque(mi.UInt32, out.width)) + dr.opaque(mi.Int32, out.x - lanes.x)
    qy = mi.Int32(q // dr.opaque(mi.UInt32, out.width)) + dr.opaque(mi.Int32, out.y - lanes.y)
    lw, lh = dr.opaque(mi.Int32, lanes.width), dr.opaque(mi.Int32, lanes.height)
    totals = [mi.Float(0.0) for _ in range(n_channels)]
    for o in range(offsets):
        sx, sy = qx - (o % side - r), qy - (o // side - r)  # the source pixel, in the lanes' grid
        inside = (sx >= 0) & (sx < lw) & (sy >= 0) & (sy < lh)
        at = mi.UInt32(sy) * mi.UInt32(lw) + mi.UInt32(sx)
        for c in range(n_channels):
            totals[c] += dr.gather(mi.Float, sums[o * n_channels + c], at, inside)
    interleaved = dr.zeros(mi.Float, out.width * out.height * n_channels)
    for c, total in enumerate(totals):
        dr.scatter(interleaved, total, q * n_channels + c)
    return interleaved


def develop_block(sensor: mi.Sensor, integrator: mi.SamplingIntegrator, block: mi.TensorXf) -> mi.TensorXf:
    """The film's developed image of accumulated channels ``block`` (:func:`render_block`)."""
    film = sensor.film()
    film.prepare(integrator.aov_names())
    film.put_block(mi.ImageBlock(block, offset=film.crop_offset(), rfilter=film.rfilter()))
    return film.develop()


def render(integrator: mi.SamplingIntegrator, scene: mi.Scene, sensor=0, seed=0, spp: int = 0,
           develop: bool = True, evaluate: bool = True, block: mi.TensorXf | None = None) -> mi.TensorXf:
    """``SamplingIntegrator.render`` through :func:`render_block`: the package's sampling
    integrators use it (``render = wavefront.render``), so that a render gives the same
    bytes run after run, unlike Mitsuba's atomically accumulated film.

    ``block`` (the whole crop's accumulated channels, e.g. stitched from windows)
    is developed instead of rendering. An integrator may post-process the developed
    image with a ``developed(image)`` method.
    """
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    if block is None:
        # Paused collector: a garbage scene freed while the kernel records changes the
        # number of registered shapes between two calls of one shape method, and drjit
        # 1.5 then defines the same callable twice in the kernel (LLVM aborts).
        with collector_paused():
            block = render_block(integrator, scene, sensor, seed, spp)
    if not develop:
        film = sensor.film()
        film.prepare(integrator.aov_names())
        film.put_block(mi.ImageBlock(block, offset=film.crop_offset(), rfilter=film.rfilter()))
        return mi.TensorXf()
    image = develop_block(sensor, integrator, block)
    post = getattr(integrator, "developed", None)
    if post is not None:
        image = post(image)
    if evaluate:
        dr.eval(image)
    return image


def renders_windows(integrator) -> bool:
    """Does ``integrator`` render through :func:`render` (so that windows of its film can be rendered)?"""
    return getattr(type(integrator), "render", None) is render
