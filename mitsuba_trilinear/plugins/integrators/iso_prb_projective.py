"""The ``iso_prb_projective`` integrator: ``iso_prb`` plus visibility (silhouette) derivatives."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
from mitsuba.ad.integrators.prb_projective import PathProjectiveIntegrator

from . import common, silhouettes
from .iso_prb import init_path_replay, path_replay
from ..base import iso_shapes


class _Detail(mi.ad.ProjectiveDetail):
    """Mitsuba's projective sampling of its own shapes' silhouettes, which an isosurface
    may hide from the sensor."""

    def eval_primary_silhouette_radiance_difference(self, scene, sampler, ss, sensor, active=True):
        with dr.suspend_grad():
            toward = mi.SilhouetteSample3f(ss)
            toward.d = -ss.d
            ray = toward.spawn_ray()
            ray.maxt = dr.norm(sensor.world_transform() @ mi.Point3f(0.0) - ray.o) * (1.0 - mi.math.ShadowEpsilon)
            hidden = mi.Bool(False)
            for shape in iso_shapes(scene):
                hidden |= shape.ray_test(ray, mi.Bool(active) & ~hidden)
        return super().eval_primary_silhouette_radiance_difference(scene, sampler, ss, sensor, mi.Bool(active) & ~hidden)


@path_replay
class IsoPRBProjectiveIntegrator(PathProjectiveIntegrator):
    r"""
    .. _integrator-iso_prb_projective:

    Isosurface projective path replay backpropagation (:monosp:`iso_prb_projective`)
    -------------------------------------------------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path depth (-1: :math:`\infty`). (Default: 6, as ``iso_prb``)

     * - rr_depth
       - |int|
       - Path depth at which Russian roulette starts (>= 1). (Default: 5)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. (Default: |false|)

     * - sppc
       - |int|
       - Samples per pixel of the interior (continuous) derivatives, the
         ``iso_prb`` replay. (Default: the ``spp`` of the render call, else the
         sampler's)

     * - sppp
       - |int|
       - Primary visibility: lattice passes of the isosurface silhouette
         sampling, and Mitsuba's samples per pixel for its own shapes'
         silhouettes. 0 turns primary visibility derivatives off. (Default: as
         ``sppc``)

     * - sppi
       - |int|
       - Samples per pixel of Mitsuba's indirect visibility derivatives (its own
         shapes only). (Default: as ``sppc``)

     * - guiding, guiding_proj, guiding_rounds, project_seed
       - |string|, |bool|, |int|, |string|
       - Mitsuba's guiding of the indirect silhouette samples of its own shapes
         and the seed rays it projects (see ``prb_projective``; defaults
         ``octree``, |true|, 1, ``both``). Seed rays come from this
         integrator's paths; their projection onto Mitsuba's shapes does not
         see isosurfaces (it shapes the guiding only, not the estimate).

    ``iso_prb`` (its primal image is ``iso_path``'s) plus the derivatives that
    moving silhouettes cause, for ``mi.render(scene, params, ...)`` in forward
    and backward mode, with respect to the isosurfaces' ``iso``, ``data``
    (``values``) and ``to_world``, and Mitsuba's own shape parameters:

    * **Isosurface silhouettes seen by the sensor** (``trilinear`` and
      ``tetrahedral``, cuts included): edge sampling in the image. Each pass
      traces camera rays on the pixel lattice shifted by a random offset,
      finds by bisection where each lattice edge crosses a silhouette, and
      adds the radiance difference across it times the silhouette's speed,
      which implicit differentiation of the field gives (see
      :mod:`mitsuba_trilinear.plugins.integrators.silhouettes`). The cost of a
      pass is about two camera rays per pixel plus 13 traces and two paths
      per crossing.
    * **Mitsuba's shapes**: Mitsuba's ``prb_projective`` terms (primary and
      indirect silhouettes), traced against the isosurfaces too.

    Not covered: silhouettes of isosurfaces seen indirectly (in shadows,
    reflections), the curves where an isosurface meets another surface, and
    silhouette features smaller than a pixel. Perspective and orthographic
    sensors only (no thin lens). Participating media are not supported.

    .. tabs::

        .. code-tab:: python

            'type': 'iso_prb_projective',
            'max_depth': 3,
            'sppp': 16
    """

    PLUGIN = "iso_prb_projective"

    def __init__(self, props: mi.Properties):
        init_path_replay(self, props, super().__init__, ("sppc", "sppp", "sppi", "guiding", "guiding_proj",
                                                          "guiding_rounds", "project_seed"))
        self.proj_detail = _Detail(self)

    def render_ad(self, scene: mi.Scene, sensor, seed, spp: int, mode: dr.ADMode) -> mi.TensorXf:
        """Mitsuba's visibility terms for its own shapes, plus the isosurfaces' primary silhouettes."""
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        image = super().render_ad(scene, sensor, seed, spp, mode)
        passes = self.override_spp(self.sppp, spp, sensor.sampler().sample_count())
        if passes > 0:
            boundary = silhouettes.silhouette_image(self, scene, sensor, seed, passes)
            if boundary is not None:
                image = image + boundary
        return image

    @dr.syntax
    def sample_importance(self, scene, sensor, ss, max_depth, sampler, wavelengths, active):
        """``PSIntegrator`` interface: importance reaching the silhouette sample ``ss`` from the
        sensor along a path from its sensor side, connected to the sensor at one of the
        vertices that can be (chosen uniformly, the weight multiplied by their number);
        traced with the package's queries. Returns the weight, the sensor position, the
        number of segments to the sensor (the boundary segment and the camera ray
        included) and the lanes that found a connection."""
        shapes = iso_shapes(scene)
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        toward = mi.SilhouetteSample3f(ss)
        toward.d = -ss.d
        si, _ = common.intersect(scene, shapes, toward.spawn_ray(wavelengths), active)
        active = mi.Bool(active) & si.is_valid()
        going = mi.Bool(active)
        throughput = mi.Spectrum(1.0)
        weight, uv = mi.Spectrum(0.0), mi.Point2f(0.0)
        depth, chosen_depth, count = mi.UInt32(0), mi.UInt32(0), mi.UInt32(0)
        while going:
            bsdf = si.bsdf()
            connect = going & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, importance = sensor.sample_direction(si, sampler.next_2d(connect), connect)
            connect &= (ds.pdf > 0) & (dr.max(importance) > 0)
            connect &= ~common.ray_test(scene, shapes, si.spawn_ray_to(ds.p), connect)
            count[connect] += 1
            take = connect & (sampler.next_1d(connect) * mi.Float(count) <= 1.0)
            value = throughput * importance * bsdf.eval(ctx, si, si.to_local(ds.d), take)
            weight[take] = value
            uv[take] = ds.uv
            chosen_depth[take] = depth

            depth += 1
            going &= depth + 1 < max_depth
            bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(going), sampler.next_2d(going), going)
            throughput[going] *= bsdf_weight
            si_next, _ = common.intersect(scene, shapes, si.spawn_ray(si.to_world(bs.wo)), going)
            si[going] = si_next
            going &= si.is_valid()
        return weight * mi.Float(count), uv, chosen_depth + 2, active & (count > 0)
