"""The ``iso_direct`` integrator: Mitsuba's direct illumination, seeing trilinear isosurfaces."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from . import common, wavefront
from ..base import iso_shapes


class IsoDirectIntegrator(mi.SamplingIntegrator):
    r"""
    .. _integrator-iso_direct:

    Isosurface direct illumination (:monosp:`iso_direct`)
    -----------------------------------------------------

    .. pluginparameters::

     * - shading_samples
       - |int|
       - Shorthand that sets both ``emitter_samples`` and ``bsdf_samples``;
         cannot be combined with them. (Default: 1)

     * - emitter_samples
       - |int|
       - Emitter samples per camera-ray hit. (Default: ``shading_samples``)

     * - bsdf_samples
       - |int|
       - BSDF samples per camera-ray hit. (Default: ``shading_samples``)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters: camera rays pass through area
         emitters, and no emitter (environment included) is seen directly.
         (Default: |false|)

    Direct illumination as in Mitsuba's ``direct`` plugin: at the first
    surface seen by a camera ray, ``emitter_samples`` emitter samples and
    ``bsdf_samples`` BSDF samples are combined by multiple importance
    sampling (power heuristic, accounting for the sample counts). Camera,
    shadow and BSDF rays also hit the isosurfaces of the scene's
    ``trilinear`` shapes (nearest hit wins). Light arriving through ideal
    specular (delta) surfaces is only found by BSDF sampling, as in
    ``direct``; indirect light is ignored. Samples of delta lights (point,
    spot, directional) are averaged over ``emitter_samples`` like all other
    emitter samples (Mitsuba 3.9's ``direct`` sums them instead, so its
    point lights get brighter with more emitter samples).

    .. tabs::

        .. code-tab:: python

            'type': 'iso_direct',
            'emitter_samples': 4,
            'bsdf_samples': 1
    """

    PLUGIN = "iso_direct"  # plugin name; also how the scene loader recognises the package's integrators

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        common.check_variant(self.PLUGIN)
        read = common.PropertyReader(self.PLUGIN, props)
        if read.has("shading_samples") and (read.has("emitter_samples") or read.has("bsdf_samples")):
            raise ValueError(
                "iso_direct: 'shading_samples' cannot be combined with "
                "'emitter_samples' or 'bsdf_samples'"
            )
        shading = read.int("shading_samples", 1, minimum=0)
        self.emitter_samples = read.int("emitter_samples", shading, minimum=0)
        self.bsdf_samples = read.int("bsdf_samples", shading, minimum=0)
        self.hide_emitters = read.bool("hide_emitters", False)
        read.finish()
        total = self.emitter_samples + self.bsdf_samples
        if total == 0:
            raise ValueError("iso_direct: needs at least one emitter or BSDF sample (both are 0)")
        # Fractions of the sample budget (MIS) and per-sample weights.
        self.frac_em = self.emitter_samples / total
        self.frac_bsdf = self.bsdf_samples / total
        self.weight_em = 1.0 / max(self.emitter_samples, 1)
        self.weight_bsdf = 1.0 / max(self.bsdf_samples, 1)

    render = wavefront.render  # the same bytes run after run (see wavefront)

    def aov_names(self) -> list[str]:
        return []

    def to_string(self) -> str:
        return (
            f"IsoDirectIntegrator[emitter_samples={self.emitter_samples}, "
            f"bsdf_samples={self.bsdf_samples}, hide_emitters={self.hide_emitters}]"
        )

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        shapes = iso_shapes(scene)
        bsdf_ctx = mi.BSDFContext()
        frac_em, frac_bsdf = self.frac_em, self.frac_bsdf
        weight_em, weight_bsdf = self.weight_em, self.weight_bsdf
        n_em, n_bsdf = self.emitter_samples, self.bsdf_samples
        active = mi.Bool(active)
        result = mi.Spectrum(0.0)

        # ------------------- Camera ray and visible emitters -------------------
        hit = common.intersect_preliminary(scene, shapes, ray, active, coherent=True)
        if dr.hint(self.hide_emitters, mode="scalar"):
            ray, hit = common.skip_area_emitters(scene, shapes, ray, hit, active)
        si = common.interaction(scene, shapes, ray, hit, active)
        if dr.hint(not self.hide_emitters, mode="scalar"):
            result += si.emitter(scene, active).eval(si, active)

        valid_ray = active & si.is_valid()
        active &= si.is_valid()
        bsdf = si.bsdf(ray)

        # --------------------------- Emitter sampling ---------------------------
        sample_emitter = active & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        i = mi.UInt32(0)
        with common.loops_traced_once():
            while dr.hint(sample_emitter & (i < n_em), label="iso_direct_emitter",
                          exclude=[bsdf, bsdf_ctx, frac_bsdf, frac_em, sample_emitter, scene, shapes, si, weight_em]):
                ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False, sample_emitter)
                active_e = sample_emitter & (ds.pdf != 0.0)
                active_e &= ~common.ray_test(scene, shapes, common.spawn_shadow_ray(si, ds), active_e)
                wo = si.to_local(ds.d)
                bsdf_val, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, wo, active_e)
                # Delta lights cannot be BSDF-sampled: full weight, averaged over samples.
                mis = weight_em * dr.select(
                    ds.delta, 1.0, common.mis_weight(ds.pdf * frac_em, bsdf_pdf * frac_bsdf)
                )
                result[active_e] += mis * bsdf_val * em_weight
                i += 1

        # ---------------------------- BSDF sampling -----------------------------
        j = mi.UInt32(0)
        with common.loops_traced_once():
            while dr.hint(active & (j < n_bsdf), label="iso_direct_bsdf",
                          exclude=[active, bsdf, bsdf_ctx, frac_bsdf, frac_em, scene, shapes, si, weight_bsdf]):
                bs, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(), sampler.next_2d(), active)
                active_b = active & dr.any(bsdf_weight != 0.0)
                si_b = common.intersect(scene, shapes, si.spawn_ray(si.to_world(bs.wo)), active_b)[0]
                emitter = si_b.emitter(scene, active_b)
                active_b &= emitter != None  # noqa: E711
                emitted = emitter.eval(si_b, active_b)
                ds = mi.DirectionSample3f(scene, si_b, si)
                delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                em_pdf = dr.select(delta, 0.0, scene.pdf_emitter_direction(si, ds, active_b & ~delta))
                mis = common.mis_weight(bs.pdf * frac_bsdf, em_pdf * frac_em) * weight_bsdf
                result[active_b] += bsdf_weight * emitted * mis
                j += 1

        return result, valid_ray, []
