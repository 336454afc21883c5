"""The ``iso_volpath`` integrator: Mitsuba's volumetric path tracer, seeing isosurfaces."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from . import common
from ..base import iso_shapes


def _channel_value(spec: mi.Spectrum, channel: mi.UInt32) -> mi.Float:
    """Component ``channel`` of ``spec`` (the colour channel that drives distance sampling)."""
    if mi.is_rgb:
        return dr.select(channel == 0, spec[0], dr.select(channel == 1, spec[1], spec[2]))
    return spec[0]


def _as_interaction(it) -> mi.Interaction3f:
    """The plain :class:`mi.Interaction3f` part of a surface or medium interaction
    (a medium interaction has a zero normal, so rays leave it without offset)."""
    out = dr.zeros(mi.Interaction3f)
    out.t, out.time, out.wavelengths, out.p, out.n = it.t, it.time, it.wavelengths, it.p, it.n
    return out


class IsoVolpathIntegrator(common.PathIntegrator):
    r"""
    .. _integrator-iso_volpath:

    Isosurface volumetric path tracer (:monosp:`iso_volpath`)
    ---------------------------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path depth in the output image (-1: :math:`\infty`). Surface
         and medium scattering events count; crossing a ``null`` BSDF
         (a pure medium boundary) does not. (Default: -1)

     * - rr_depth
       - |int|
       - Path depth at which Russian roulette path termination starts
         (must be >= 1). (Default: 5)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters: camera rays pass through area
         emitters and environment emitters are not shown. (Default: |false|)

    A volumetric path tracer with the behaviour of Mitsuba's ``volpath``
    whose rays also hit the isosurfaces of the scene's ``trilinear`` and
    ``tetrahedral`` shapes. Isosurfaces, like Mitsuba's own shapes, bound
    media through nested ``interior`` / ``exterior`` medium references (the
    isosurface normal points out of the inside; see the shapes' ``inside``),
    and the sensor's ``medium`` is the medium camera rays start in.

    As in ``volpath``: free-flight distances come from the medium's
    ``sample_interaction`` (delta tracking against the majorant, so
    ``homogeneous`` and ``heterogeneous`` media such as a ``gridvolume``
    density both work); in RGB variants one colour channel, chosen per path,
    drives distance sampling and media with chromatic extinction are
    weighted by transmittance over that channel's sampling density (the
    single-channel estimator of ``volpath``); emitter samples are weighted
    by transmittance estimated by tracking through media and through
    ``null``-BSDF boundaries (Mitsuba shapes and isosurfaces alike), and
    combined with BSDF and phase-function sampling by multiple importance
    sampling (power heuristic); Russian roulette on the throughput (times
    the squared relative index of refraction) beyond ``rr_depth``.

    Differs from ``volpath`` only in its ray queries (each goes to Mitsuba's
    ray tracer and to every isosurface shape; the nearest hit wins; one
    query per path step serves medium and surface vertices alike) and in
    the order in which it draws random numbers (images are equal in
    expectation, not sample by sample). Polarized variants are refused.

    A ``gridvolume`` reads this package's volumes (``filename`` in one of its
    formats, or ``data`` as a numpy array or ``Volume`` from Python), placed
    as a ``trilinear`` shape with the same ``placement`` and ``to_world``
    places them, so that a scan can be the density of the medium its own
    isosurface bounds (see :mod:`mitsuba_trilinear.scene.gridvolumes`).

    .. tabs::

        .. code-tab:: python

            'type': 'iso_volpath',
            'max_depth': 16
    """

    PLUGIN = "iso_volpath"

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        if dr.hint(self.max_depth == 0, mode="scalar"):
            return mi.Spectrum(0.0), mi.Bool(False), []

        shapes = iso_shapes(scene)
        bsdf_ctx = mi.BSDFContext()
        phase_ctx = mi.PhaseFunctionContext(sampler)
        max_depth = self.max_depth
        rr_depth = self.rr_depth
        hide_emitters = self.hide_emitters

        # One colour channel per path drives distance sampling (as volpath).
        channel = mi.UInt32(0)
        if dr.hint(mi.is_rgb, mode="scalar"):
            channel = mi.UInt32(dr.minimum(sampler.next_1d(active) * 3, 2))

        # ----------------- Loop state (plus the sampler's) -----------------
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        medium = dr.zeros(mi.MediumPtr) if medium is None else mi.MediumPtr(medium)  # the sensor's medium
        throughput = mi.Spectrum(1.0)
        result = mi.Spectrum(0.0)
        eta = mi.Float(1.0)
        depth = mi.UInt32(0)
        valid_ray = mi.Bool((not hide_emitters) and scene.environment() is not None)
        # Emission reached through delta lobes only (or straight from the camera) is not MIS-weighted.
        specular_chain = mi.Bool(active & (not hide_emitters))
        si = dr.zeros(mi.SurfaceInteraction3f)  # next surface along the ray (kept across null collisions)
        needs_intersection = mi.Bool(True)
        last_scatter_event = dr.zeros(mi.Interaction3f)
        last_scatter_pdf = mi.Float(1.0)

        with common.loops_traced_once():
            while dr.hint(active, label="iso_volpath", exclude=[bsdf_ctx, channel, phase_ctx, scene, self, shapes]):
                # Russian roulette and the depth limit.
                active &= dr.any(throughput != 0.0)
                q = dr.minimum(dr.max(throughput) * dr.square(eta), 0.95)
                perform_rr = depth > rr_depth
                active &= (sampler.next_1d(active) < q) | ~perform_rr
                throughput[perform_rr] *= dr.rcp(q)
                active &= depth < max_depth

                act_medium = active & (medium != None)  # noqa: E711
                act_surface = active & ~act_medium
                is_spectral = act_medium & medium.has_spectral_extinction()
                not_spectral = act_medium & ~is_spectral

                # Free-flight sample in the current medium; a homogeneous medium's collision
                # bounds the surface query (nothing beyond it can matter).
                mei = medium.sample_interaction(ray, sampler.next_1d(act_medium), channel, act_medium)
                ray.maxt[act_medium & medium.is_homogeneous() & mei.is_valid()] = mei.t

                # One surface query per step, for medium and surface lanes alike.
                intersect = active & needs_intersection
                hit = common.intersect_preliminary(scene, shapes, ray, intersect)
                if dr.hint(hide_emitters, mode="scalar"):
                    first = intersect & act_surface & (depth == 0)
                    ray, hit = common.skip_area_emitters(scene, shapes, ray, hit, first)
                si = dr.select(intersect, common.interaction(scene, shapes, ray, hit, intersect), si)
                needs_intersection &= ~intersect

                # Medium: the surface first, or a real / null collision.
                mei.t[act_medium & (si.t < mei.t)] = dr.inf
                tr, free_flight_pdf = medium.transmittance_eval_pdf(mei, si, is_spectral)
                tr_pdf = _channel_value(free_flight_pdf, channel)
                throughput[is_spectral] *= dr.select(tr_pdf > 0.0, tr / tr_pdf, 0.0)
                escaped_medium = act_medium & ~mei.is_valid()
                act_medium &= mei.is_valid()
                null_prob = dr.mean(mei.sigma_n / mei.combined_extinction)
                act_null = act_medium & (sampler.next_1d(act_medium) < null_prob)
                act_scatter = act_medium & ~act_null
                throughput[is_spectral & act_null] *= mei.sigma_n / null_prob
                depth[act_scatter] += 1
                last_scatter_event[act_scatter] = _as_interaction(mei)
                active &= depth < max_depth
                act_scatter &= active
                ray.o[act_null] = mei.p
                si.t[act_null] = si.t - mei.t  # the cached surface hit, from the new origin
                throughput[is_spectral & act_scatter] *= mei.sigma_s / dr.mean(mei.sigma_t / mei.combined_extinction)
                throughput[not_spectral & act_scatter] *= mei.sigma_s / mei.sigma_t
                phase = mei.medium.phase_function()
                phase[~act_scatter] = dr.zeros(mi.PhaseFunctionPtr)
                sample_emitters = mei.medium.use_emitter_sampling()
                valid_ray |= act_scatter
                specular_chain &= ~act_scatter
                specular_chain |= act_scatter & ~sample_emitters

                # Surface: emission seen by the previous scattering event (or the camera).
                act_surface |= escaped_medium
                count_direct = (act_surface & (depth == 0)) | specular_chain
                emitter = si.emitter(scene)
                active_e = act_surface & (emitter != None) & ~((depth == 0) & hide_emitters)  # noqa: E711
                ds = mi.DirectionSample3f(scene, si, last_scatter_event)
                em_pdf = scene.pdf_emitter_direction(last_scatter_event, ds, active_e & ~count_direct)
                emitted = emitter.eval(si, active_e)
                mis = dr.select(count_direct, 1.0, common.mis_weight(last_scatter_pdf, em_pdf))
                result[active_e] += throughput * emitted * mis
                act_surface &= si.is_valid()
                bsdf = si.bsdf(ray)

                # Emitter sampling (one sample, at a surface or a medium vertex), with
                # transmittance through media and null boundaries.
                active_e_surface = (act_surface & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                                    & (depth + 1 < max_depth))
                active_e_medium = act_scatter & sample_emitters
                active_e = active_e_surface | active_e_medium
                ref = dr.select(act_scatter, _as_interaction(mei), _as_interaction(si))
                emitted, ds = self._sample_emitter(scene, shapes, sampler, ref, si, active_e_surface, medium, channel,
                                                   active_e)
                bsdf_val, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, si.to_local(ds.d), active_e_surface)
                phase_val, phase_pdf = phase.eval_pdf(phase_ctx, mei, ds.d, active_e_medium)
                nee_val = dr.select(active_e_surface, bsdf_val, phase_val)
                nee_pdf = dr.select(ds.delta, 0.0, dr.select(active_e_surface, bsdf_pdf, phase_pdf))
                result[active_e] += throughput * nee_val * emitted * common.mis_weight(ds.pdf, nee_pdf)

                # Medium scattering: sample the phase function.
                wo, phase_weight, phase_pdf = phase.sample(
                    phase_ctx, mei, sampler.next_1d(act_scatter), sampler.next_2d(act_scatter), act_scatter
                )
                act_scatter &= phase_pdf > 0.0
                ray[act_scatter] = mei.spawn_ray(wo)
                needs_intersection |= act_scatter
                last_scatter_pdf[act_scatter] = phase_pdf
                throughput[act_scatter] *= phase_weight

                # Surface scattering: sample the BSDF; null lobes (medium boundaries) count no bounce.
                bs, bsdf_weight = bsdf.sample(
                    bsdf_ctx, si, sampler.next_1d(act_surface), sampler.next_2d(act_surface), act_surface
                )
                throughput[act_surface] *= bsdf_weight
                eta[act_surface] *= bs.eta
                ray[act_surface] = si.spawn_ray(si.to_world(bs.wo))
                needs_intersection |= act_surface
                non_null = act_surface & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
                depth[non_null] += 1
                last_scatter_event[non_null] = _as_interaction(si)
                last_scatter_pdf[non_null] = bs.pdf
                valid_ray |= non_null
                specular_chain |= non_null & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                specular_chain &= ~(act_surface & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Smooth))
                medium[act_surface & si.is_medium_transition()] = si.target_medium(ray.d)
                active &= act_surface | act_medium

        return result, valid_ray, []

    def _sample_emitter(self, scene, shapes, sampler, ref, si, on_surface, medium, channel, active):
        """An emitter sample seen from ``ref`` (a surface vertex ``si`` where ``on_surface``,
        else a medium vertex in ``medium``): ``(emitted * transmittance / pdf, ds)``."""
        active = mi.Bool(active)
        ds, emitter_val = scene.sample_emitter_direction(ref, sampler.next_2d(active), False, active)
        emitter_val[ds.pdf == 0.0] = 0.0
        active &= ds.pdf != 0.0
        ray = ref.spawn_ray_to(ds.p)
        # Leaving a surface that bounds media: the side the emitter lies on.
        medium = mi.MediumPtr(medium)
        medium[on_surface & si.is_medium_transition()] = si.target_medium(ray.d)
        transmittance = self._transmittance(scene, shapes, sampler, ray, ds.dist, medium, channel, active)
        return transmittance * emitter_val, ds

    @dr.syntax
    def _transmittance(self, scene, shapes, sampler, ray, dist, medium, channel, active):
        """Transmittance along the shadow ``ray`` (up to ``ray.maxt``) starting in ``medium``,
        estimated by tracking through media (null collisions) and null-BSDF surfaces;
        zero where any other surface blocks it. ``dist``: the emitter's distance."""
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        medium = mi.MediumPtr(medium)
        max_dist = mi.Float(ray.maxt)
        total_dist = mi.Float(0.0)
        transmittance = mi.Spectrum(1.0)
        si = dr.zeros(mi.SurfaceInteraction3f)
        needs_intersection = mi.Bool(True)

        with common.loops_traced_once():
            while dr.hint(active, label="iso_volpath_shadow", exclude=[channel, dist, max_dist, scene, shapes]):
                remaining = max_dist - total_dist
                ray.maxt = remaining
                active &= remaining > 0.0
                act_medium = active & (medium != None)  # noqa: E711
                act_surface = active & ~act_medium

                mei = medium.sample_interaction(ray, sampler.next_1d(act_medium), channel, act_medium)
                ray.maxt[act_medium & medium.is_homogeneous() & mei.is_valid()] = dr.minimum(mei.t, remaining)
                intersect = active & needs_intersection
                si = dr.select(intersect, common.intersect(scene, shapes, ray, intersect)[0], si)
                needs_intersection &= ~intersect

                mei.t[act_medium & (si.t < mei.t)] = dr.inf
                is_spectral = act_medium & medium.has_spectral_extinction()
                not_spectral = act_medium & ~is_spectral
                t = dr.minimum(remaining, dr.minimum(mei.t, si.t)) - mei.mint
                tr = dr.exp(-t * mei.combined_extinction)
                free_flight_pdf = dr.select((si.t < mei.t) | (mei.t > remaining), tr, tr * mei.combined_extinction)
                tr_pdf = _channel_value(free_flight_pdf, channel)
                transmittance[is_spectral] *= dr.select(tr_pdf > 0.0, tr / tr_pdf, 0.0)
                # A collision beyond the emitter: the emitter is reached.
                total_dist[act_medium & (mei.t > remaining) & mei.is_valid()] = dist
                mei.t[act_medium & (mei.t > remaining)] = dr.inf
                escaped_medium = act_medium & ~mei.is_valid()
                act_medium &= mei.is_valid()
                is_spectral &= act_medium
                not_spectral &= act_medium
                total_dist[act_medium] += mei.t
                ray.o[act_medium] = mei.p
                si.t[act_medium] = si.t - mei.t
                transmittance[is_spectral] *= mei.sigma_n
                transmittance[not_spectral] *= mei.sigma_n / mei.combined_extinction

                # A surface: null BSDFs let light through, others block it.
                act_surface |= escaped_medium
                total_dist[act_surface] += si.t
                act_surface &= si.is_valid() & ~act_medium
                bsdf = si.bsdf(ray)
                transmittance[act_surface] *= bsdf.eval_null_transmission(si, act_surface)
                ray[act_surface] = si.spawn_ray(ray.d)
                needs_intersection |= act_surface
                active &= (act_medium | act_surface) & dr.any(transmittance != 0.0)
                medium[act_surface & si.is_medium_transition()] = si.target_medium(ray.d)

        return transmittance
