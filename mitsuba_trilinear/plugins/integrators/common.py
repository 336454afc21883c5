"""Ray queries that see both Mitsuba's own geometry and the trilinear isosurfaces.

Mitsuba's ray tracer (Embree) never calls Python intersection code, so the
``trilinear`` shape is invisible to ``scene.ray_intersect``. Every integrator
of this package therefore traces rays through the two functions here:

* :func:`intersect` -- nearest hit among the scene's geometry and every
  trilinear shape, as one ``mi.SurfaceInteraction3f`` (plus a mask of the
  lanes whose winner is an isosurface);
* :func:`ray_test` -- shadow-ray occlusion against both.

The trilinear shapes of a scene are a Python list; each shape adds its own
kernel to the traced program (a Python loop over the shapes at trace time).

This module also holds what the integrators share: property parsing with
clear errors, the power-heuristic MIS weight, and :class:`PathIntegrator`,
the base of the path tracers.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ...checks import as_int
from . import wavefront


# --------------------------------------------------------------------------
# Scene queries
# --------------------------------------------------------------------------


@dataclass
class SceneHit:
    """Where a ray first meets the scene or one of its isosurfaces, before the
    interaction is built (pbrt's split: finding the hit, then the interaction).

    ``scene``: Mitsuba's preliminary intersection; ``shapes``: each isosurface
    shape's kernel hit; ``winner``: 0 for the scene (or a miss), ``k + 1`` for
    ``shapes[k]``. A PyTree, so that loops can carry it.
    """

    scene: mi.PreliminaryIntersection3f
    shapes: tuple
    winner: mi.UInt32

    def on_iso(self) -> mi.Bool:
        return self.winner != 0


def intersect_preliminary(
    scene: mi.Scene, shapes: list, ray: mi.Ray3f, active: mi.Bool = True, coherent: bool = False
) -> SceneHit:
    """Nearest hit along ``ray`` over the scene and ``shapes`` (no interaction yet).

    The scene's own geometry is intersected first; its hit distance becomes
    ``maxt`` for the first isosurface shape, whose hit (if nearer) shortens it
    for the next one, and so on, so every shape stops marching at the nearest
    surface found so far. Ties go to the earlier candidate (scene, then shapes
    in list order).
    """
    active = mi.Bool(active)
    pi = scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)
    ray_near = mi.Ray3f(ray)  # nearest-so-far distance, the maxt of the following queries
    ray_near.maxt = dr.select(active & pi.is_valid(), pi.t, ray.maxt)
    winner = mi.UInt32(0)
    hits = []
    for k, shape in enumerate(shapes):
        hit = shape.intersect_preliminary(ray_near, active)
        nearer = active & hit.is_valid() & (hit.t < ray_near.maxt)
        ray_near.maxt = dr.select(nearer, hit.t, ray_near.maxt)
        winner = dr.select(nearer, k + 1, winner)
        hits.append(hit)
    return SceneHit(pi, tuple(hits), winner)


def no_hit(shapes: list) -> SceneHit:
    """A :class:`SceneHit` of nothing (zeros, one lane) for ``shapes``: the initial value of
    loop state that holds a hit, before the loop's first query."""
    return SceneHit(dr.zeros(mi.PreliminaryIntersection3f), tuple(dr.zeros(shape.hit_type()) for shape in shapes),
                    mi.UInt32(0))


def interaction(
    scene: mi.Scene, shapes: list, ray: mi.Ray3f, hit: SceneHit, active: mi.Bool = True,
    ray_flags=mi.RayFlags.All,
) -> mi.SurfaceInteraction3f:
    """The surface interaction of ``hit`` (of :func:`intersect_preliminary` with the same
    ``shapes`` and ``ray``). Only the winner of each lane builds it: the scene where it
    wins or nothing is hit (so that misses carry the usual ``wi``/``t = inf`` that
    environment emitters expect), the winning isosurface shape elsewhere; there
    ``si.prim_index`` is the hit cell (the low 32 bits of its index on grids of more than
    2^32 - 1 cells) and ``si.shape`` the isosurface shape.
    ``ray_flags`` as Mitsuba's (``DetachShape``, ``FollowShape`` for derivatives)."""
    active = mi.Bool(active)
    si = hit.scene.compute_surface_interaction(ray, ray_flags, active & (hit.winner == 0))
    for k, (shape, shape_hit) in enumerate(zip(shapes, hit.shapes)):
        won = active & (hit.winner == k + 1)
        si = dr.select(won, shape.compute_interaction(ray, shape_hit, won, ray_flags=ray_flags), si)
    return si


def intersect(
    scene: mi.Scene,
    shapes: list,
    ray: mi.Ray3f,
    active: mi.Bool = True,
    coherent: bool = False,
) -> tuple[mi.SurfaceInteraction3f, mi.Bool]:
    """Nearest surface interaction along ``ray`` over the scene and ``shapes``
    (:func:`intersect_preliminary`, then :func:`interaction`).

    Returns ``(si, on_iso)``: ``on_iso`` marks lanes whose hit lies on an isosurface.
    """
    active = mi.Bool(active)
    hit = intersect_preliminary(scene, shapes, ray, active, coherent)
    return interaction(scene, shapes, ray, hit, active), active & hit.on_iso()


def ray_test(scene: mi.Scene, shapes: list, ray: mi.Ray3f, active: mi.Bool = True) -> mi.Bool:
    """Is anything (scene geometry or an isosurface) hit with ``0 <= t <= ray.maxt``?

    Shapes are only queried on lanes that are still unoccluded.
    """
    active = mi.Bool(active)
    occluded = scene.ray_test(ray, active)
    for shape in shapes:
        occluded |= shape.ray_test(ray, active & ~occluded)
    return active & occluded


def skip_area_emitters(
    scene: mi.Scene, shapes: list, ray: mi.Ray3f, hit: SceneHit, active: mi.Bool = True
) -> tuple[mi.Ray3f, SceneHit]:
    """Continue ``ray`` through every area emitter it hits (for ``hide_emitters``).

    ``hit`` is the ray's first hit; returns the ray that leaves the last emitter
    passed and its first hit that is not on an area emitter (or a miss). Lanes
    outside ``active`` keep their ray and hit.
    """
    return _skip_area_emitters(scene, shapes, mi.Ray3f(ray), hit, mi.Bool(active))


def _on_emitter(scene, shapes, ray, hit, active):
    si = interaction(scene, shapes, ray, hit, active, mi.RayFlags.Minimal)
    return si, active & si.is_valid() & (si.shape.emitter() != None)  # noqa: E711


@dr.syntax
def _skip_area_emitters(scene, shapes, ray, hit, active):
    si, skipping = _on_emitter(scene, shapes, ray, hit, active)
    while skipping:
        ray = si.spawn_ray(ray.d)
        hit = intersect_preliminary(scene, shapes, ray, skipping)
        si, skipping = _on_emitter(scene, shapes, ray, hit, skipping)
    return ray, hit


def spawn_shadow_ray(si: mi.SurfaceInteraction3f, ds: mi.DirectionSample3f) -> mi.Ray3f:
    """Shadow ray from ``si`` towards an emitter sample, as Mitsuba builds it."""
    return si.spawn_ray_to(ds.p)


# --------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------


def check_variant(plugin: str) -> None:
    """Refuse polarized variants (the integrators do not track Mueller matrices)."""
    if mi.is_polarized:
        raise ValueError(
            f"{plugin}: polarized variant {mi.variant()!r} is not supported; "
            "use an rgb, spectral or mono variant"
        )


def loops_traced_once() -> contextlib.AbstractContextManager:
    """Scope for an integrator's loops (``with loops_traced_once(): while ...``): with
    ``OptimizeLoops`` drjit traces a loop body a second time to drop loop state that stays
    the same (a sampler's stream increment, the path's time), and every loop nested in it
    again each time; carried along, such state costs less than that trace. What a loop
    only reads is left out of its state with ``dr.hint(..., exclude=[...])``."""
    return dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, False)


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (exponent 2) weight of technique ``a``; 0 where undefined."""
    a2 = dr.square(pdf_a)
    w = a2 / (a2 + dr.square(pdf_b))
    return dr.select(dr.isfinite(w), w, 0.0)


class PropertyReader:
    """Reads plugin properties with messages that name the plugin and property.

    Call :meth:`finish` at the end of the constructor: it rejects properties
    the plugin does not know (typos would otherwise be silently ignored).
    """

    def __init__(self, plugin: str, props: mi.Properties):
        self.plugin = plugin
        self.props = props
        self.known: set[str] = set()

    def _raw(self, name, default):
        self.known.add(name)
        if name not in self.props:
            return default
        try:
            return self.props[name]
        except Exception as exc:  # pragma: no cover - unusual property types
            raise ValueError(f"{self.plugin}: cannot read property {name!r} ({exc})") from None

    def has(self, name: str) -> bool:
        return name in self.props

    def int(self, name: str, default: int, minimum: int | None = None) -> int:
        return as_int(self._raw(name, default), f"{self.plugin}: {name!r}", minimum)

    def bool(self, name: str, default: bool) -> bool:
        value = self._raw(name, default)
        if not isinstance(value, bool):
            raise ValueError(f"{self.plugin}: {name!r} must be a boolean, got {value!r}")
        return value

    def string(self, name: str, default: str) -> str:
        value = self._raw(name, default)
        if not isinstance(value, str):
            raise ValueError(f"{self.plugin}: {name!r} must be a string, got {value!r}")
        return value

    def finish(self) -> None:
        """Raise ``ValueError`` for properties that were never read (typos)."""
        unknown = sorted(self.props.unqueried())
        if unknown:
            raise ValueError(
                f"{self.plugin}: unknown parameter(s) {', '.join(repr(n) for n in unknown)}; "
                f"known: {', '.join(sorted(self.known))} (and Mitsuba's block_size, timeout)"
            )


#: ``max_depth = -1`` (unbounded) as the unsigned depth limit the path loops compare with.
UNBOUNDED = 2**32 - 1


def path_options(read: PropertyReader, default_depth: int = -1) -> tuple[int, int, bool]:
    """``max_depth`` (-1 becomes :data:`UNBOUNDED`), ``rr_depth`` and ``hide_emitters``, as
    Mitsuba's path tracers read them."""
    max_depth = read.int("max_depth", default_depth, minimum=-1)
    rr_depth = read.int("rr_depth", 5, minimum=1)
    hide = read.bool("hide_emitters", False)
    return (UNBOUNDED if max_depth == -1 else max_depth), rr_depth, hide


def depth_text(max_depth: int) -> int:
    """``max_depth`` as the user gave it (-1 for unbounded), for descriptions."""
    return -1 if max_depth == UNBOUNDED else max_depth


class PathIntegrator(mi.SamplingIntegrator):
    """Base of the package's path tracers (``iso_path``, ``iso_volpath``): Mitsuba's path
    options (``max_depth``, ``rr_depth``, ``hide_emitters``) and a render that gives the same
    bytes run after run (:mod:`.wavefront`). Subclasses name their ``PLUGIN`` and ``sample``."""

    PLUGIN = ""  # plugin name; also how the scene loader recognises the package's integrators

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        check_variant(self.PLUGIN)
        read = PropertyReader(self.PLUGIN, props)
        self.max_depth, self.rr_depth, self.hide_emitters = path_options(read)
        read.finish()

    render = wavefront.render

    def aov_names(self) -> list[str]:
        return []

    def to_string(self) -> str:
        return (f"{type(self).__name__}[max_depth={depth_text(self.max_depth)}, rr_depth={self.rr_depth}, "
                f"hide_emitters={self.hide_emitters}]")

