"""The ``iso_path`` integrator: Mitsuba's path tracer, seeing trilinear isosurfaces."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from . import common
from ..base import iso_shapes


class IsoPathIntegrator(common.PathIntegrator):
    r"""
    .. _integrator-iso_path:

    Isosurface path tracer (:monosp:`iso_path`)
    -------------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path depth in the output image (-1: :math:`\infty`). 1 renders
         only directly visible emitters, 2 adds direct illumination, and so
         on. (Default: -1)

     * - rr_depth
       - |int|
       - Path depth at which Russian roulette path termination starts
         (must be >= 1). (Default: 5)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters: camera rays pass through area
         emitters and environment emitters are not shown. (Default: |false|)

    A unidirectional path tracer with the behaviour of Mitsuba's ``path``
    plugin -- emitter sampling and BSDF sampling combined by multiple
    importance sampling (power heuristic), Russian roulette, delta BSDFs and
    delta lights -- whose rays also hit the isosurfaces of the scene's
    ``trilinear`` shapes. Mitsuba's built-in integrators cannot see those
    shapes; use this plugin (or ``iso_direct`` / ``iso_aov``) to render them.

    Every ray query (camera, bounce and shadow rays) goes to both Mitsuba's
    ray tracer and each trilinear shape, and the nearest hit wins. An
    isosurface is opaque and two-sided for ray tracing; its nested BSDF
    decides how light scatters (reflection or refraction alike).

    Participating media are not supported.

    .. tabs::

        .. code-tab:: python

            'type': 'iso_path',
            'max_depth': 8
    """

    PLUGIN = "iso_path"

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        if dr.hint(self.max_depth == 0, mode="scalar"):
            return mi.Spectrum(0.0), mi.Bool(False), []

        shapes = iso_shapes(scene)
        bsdf_ctx = mi.BSDFContext()
        max_depth = self.max_depth
        rr_depth = self.rr_depth

        # ----------------- Loop state (plus the sampler's) -----------------
        ray = mi.Ray3f(ray)  # ray leading to the current vertex
        active = mi.Bool(active)
        throughput = mi.Spectrum(1.0)
        result = mi.Spectrum(0.0)
        eta = mi.Float(1.0)
        depth = mi.UInt32(0)
        # The environment counts as a valid sample unless emitters are hidden.
        valid_ray = mi.Bool((not self.hide_emitters) and scene.environment() is not None)
        prev_si = dr.zeros(mi.Interaction3f)  # previous vertex
        prev_bsdf_pdf = mi.Float(1.0)  # its BSDF-sampling density
        prev_bsdf_delta = mi.Bool(True)  # was that sample a delta lobe?

        with common.loops_traced_once():
            while dr.hint(active, label="iso_path", exclude=[bsdf_ctx, scene, shapes]):
                # The vertex the ray leads to (camera rays: coherent, and through hidden
                # emitters). One query in the loop, not one before it as well: the traced
                # kernel holds a single copy of each isosurface's walk, and the
                # interaction is not loop state.
                hit = common.intersect_preliminary(scene, shapes, ray, active, coherent=depth == 0)
                if dr.hint(self.hide_emitters, mode="scalar"):
                    ray, hit = common.skip_area_emitters(scene, shapes, ray, hit, active & (depth == 0))
                si = common.interaction(scene, shapes, ray, hit, active)

                # Emission seen by the previous BSDF sample (or the camera):
                # MIS-weighted against emitter sampling at the previous vertex.
                ds = mi.DirectionSample3f(scene, si, prev_si)
                em_pdf = dr.select(
                    prev_bsdf_delta, 0.0, scene.pdf_emitter_direction(prev_si, ds, ~prev_bsdf_delta)
                )
                mis_bsdf = common.mis_weight(prev_bsdf_pdf, em_pdf)
                result = dr.fma(throughput, ds.emitter.eval(si, prev_bsdf_pdf > 0.0) * mis_bsdf, result)

                # Continue the path beyond this vertex?
                active_next = (depth + 1 < max_depth) & si.is_valid()
                bsdf = si.bsdf(ray)

                # Emitter sampling: next event estimation with our own shadow ray.
                active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False, active_em)
                active_em &= ds.pdf != 0.0
                active_em &= ~common.ray_test(scene, shapes, common.spawn_shadow_ray(si, ds), active_em)
                wo = si.to_local(ds.d)

                # BSDF: evaluate towards the emitter sample, sample the next direction.
                sample_1 = sampler.next_1d()
                sample_2 = sampler.next_2d()
                bsdf_val, bsdf_pdf, bsdf_sample, bsdf_weight = bsdf.eval_pdf_sample(
                    bsdf_ctx, si, wo, sample_1, sample_2, active
                )

                # Emitter-sampling contribution (delta lights get weight 1).
                mis_em = dr.select(ds.delta, 1.0, common.mis_weight(ds.pdf, bsdf_pdf))
                result[active_em] = dr.fma(throughput, bsdf_val * em_weight * mis_em, result)

                # Move to the BSDF-sampled direction.
                ray = si.spawn_ray(si.to_world(bsdf_sample.wo))
                throughput *= bsdf_weight
                eta *= bsdf_sample.eta
                valid_ray |= (
                    active & si.is_valid() & ~mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Null)
                )
                prev_si = mi.Interaction3f(si)
                prev_bsdf_pdf = bsdf_sample.pdf
                prev_bsdf_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)

                # Stopping: depth limit, zero throughput, Russian roulette.
                depth[si.is_valid()] += 1
                throughput_max = dr.max(throughput)
                rr_prob = dr.minimum(throughput_max * dr.square(eta), 0.95)
                rr_active = depth >= rr_depth
                rr_continue = sampler.next_1d() < rr_prob
                throughput[rr_active] *= dr.rcp(rr_prob)
                active = active_next & (~rr_active | rr_continue) & (throughput_max != 0.0)

        return dr.select(valid_ray, result, 0.0), valid_ray, []
