"""Animations of a loaded scene: frame plans as plain data, and applying a frame to the scene.

A :class:`Plan` is a tuple of :class:`Frame` records (index, seed and the
animated value) made by :func:`turntable_plan`, :func:`iso_sweep_plan` or
:func:`time_series_plan`; it holds no Mitsuba objects, so it can travel to
other processes (:mod:`mitsuba_trilinear.distributed`). An :class:`Animator`
remembers the loaded scene's starting state and sets a frame on it: the
turntable through the first sensor's ``to_world`` scene parameter, iso values
through the shapes' ``set_iso`` and series volumes through ``set_frame``.
:func:`render_frame` renders one frame as :func:`render_image` does, with the
frame in the metadata. Frame ``k`` renders with seed ``seed + k`` (``seed`` 0 by
default), so any frame can be rendered alone and equals that frame of a full run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import mitsuba as mi
import numpy as np

from ..checks import as_int
from ..io.images import Image
from ..plugins.base import iso_shapes
from .rendering import render_image

#: The largest sampler seed :func:`render_image` accepts.
MAX_SEED = 2**32 - 1


@dataclass(frozen=True)
class Sweep:
    """Iso values ``start`` .. ``stop`` (inclusive) in ``count`` equal steps, for the shape with id
    ``shape`` (``None``: every isosurface shape)."""

    shape: str | None
    start: float
    stop: float
    count: int

    def __post_init__(self) -> None:
        where = f"sweep {self.text()}"
        as_int(self.count, f"{where}: the frame count", minimum=1)
        if not (math.isfinite(self.start) and math.isfinite(self.stop)):
            raise ValueError(f"{where}: expected finite iso values")
        if self.stop < self.start:
            raise ValueError(f"{where}: reversed (STOP {self.stop:g} < START {self.start:g}); expected START <= STOP")
        if self.count == 1 and self.stop != self.start:
            raise ValueError(f"{where}: 1 frame cannot go from {self.start:g} to {self.stop:g}; expected N >= 2")

    def values(self) -> np.ndarray:
        """The ``count`` iso values, float64, both ends included exactly."""
        return np.linspace(self.start, self.stop, self.count)

    def text(self) -> str:
        spec = f"{self.start:g}:{self.stop:g}:{self.count}"
        return spec if self.shape is None else f"{self.shape}={spec}"


@dataclass(frozen=True)
class Frame:
    """One frame of an animation: what to set on the scene and the seed to render it with."""

    index: int
    seed: int
    #: Turntable: the sensor's angle about the orbit axis, degrees.
    angle: float | None = None
    #: Iso sweep: ``(shape id or None for every shape, iso value)``, applied in order.
    iso: tuple[tuple[str | None, float], ...] = ()
    #: Time series: the volume of the series.
    series: int | None = None

    def value(self) -> str:
        """The animated value, as the frame's metadata and progress show it."""
        if self.angle is not None:
            return f"{self.angle:g} deg"
        if self.series is not None:
            return f"volume {self.series}"
        return ", ".join(f"{'' if name is None else name + '='}{iso:g}" for name, iso in self.iso)


@dataclass(frozen=True)
class Plan:
    """The frames of an animation; ``mode`` is ``turntable``, ``iso-sweep`` or ``time-series`` and
    ``description`` the mode with its settings (written to each frame, compared by ``--resume``).
    ``from_scene``: the scene set the number of frames (a series' length, the topology changes
    of a sweep), not the settings alone."""

    mode: str
    description: str
    frames: tuple[Frame, ...] = field(default_factory=tuple)
    from_scene: bool = False

    def __len__(self) -> int:
        return len(self.frames)

    def metadata(self, frame: Frame) -> dict[str, str]:
        """Image metadata of ``frame``: index, count, animation and the animated value."""
        out = {"frame": str(frame.index), "frames": str(len(self)), "animation": self.description,
               "animated_value": frame.value()}
        if frame.angle is not None:
            out["turntable_angle_deg"] = repr(frame.angle)
        if frame.series is not None:
            out["series_frame"] = str(frame.series)
        return out


def _seeds(count: int, seed: int) -> list[int]:
    seed = as_int(seed, "seed", minimum=0, maximum=MAX_SEED)
    if seed + count - 1 > MAX_SEED:
        raise ValueError(f"seed: frame k uses seed + k, so seed must be <= {MAX_SEED - count + 1} "
                         f"for {count} frames, got {seed}")
    return [seed + k for k in range(count)]


def turntable_plan(count: int, seed: int = 0) -> Plan:
    """``count`` frames over 360 degrees: frame ``k`` at ``360 * k / count``."""
    count = as_int(count, "turntable: the frame count", minimum=1)
    frames = tuple(Frame(k, s, angle=360.0 * k / count) for k, s in enumerate(_seeds(count, seed)))
    return Plan("turntable", f"turntable {count}", frames)


def iso_sweep_plan(sweeps: Sequence[Sweep], seed: int = 0) -> Plan:
    """One frame per step of the sweeps, which must have one frame count; sweeps of one shape
    (or two of every shape) may not repeat."""
    if not sweeps:
        raise ValueError("iso sweep: no sweep given")
    counts = {s.count for s in sweeps}
    if len(counts) > 1:
        raise ValueError(f"iso sweep: the sweeps {', '.join(s.text() for s in sweeps)} differ in frame count; "
                         "expected one N")
    names = [s.shape for s in sweeps]
    repeated = sorted({str(n) if n is not None else "every shape" for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"iso sweep: more than one sweep for {', '.join(repeated)}")
    # the sweep of every shape first, so that a named shape's own sweep wins
    ordered = sorted(sweeps, key=lambda s: s.shape is not None)
    values = [s.values() for s in ordered]
    (count,) = counts
    frames = tuple(Frame(k, s, iso=tuple((sw.shape, float(v[k])) for sw, v in zip(ordered, values)))
                   for k, s in enumerate(_seeds(count, seed)))
    return Plan("iso-sweep", "iso-sweep " + " ".join(s.text() for s in ordered), frames)


def change_stops(sweep: Sweep, changes) -> list[float]:
    """Iso values just before and just after each topology change inside the sweep's range
    (:class:`mitsuba_trilinear.topo.Change` records: ``value``, and ``below`` / ``above``, the
    nearest float32 values on either side): halfway to the neighbouring change (or end) or
    1/1000 of the range if nearer, as float32 values (the kernel's iso values are), never
    past the neighbours."""
    inside = sorted((c for c in changes if sweep.start < c.value < sweep.stop), key=lambda c: c.value)
    span = sweep.stop - sweep.start
    values: list[float] = []
    for k, c in enumerate(inside):
        lo = inside[k - 1].above if k else sweep.start
        hi = inside[k + 1].below if k + 1 < len(inside) else sweep.stop
        before = float(np.float32(c.value - min((c.value - lo) / 2, 1e-3 * span)))
        after = float(np.float32(c.value + min((hi - c.value) / 2, 1e-3 * span)))
        values += [min(max(before, lo), c.below), max(min(after, hi), c.above)]
    return values


def topology_sweep_plan(sweep: Sweep, changes, seed: int = 0) -> Plan:
    """An iso sweep that stops just before and after each of ``changes`` (where the shape's
    isosurface changes topology: :attr:`mitsuba_trilinear.topo.Topology.changes`) within
    ``sweep``'s range; ``sweep.count`` caps the frames."""
    values = change_stops(sweep, changes)
    if not values:
        raise ValueError(f"iso sweep: the topology does not change between {sweep.start:g} and {sweep.stop:g}")
    if len(values) > sweep.count:
        raise ValueError(f"iso sweep: {len(values) // 2} topology changes between {sweep.start:g} and "
                         f"{sweep.stop:g} need {len(values)} frames, more than N = {sweep.count}; narrow the range "
                         "or raise N")
    frames = tuple(Frame(k, s, iso=((sweep.shape, v),)) for k, (s, v) in enumerate(zip(_seeds(len(values), seed), values)))
    return Plan("iso-sweep", f"iso-sweep {sweep.text()} at-changes", frames, from_scene=True)


def series_length(scene: mi.Scene) -> int:
    """The number of volumes of the scene's time series: shapes with more than one volume
    (``shape.frame_count``) must agree; ``ValueError`` when there are none or they differ."""
    counts = {getattr(s, "shape_id", "?"): int(getattr(s, "frame_count", 1)) for s in iso_shapes(scene)}
    series = {name: n for name, n in counts.items() if n > 1}
    if not series:
        raise ValueError("time series: the scene has no isosurface shape with more than one volume")
    if len(set(series.values())) > 1:
        raise ValueError("time series: the shapes' series differ in length: "
                         + ", ".join(f"{name} {n}" for name, n in series.items()))
    return next(iter(series.values()))


def time_series_plan(count: int, seed: int = 0) -> Plan:
    """One frame per volume of a series of ``count`` volumes (see :func:`series_length`)."""
    count = as_int(count, "time series: the volume count", minimum=1)
    return Plan("time-series", f"time-series {count}",
                tuple(Frame(k, s, series=k) for k, s in enumerate(_seeds(count, seed))), from_scene=True)


def orbit_axis(to_world: np.ndarray) -> np.ndarray:
    """The orbit's up axis: the camera's up (the ``y`` column of ``to_world``) snapped to the
    nearest world axis, since ``look_at`` tilts the stored up by the camera's elevation."""
    up = np.asarray(to_world, dtype=np.float64)[:3, 1]
    axis = np.zeros(3)
    i = int(np.argmax(np.abs(up)))
    axis[i] = math.copysign(1.0, up[i])
    return axis


def rotation_about(axis: np.ndarray, centre: np.ndarray, angle_deg: float) -> np.ndarray:
    """The 4x4 rotation by ``angle_deg`` (right-handed) about the line through ``centre`` along unit ``axis``."""
    x, y, z = np.asarray(axis, dtype=np.float64)
    theta = math.radians(angle_deg)
    c, s = math.cos(theta), math.sin(theta)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    r = np.eye(3) + s * k + (1.0 - c) * (k @ k)  # Rodrigues
    m = np.eye(4)
    m[:3, :3] = r
    centre = np.asarray(centre, dtype=np.float64)
    m[:3, 3] = centre - r @ centre
    return m


class Animator:
    """Sets the frames of a :class:`Plan` on a loaded scene (see the module's description).

    It remembers the first sensor's ``to_world``, the orbit centre (the scene's
    bounding-box centre) and axis (:func:`orbit_axis`); :meth:`check` raises a
    one-line ``ValueError`` for a plan the scene cannot play (an unknown shape id,
    a series it does not have) before anything is rendered.
    """

    def __init__(self, scene: mi.Scene) -> None:
        self.scene = scene
        self.sensor = scene.sensors()[0]
        self._sensor_params = mi.traverse(self.sensor)
        # JIT variants hold the matrix as (4, 4, 1): one transform per lane
        self.base_to_world = np.array(self.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
        self.axis = orbit_axis(self.base_to_world)
        box = scene.bbox()
        self.centre = (np.array(box.center(), dtype=np.float64).reshape(3) if box.valid()
                       else np.zeros(3))
        self.shapes = iso_shapes(scene)
        self._by_id = {getattr(s, "shape_id", None): s for s in self.shapes}

    def check(self, plan: Plan, option: str) -> None:
        """Refuse a plan this scene cannot play; messages start with ``option``."""
        if plan.mode == "iso-sweep":
            if not self.shapes:
                raise ValueError(f"{option}: the scene has no isosurface shapes")
            for name, _ in plan.frames[0].iso:
                if name is not None and name not in self._by_id:
                    raise ValueError(f"{option}: no isosurface shape {name!r}; the scene's isosurface shapes: "
                                     f"{', '.join(map(str, self._by_id))}")
        elif plan.mode == "time-series":
            count = series_length(self.scene)
            if count != len(plan):
                raise ValueError(f"{option}: the plan has {len(plan)} frames but the series {count} volumes")

    def camera_to_world(self, angle_deg: float) -> np.ndarray:
        """The first sensor's ``to_world`` at ``angle_deg`` of the turntable."""
        return rotation_about(self.axis, self.centre, angle_deg) @ self.base_to_world

    def apply(self, frame: Frame) -> None:
        """Set ``frame`` on the scene (only what it animates; the rest stays as it is)."""
        if frame.angle is not None:
            self._sensor_params["to_world"] = mi.Transform4f(self.camera_to_world(frame.angle).tolist())
            self._sensor_params.update()
        for name, iso in frame.iso:
            for shape in self.shapes if name is None else [self._by_id[name]]:
                shape.set_iso(iso)
        if frame.series is not None:
            for shape in self.shapes:
                if getattr(shape, "frame_count", 1) > 1:
                    shape.set_frame(frame.series)


def render_frame(animator: Animator, plan: Plan, frame: Frame, spp: int | None = None,
                 progress=False, **metadata) -> Image:
    """Set ``frame`` on the animator's scene and render it (:func:`render_image`, seed
    ``frame.seed``), with :meth:`Plan.metadata` and ``metadata`` in the image's metadata."""
    animator.apply(frame)
    extra = plan.metadata(frame)
    if frame.angle is not None:  # where the camera went, as the sensor holds it
        origin = np.array(animator.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)[:3, 3]
        extra["camera_origin"] = ", ".join(repr(float(v)) for v in origin)
    return render_image(animator.scene, spp=spp, seed=frame.seed, progress=progress, **metadata, **extra)
