"""The ``iso_aov`` integrator: arbitrary output variables, seeing trilinear isosurfaces."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from . import common, wavefront
from ..base import iso_shapes
from .aovs import AOV_TYPES, parse_aovs


def _to_rgb(spec, ray, active):
    """Spectrum -> linear sRGB triple (what a film shows), for AOV channels."""
    spec = mi.unpolarized_spectrum(spec)
    if mi.is_monochromatic:
        return mi.Color3f(spec[0])
    if mi.is_rgb:
        return mi.Color3f(spec)
    # Spectral: wavelengths were drawn with sample_rgb_spectrum by the sensor.
    pdf = mi.pdf_rgb_spectrum(ray.wavelengths)
    spec = spec * dr.select(pdf != 0.0, dr.rcp(pdf), 0.0)
    return mi.spectrum_to_srgb(spec, ray.wavelengths, active)


class IsoAOVIntegrator(mi.SamplingIntegrator):
    r"""
    .. _integrator-iso_aov:

    Isosurface arbitrary output variables (:monosp:`iso_aov`)
    ---------------------------------------------------------

    .. pluginparameters::

     * - aovs
       - |string|
       - Comma-separated ``<name>:<type>`` pairs (or a bare ``<type>``, named
         after itself) naming the AOVs to output, e.g.
         ``"dd:depth,nn:sh_normal"`` or ``"depth,normal"`` (see
         :func:`~mitsuba_trilinear.plugins.integrators.aovs.parse_aovs`). (Default: none)

     * - (Nested plugin)
       - :paramtype:`integrator`
       - Integrators sampled alongside the AOVs (e.g. ``iso_path``). The
         first one provides the image's color channels (and its own AOVs
         follow as ``<name>.<aov>``); every further one adds channels
         ``<name>.R``, ``.G``, ``.B``, ``.A`` and its AOVs.

    Outputs properties of the surface seen by each camera ray, as Mitsuba's
    ``aov`` plugin does, with the isosurfaces of ``trilinear`` shapes
    included (nearest hit wins). Channels follow Mitsuba's naming
    (``<name>.T`` for depth, ``.X/.Y/.Z`` for vectors, ``.U/.V``, ``.I``,
    ``.R/.G/.B``). Types:

    - ``albedo``: diffuse reflectance of the BSDF (approximate for some BSDFs)
    - ``depth``: ray distance to the hit (0 on a miss)
    - ``position``: world-space hit position
    - ``uv``: texture coordinates (0 on isosurfaces)
    - ``geo_normal``, ``sh_normal``: geometric / shading normal (the shading
      frame of the interaction; BSDF-side normal perturbation such as
      ``normalmap`` is not applied); ``normal`` stands for ``sh_normal``
    - ``dp_du``, ``dp_dv``: position partials w.r.t. UV (on isosurfaces,
      which have no UV parameterization: the shading frame's unit tangents)
    - ``duv_dx``, ``duv_dy``: UV partials w.r.t. screen space
    - ``prim_index``: primitive index; on isosurfaces the flat cell index
    - ``shape_index``: shape identifier
    - ``cell``: flat index of the hit cell on isosurface hits, -1 elsewhere
      (so it tells isosurface pixels apart); a float32 channel, so exact for
      grids of up to 2^24 cells (``Isosurface.intersect`` gives every index)

    All values are 0 where the camera ray misses everything (``cell``: -1).
    As with any AOV, integer-valued channels are only meaningful with full
    pixel coverage and a ``box`` reconstruction filter.

    The rendered image holds the color channels of the first nested
    integrator (if any) followed by the channels listed above; without a
    nested integrator it holds only the AOV channels, as with ``aov``.
    Nested integrators are called inline for each camera ray (they share the
    sampler). Mitsuba's C++ integrators can be nested too, but do not see
    isosurfaces.

    .. tabs::

        .. code-tab:: python

            'type': 'iso_aov',
            'aovs': 'dd:depth,nn:sh_normal,cc:cell',
            'image': {'type': 'iso_path'}
    """

    PLUGIN = "iso_aov"  # plugin name; also how the scene loader recognises the package's integrators

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        common.check_variant(self.PLUGIN)
        read = common.PropertyReader(self.PLUGIN, props)
        self.aovs = parse_aovs(read.string("aovs", ""), "iso_aov parameter 'aovs'")
        self.integrators: list[tuple[str, mi.SamplingIntegrator]] = []
        for name, obj in props.objects():
            if not isinstance(obj, mi.SamplingIntegrator):
                raise ValueError(
                    f"iso_aov: nested object {name!r} must be a sampling integrator, "
                    f"got {type(obj).__name__}"
                )
            props.mark_queried(name)
            self.integrators.append((name, obj))
        read.finish()
        if not self.aovs and not self.integrators:
            raise ValueError("iso_aov: nothing to output: give 'aovs' and/or a nested integrator")

        names: list[str] = []
        for index, (name, integrator) in enumerate(self.integrators):
            if index > 0:
                names += [f"{name}.{c}" for c in "RGBA"]
            names += [f"{name}.{aov}" for aov in integrator.aov_names()]
        for name, kind in self.aovs:
            names += [f"{name}.{c}" for c in AOV_TYPES[kind]]
        self._names = names

    def aov_names(self) -> list[str]:
        return list(self._names)

    def to_string(self) -> str:
        nested = ", ".join(f"{name}={integ}" for name, integ in self.integrators)
        return f"IsoAOVIntegrator[aovs={self._names}, integrators=[{nested}]]"

    render = wavefront.render  # the same bytes run after run (see wavefront)

    def developed(self, image: mi.TensorXf) -> mi.TensorXf:
        """The developed film as :func:`wavefront.render` returns it."""
        if self.integrators:
            return image
        # Without nested integrators the color channels carry nothing: like
        # Mitsuba's ``aov``, return only the AOV channels.
        return image[:, :, image.shape[2] - len(self._names) :]

    def sample(self, scene, sampler, ray, medium=None, active=True):
        active = mi.Bool(active)
        color, color_valid = mi.Spectrum(0.0), mi.Bool(False)
        channels: list = []

        # Nested integrators first: color of the first, then RGBA of the others.
        for index, (_, integrator) in enumerate(self.integrators):
            spec, valid, nested_aovs = integrator.sample(scene, sampler, ray, medium, active)
            if index == 0:
                color, color_valid = spec, valid
            else:
                rgb = _to_rgb(spec, ray, active)
                channels += [rgb.x, rgb.y, rgb.z, dr.select(valid, 1.0, 0.0)]
            channels += list(nested_aovs)

        if self.aovs:
            channels += self._surface_aovs(scene, ray, active)
        return color, color_valid, channels

    def _surface_aovs(self, scene, ray, active) -> list:
        shapes = iso_shapes(scene)
        si, on_iso = common.intersect(scene, shapes, mi.Ray3f(ray), active, coherent=True)
        valid = active & si.is_valid()
        si[~valid] = dr.zeros(mi.SurfaceInteraction3f)

        out: list = []
        for _, kind in self.aovs:
            if kind == "albedo":
                bsdf = si.bsdf(ray)
                rgb = dr.select(valid, _to_rgb(bsdf.eval_diffuse_reflectance(si, valid), ray, valid), 0.0)
                out += [rgb.x, rgb.y, rgb.z]
            elif kind == "depth":
                out.append(dr.select(valid, si.t, 0.0))
            elif kind == "position":
                out += [si.p.x, si.p.y, si.p.z]
            elif kind == "uv":
                out += [si.uv.x, si.uv.y]
            elif kind == "geo_normal":
                out += [si.n.x, si.n.y, si.n.z]
            elif kind == "sh_normal":
                n = si.sh_frame.n
                out += [n.x, n.y, n.z]
            elif kind in ("dp_du", "dp_dv"):
                v = getattr(si, kind)
                out += [v.x, v.y, v.z]
            elif kind in ("duv_dx", "duv_dy"):
                si.compute_uv_partials(ray)
                v = getattr(si, kind)
                out += [v.x, v.y]
            elif kind == "prim_index":
                out.append(mi.Float(si.prim_index))
            elif kind == "shape_index":
                out.append(mi.Float(dr.reinterpret_array(mi.UInt32, si.shape)))
            elif kind == "cell":
                out.append(dr.select(on_iso & valid, mi.Float(si.prim_index), -1.0))
            else:  # pragma: no cover - parse_aovs rejects unknown types
                raise AssertionError(kind)
        return out
