"""The ``iso_prb`` integrator: path replay backpropagation, seeing isosurfaces.

Its path loop (:class:`IsoPathReplay`) is shared with ``iso_prb_projective``,
which calls it with the extra arguments of Mitsuba's projective integrators.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
from mitsuba.ad.integrators.common import RBIntegrator, solid_angle_to_area_jacobian

from . import common
from ..base import iso_shapes
from ...frozen import collector_paused


def path_replay(cls):
    """Class decorator: the PRB path loop over the package's ray queries (:class:`IsoPathReplay`)
    for a subclass of Mitsuba's ``RBIntegrator`` (``iso_prb``) or ``PSIntegrator``
    (``iso_prb_projective``). Nanobind classes take a single base, so the loop is
    copied in rather than mixed in; the class's ``__init__`` calls :func:`init_path_replay`."""
    for name, value in vars(IsoPathReplay).items():
        if not name.startswith("__"):
            setattr(cls, name, value)
    # as in wavefront.render: no scene freed while a kernel records (drjit 1.5 would
    # define a shape method's callable twice when the shape count changes mid-kernel)
    for name in ("render", "render_forward", "render_backward"):
        setattr(cls, name, collector_paused()(getattr(cls, name)))
    return cls


def init_path_replay(integrator, props: mi.Properties, base_init, base_options: tuple = ()) -> None:
    """Read the path options (``max_depth``, ``rr_depth``, ``hide_emitters``), run the Mitsuba
    base's ``__init__`` (``base_init``, which reads ``base_options``), then refuse unknown
    properties."""
    common.check_variant(integrator.PLUGIN)
    read = common.PropertyReader(integrator.PLUGIN, props)
    read.known.update(base_options)
    integrator.max_depth, integrator.rr_depth, integrator.hide = common.path_options(read, default_depth=6)
    base_init(props)
    read.finish()


class IsoPathReplay:
    """The methods :func:`path_replay` gives an integrator class."""

    def aov_names(self) -> list[str]:
        return []

    def to_string(self) -> str:
        depth = common.depth_text(self.max_depth)
        return f"{type(self).__name__}[max_depth={depth}, rr_depth={self.rr_depth}, hide_emitters={self.hide}]"

    @dr.syntax
    def sample(self, mode: dr.ADMode, scene: mi.Scene, sampler: mi.Sampler, ray: mi.Ray3f,
               depth=0, δL=None, state_in=None, active=True, project: bool = False,
               si_shade: mi.SurfaceInteraction3f | None = None, **kwargs):
        """``RBIntegrator`` / ``PSIntegrator`` interface (Mitsuba's argument order): primal
        radiance (``mode == Primal``) or the replay that propagates ``δL`` (adjoint
        radiance) to the parameters; ``state_in`` is the primal radiance of the
        replayed path. ``depth``: depth of ``ray`` (paths stop at ``max_depth`` in
        all); ``si_shade``: the first interaction, given (``ray`` is then not
        traced); ``project``: return seed rays for Mitsuba's projection (one
        segment per path, reservoir-sampled) in place of the state."""
        primal = mode == dr.ADMode.Primal
        shapes = iso_shapes(scene)
        bsdf_ctx = mi.BSDFContext()
        max_depth, rr_depth = self.max_depth, self.rr_depth

        # ----------------- Loop state (plus the sampler's) -----------------
        ray = mi.Ray3f(dr.detach(ray))
        ray_prev = dr.zeros(mi.Ray3f)
        active = mi.Bool(active)
        depth = mi.UInt32(depth)
        depth_init = mi.UInt32(depth)
        L = mi.Spectrum(0.0 if primal else state_in)  # radiance so far (primal) / still to replay
        # Adjoint radiance: read by a backward replay, accumulated by a forward one (None
        # where unused: loop state that stays the same makes drjit trace the body twice).
        δL_in = mi.Spectrum(δL if δL is not None else 0.0)
        δL = mi.Spectrum(δL_in) if mode == dr.ADMode.Forward else None
        β = mi.Spectrum(1.0)  # path throughput
        η = mi.Float(1.0)
        prev_si = dr.zeros(mi.Interaction3f)
        prev_bsdf_pdf = mi.Float(1.0)
        prev_bsdf_delta = mi.Bool(True)
        shaded = si_shade is not None
        seed_count, ray_seed, active_seed = (mi.UInt32(0), dr.zeros(mi.Ray3f), mi.Bool(False)) if project \
            else (None, None, None)

        hit_prev = common.no_hit(shapes)  # the previous vertex's hit (none before the first)

        with common.loops_traced_once():
            # (what the loop only reads stays out of its state, as in Mitsuba's prb: drjit would
            # trace the body a second time to drop it; see common.loops_traced_once)
            while dr.hint(active, max_iterations=max_depth, label=f"{self.PLUGIN} ({mode.name})",
                          exclude=[bsdf_ctx, depth_init, scene, self, shapes, si_shade, δL_in]):
                active_next = mi.Bool(active)
                later = depth > depth_init

                # The vertex the ray leads to: one query in the loop, not one before it as
                # well, so that the traced kernel holds a single copy of each isosurface's
                # walk (the first ray: coherent, not traced when given shaded, through
                # hidden emitters).
                hit = common.intersect_preliminary(scene, shapes, ray, active & (later | ~mi.Bool(shaded)),
                                                   coherent=~later)
                if dr.hint(self.hide and not shaded, mode="scalar"):
                    ray, hit = common.skip_area_emitters(scene, shapes, ray, hit, active & ~later)

                # Interaction, attached to the scene parameters in the replay: the vertex
                # slides along its ray as surfaces move, and with the ray's origin (the
                # previous vertex, recomputed attached) as that one moves.
                with dr.resume_grad(when=not primal):
                    ray_att = mi.Ray3f(ray)
                    if dr.hint(not primal, mode="scalar"):
                        si_prev = common.interaction(scene, shapes, ray_prev, hit_prev, later, mi.RayFlags.Minimal)
                        ray_att.o = dr.select(later, dr.replace_grad(ray.o, si_prev.p), ray.o)
                    si = common.interaction(scene, shapes, ray_att, hit)
                if dr.hint(shaded, mode="scalar"):
                    si = dr.select(later, si, si_shade)
                bsdf = si.bsdf(ray)

                # Emission seen by the previous BSDF sample (or the camera).
                if dr.hint(self.hide, mode="scalar"):
                    active_next &= ~((depth == 0) & ~si.is_valid())
                ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
                em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_bsdf_delta)
                mis = common.mis_weight(prev_bsdf_pdf, dr.select(prev_bsdf_delta, 0.0, em_pdf))
                with dr.resume_grad(when=not primal):
                    Le = β * mis * ds.emitter.eval(si, active_next)

                # Emitter sampling, with our own shadow ray (Mitsuba's cannot see isosurfaces).
                active_next &= (depth + 1 < max_depth) & si.is_valid()
                active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False, active_em)
                active_em &= ds.pdf != 0.0
                active_em &= ~common.ray_test(scene, shapes, common.spawn_shadow_ray(si, ds), active_em)
                with dr.resume_grad(when=not primal):
                    if dr.hint(not primal, mode="scalar"):
                        ds, em_weight = self._attached_emitter_sample(scene, si, ds, em_weight, active_em)
                    wo = si.to_local(ds.d)
                    bsdf_val_em, bsdf_pdf_em = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
                    mis_em = dr.select(ds.delta, 1.0, common.mis_weight(ds.pdf, bsdf_pdf_em))
                    Lr_dir = dr.select(active_em, β * mis_em * bsdf_val_em * em_weight, 0.0)

                # Detached BSDF sampling.
                bsdf_sample, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(), sampler.next_2d(), active_next)
                L = (L + Le + Lr_dir) if primal else (L - Le - Lr_dir)
                ray_next = si.spawn_ray(si.to_world(bsdf_sample.wo))
                η *= bsdf_sample.eta
                β *= bsdf_weight
                prev_si = dr.detach(mi.Interaction3f(si), True)
                prev_bsdf_pdf = bsdf_sample.pdf
                prev_bsdf_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)

                if dr.hint(project, mode="scalar"):
                    # One segment of the path for Mitsuba's projection of silhouettes, chosen
                    # uniformly among the vertices (reservoir of one); which ray follows
                    # Mitsuba's ``project_seed``: the BSDF sample, the emitter sample, or either.
                    kind = getattr(self, "project_seed", "bsdf")
                    seed = mi.Ray3f(ray_next)
                    if dr.hint(kind != "bsdf", mode="scalar"):
                        to_em = si.spawn_ray_to(ds.p)
                        to_em.maxt = dr.largest(mi.Float)
                        usable = active_em & ((dr.dot(si.n, to_em.d) > 0) | mi.has_flag(bsdf.flags(), mi.BSDFFlags.Transmission))
                        if dr.hint(kind == "both", mode="scalar"):
                            usable &= sampler.next_1d(active_next) < 0.5
                        seed = dr.select(usable, to_em, seed)
                    candidate = active_next if kind != "emitter" else active_next & usable
                    seed_count[candidate] += 1
                    take = candidate & (sampler.next_1d(candidate) * mi.Float(seed_count) <= 1.0)
                    ray_seed[take] = seed
                    active_seed |= take

                # Stopping: zero throughput, Russian roulette.
                β_max = dr.max(β)
                active_next &= β_max != 0.0
                rr_prob = dr.minimum(β_max * dr.square(η), 0.95)
                rr_active = depth >= rr_depth
                β[rr_active] *= dr.rcp(rr_prob)
                active_next &= ~rr_active | (sampler.next_1d() < rr_prob)

                # Replay only: this vertex's differentiable contributions, propagated. The
                # sampled direction is fixed in world space (detached sampling): the radiance
                # L arriving along it changes here through the BSDF value in the moving frame.
                if dr.hint(not primal, mode="scalar"):
                    with dr.resume_grad():
                        bsdf_val = bsdf.eval(bsdf_ctx, si, si.to_local(ray_next.d), active_next)
                        Lo = Le + Lr_dir + L * dr.relative_grad(bsdf_val)
                        if dr.hint(mode == dr.ADMode.Backward, mode="scalar"):
                            dr.backward_from(δL_in * Lo)
                        else:
                            δL += dr.forward_to(Lo)

                depth[si.is_valid()] += 1
                active = active_next
                ray_prev, hit_prev = ray, hit
                ray = ray_next

        return (L if primal else δL_in if δL is None else δL), depth != 0, [], ([dr.detach(ray_seed), active_seed] if project else L)

    @staticmethod
    def _attached_emitter_sample(scene, si, ds, em_weight, active):
        """The emitter sample re-evaluated with derivatives (emitter parameters, and a
        moving shading point's direction and solid-angle measure)."""
        flags = ds.emitter.flags()
        on_surface = mi.has_flag(flags, mi.EmitterFlags.Surface)
        infinite = mi.has_flag(flags, mi.EmitterFlags.Infinite)
        textured = active & on_surface & mi.has_flag(flags, mi.EmitterFlags.SpatiallyVarying)
        # Area emitters are Mitsuba shapes: Mitsuba's ray tracer finds the sampled point again,
        # attached (visibility was tested already; start next to it).
        ray_em = si.spawn_ray_to(ds.p)
        ray_em.o = dr.fma(ray_em.d, ray_em.maxt, ray_em.o)
        ray_em.maxt = dr.largest(mi.Float)
        si_em = scene.ray_intersect(ray_em, textured)
        ds_diff = dr.select(textured, mi.DirectionSample3f(scene, si_em, si), dr.zeros(mi.DirectionSample3f))
        ds_diff.d = dr.select(textured, ds_diff.d, dr.normalize(ds.p - si.p))
        ds_diff.d = dr.select(infinite, ds.d, ds_diff.d)
        ds = dr.replace_grad(ds, ds_diff)
        J = solid_angle_to_area_jacobian(si.p, dr.detach(ds.p), dr.detach(ds.n), active & on_surface)
        value = scene.eval_emitter_direction(si, ds, active)
        em_weight = dr.replace_grad(em_weight, value * dr.select(ds.pdf != 0.0, dr.rcp(dr.detach(ds.pdf)), 0.0))
        return ds, em_weight * dr.relative_grad(J)


@path_replay
class IsoPRBIntegrator(RBIntegrator):
    r"""
    .. _integrator-iso_prb:

    Isosurface path replay backpropagation (:monosp:`iso_prb`)
    ---------------------------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path depth (-1: :math:`\infty`); 1 renders only directly
         visible emitters, 2 adds direct illumination. (Default: 6, as ``prb``)

     * - rr_depth
       - |int|
       - Path depth at which Russian roulette starts (>= 1). (Default: 5)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. (Default: |false|)

    Mitsuba's ``prb`` (path replay backpropagation with emitter sampling, MIS
    and Russian roulette; detached BSDF sampling) for scenes with
    ``trilinear`` / ``tetrahedral`` isosurfaces. Its primal image is the one
    ``iso_path`` renders (same estimator; ``max_depth`` defaults to 6).

    With ``mi.render(scene, params, ...)`` it differentiates the image in
    forward mode (``dr.forward``) and backward mode (``dr.backward``) with
    respect to BSDF and emitter parameters, and to the isosurfaces' ``iso``,
    ``data`` (``values``) and ``to_world``: each hit on an isosurface is
    attached to those parameters by implicit differentiation of the field at
    the hit (the point slides along the ray as the surface moves; the normal
    turns with the gradient of the interpolant). Like ``prb``, it has no
    visibility (silhouette) terms: for derivatives that move silhouettes use
    ``iso_prb_projective``.

    Participating media are not supported.

    .. tabs::

        .. code-tab:: python

            'type': 'iso_prb',
            'max_depth': 3
    """

    PLUGIN = "iso_prb"

    def __init__(self, props: mi.Properties):
        init_path_replay(self, props, super().__init__)
