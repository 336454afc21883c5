"""Mitsuba adapter: the ``trilinear`` shape plugin.

Mitsuba 3.9 lets Python derive shapes only from ``mi.Mesh``, and its C++
integrators never call Python intersection code. This adapter is therefore a
mesh of 8 vertices at the grid box corners (so the volume counts in the
scene's bounding box) with one degenerate face (so Embree never hits it); the
isosurface itself is intersected by :mod:`mitsuba_trilinear.kernel` through
the methods below, which the package's integrators call. All isosurface logic
stays in :class:`~mitsuba_trilinear.isosurface.Isosurface`.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from . import kernel
from .isosurface import METHODS, NORMALS, Isosurface
from .volume import Volume, validate_iso

#: What :meth:`TrilinearShape.intersect_preliminary` returns.
PreliminaryHit = kernel.GridHit

_INSIDE = ("above", "below")


def _param_error(shape_id: str, message: str) -> ValueError:
    return ValueError(f"trilinear shape {shape_id!r}: {message}")


#: Loader options a scene may give with ``filename`` (see :mod:`mitsuba_trilinear.loaders`).
_LOADER_OPTIONS = {"key": str, "volume": int, "dims": str, "dtype": str, "byte_order": str, "header_bytes": int}


def _volume_from_props(props: mi.Properties, shape_id: str) -> Volume:
    has_file, has_data = "filename" in props, "data" in props
    if has_file == has_data:
        raise _param_error(shape_id, "give exactly one of 'filename' or 'data'")
    options = {name: kind(props[name]) for name, kind in _LOADER_OPTIONS.items() if name in props}
    if has_file:
        from .loaders import load

        if "dims" in options:  # "nx, ny, nz" or "nx ny nz"
            parts = options["dims"].replace(",", " ").split()
            if len(parts) != 3 or not all(p.isdigit() for p in parts):
                raise _param_error(shape_id, f"'dims' must be three integers 'nx, ny, nz', got {options['dims']!r}")
            options["dims"] = tuple(int(p) for p in parts)
        name = str(props["filename"])
        resolved = mi.file_resolver().resolve(name)
        return load(str(resolved), **options)
    if options:
        raise _param_error(shape_id, f"{', '.join(sorted(options))}: loader options need 'filename'")
    data = props["data"]
    if isinstance(data, Volume):
        return data
    array = np.array(data)
    if array.ndim == 4:  # Mitsuba grid convention [z, y, x, channels]
        if array.shape[3] != 1:
            raise _param_error(shape_id, f"'data' has {array.shape[3]} channels, expected 1 (a scalar volume)")
        array = array[..., 0]
    return Volume(array, source=f"trilinear shape {shape_id!r} parameter 'data'")


class TrilinearShape(mi.Mesh):
    """Trilinear isosurface (``trilinear``)
    -------------------------------------

    The surface where the trilinear interpolant of a scalar grid crosses an
    iso value, ray traced directly (no triangles). Render it with the
    package's integrators (``iso_path``, ``iso_direct``, ``iso_aov``).

    .. list-table::
       :widths: 20 80

       * - filename
         - |string| Volume file (``.npy``, ``.npz``, ``.raw``, ``.vol``,
           ``.nii``, ``.nii.gz``, ``.dcm``) or DICOM series folder, resolved
           like other scene files. Give this or ``data``.
       * - key, volume, dims, dtype, byte_order, header_bytes
         - |string|, |int| Loader options with ``filename``: the ``.npz``
           array, the 4-D NIfTI volume, and for raw files ``dims`` ("nx, ny,
           nz"), ``dtype``, ``byte_order``, ``header_bytes``.
       * - data
         - |tensor| Python only: array ``[z, y, x]`` (or ``[z, y, x, 1]``).
       * - iso
         - |float| Iso value (required).
       * - to_world
         - |transform| Places the grid box; in object space the grid spans
           ``[0, 1]^3`` like ``gridvolume`` / ``sdfgrid`` (bounding boxes
           stored in ``.vol`` files are ignored).
       * - normals
         - |string| ``analytic`` (gradient of the interpolant, default) or
           ``smooth`` (interpolated central differences).
       * - inside
         - |string| Which side faces away from the normal: ``above`` (values
           above ``iso`` are inside, e.g. CT densities; default) or
           ``below`` (e.g. signed distances).
       * - method
         - |string| Per-cell root finder: ``interval`` (default), ``marmitt``,
           ``neubauer``, ``analytic`` or ``march`` (see
           :mod:`mitsuba_trilinear.solvers`; only ``interval`` guarantees the
           first crossing).
       * - depth, tol
         - |int|, |float| ``interval``: maximum bisection depth per cell
           (default 14), optional stopping length in cells (default 0).
       * - iterations
         - |int| ``marmitt`` / ``neubauer``: linear-interpolation steps (3).
       * - step, refine
         - |float|, |int| ``march``: step in cells (0.5), bisection steps (10).
       * - macrocell
         - |int| Brick side in cells for empty-space skipping (4).
       * - (nested bsdf)
         - |bsdf| Material of the surface.

    Python: ``shape.iso``, ``shape.set_iso(value)`` (the next render uses
    it; no scene reload), ``shape.isosurface`` (the :class:`Isosurface`).
    """

    def __init__(self, props: mi.Properties) -> None:
        shape_id = props.id() or "<unnamed>"
        for name in props.keys():
            if isinstance(props[name], mi.Emitter):
                raise _param_error(shape_id, "cannot be an emitter (isosurfaces are not sampled as lights)")
        volume = _volume_from_props(props, shape_id)
        if "iso" not in props:
            raise _param_error(shape_id, "parameter 'iso' is required")
        iso = validate_iso(props["iso"], f"trilinear shape {shape_id!r} parameter 'iso'")
        inside = str(props.get("inside", "above"))
        if inside not in _INSIDE:
            raise _param_error(shape_id, f"'inside' must be one of {', '.join(_INSIDE)}, got {inside!r}")
        normals = str(props.get("normals", "analytic"))
        if normals not in NORMALS:
            raise _param_error(shape_id, f"'normals' must be one of {', '.join(NORMALS)}, got {normals!r}")
        options = {"normals": normals}
        for name in sorted({opt for defaults in METHODS.values() for opt in defaults} | {"macrocell"}):
            if name in props:
                options[name] = props[name]
        to_world = props.get("to_world", mi.ScalarTransform4f())
        method = str(props.get("method", "interval"))

        super().__init__("trilinear", 8, 1, props)
        try:
            self.isosurface = Isosurface(volume, iso, method=method, **options)
        except (TypeError, ValueError) as exc:
            raise _param_error(shape_id, str(exc)) from None
        self.shape_id = shape_id
        self.inside = inside
        self._orientation = -1.0 if inside == "above" else 1.0  # normal = orientation * grad f

        nx, ny, nz = self.isosurface.grid.res
        grid_to_object = mi.ScalarTransform4f().scale([1.0 / (nx - 1), 1.0 / (ny - 1), 1.0 / (nz - 1)])
        # Properties hand out a double-precision transform; the kernels run in float32.
        self._to_world = mi.ScalarTransform4f(np.array(to_world.matrix, dtype=np.float32))
        self._grid_to_world = mi.Transform4f(self._to_world @ grid_to_object)
        self._world_to_grid = mi.Transform4f((self._to_world @ grid_to_object).inverse())
        # Rays are moved to the grid's corner before the linear map: for a volume
        # far from the world origin, subtracting nearby points is exact, whereas
        # the full matrix product would round the large translation (~ulp(1e5)).
        self._grid_corner = mi.Point3f(self._to_world @ mi.ScalarPoint3f(0, 0, 0))

        corners = [self._to_world @ mi.ScalarPoint3f(x, y, z) for z in (0, 1) for y in (0, 1) for x in (0, 1)]
        params = mi.traverse(self)
        params["vertex_positions"] = mi.Float(np.array(corners, dtype=np.float32).ravel())
        params["faces"] = mi.UInt32([0, 0, 0])
        params.update()

    def to_string(self) -> str:
        nx, ny, nz = self.isosurface.grid.res
        return f"TrilinearShape[id={self.shape_id!r}, res={nx}x{ny}x{nz}, iso={self.iso}, inside={self.inside}]"

    # -- iso value ---------------------------------------------------------
    @property
    def iso(self) -> float:
        return self.isosurface.iso

    def set_iso(self, iso: float) -> None:
        """Change the iso value; the next render of the scene shows it."""
        self.isosurface.set_iso(validate_iso(iso, f"trilinear shape {self.shape_id!r} parameter 'iso'"))

    # -- intersection (called by the package's integrators) ----------------
    def intersect_preliminary(self, ray: mi.Ray3f, active: mi.Bool = True) -> PreliminaryHit:
        """First crossing with ``0 <= t <= ray.maxt`` (``t`` in units of ``ray.d``; inf on a miss)."""
        return self.isosurface.intersect_grid(*self._grid_ray(ray), 0.0, ray.maxt, active)

    def ray_test(self, ray: mi.Ray3f, active: mi.Bool = True) -> mi.Bool:
        """Does the ray cross the surface with ``0 <= t <= ray.maxt``? (Any crossing will do.)"""
        return self.isosurface.intersect_grid(*self._grid_ray(ray), 0.0, ray.maxt, active, any_hit=True).is_valid()

    def _grid_ray(self, ray: mi.Ray3f) -> tuple[mi.Point3f, mi.Vector3f]:
        """The ray in grid space; the parameter t is unchanged (an affine map)."""
        o = mi.Point3f(self._world_to_grid @ mi.Vector3f(ray.o - self._grid_corner))
        return o, self._world_to_grid @ ray.d

    def compute_interaction(
        self, ray: mi.Ray3f, hit: PreliminaryHit, active: mi.Bool = True
    ) -> mi.SurfaceInteraction3f:
        """Surface interaction at ``hit``: position, oriented normal, frames, this shape."""
        valid = mi.Bool(active) & hit.is_valid()
        nx, ny, _ = self.isosurface.grid.res
        cell = kernel.cell_coordinates(self.isosurface.grid.res, hit.cell)
        p_grid = mi.Point3f(mi.Vector3f(cell) + hit.local)
        grad = self.isosurface.grid_gradient(hit, valid)
        # Gradients transform with the inverse transpose of grid -> world.
        n = dr.normalize(self._grid_to_world @ mi.Normal3f(grad)) * self._orientation

        si = dr.zeros(mi.SurfaceInteraction3f)
        si.t = dr.select(valid, hit.t, dr.inf)
        si.p = self._grid_to_world @ mi.Vector3f(p_grid) + self._grid_corner
        si.n = n
        si.sh_frame = mi.Frame3f(n)
        si.dp_du = si.sh_frame.s
        si.dp_dv = si.sh_frame.t
        si.wi = dr.select(valid, si.to_local(-dr.normalize(ray.d)), 0.0)
        si.time = ray.time
        si.wavelengths = ray.wavelengths
        si.prim_index = dr.select(valid, hit.cell, 0)
        si.shape = dr.select(valid, mi.ShapePtr(self), dr.zeros(mi.ShapePtr))
        return si


def iso_shapes(scene: mi.Scene) -> list[TrilinearShape]:
    """The trilinear shapes of ``scene``, as Python objects."""
    return [s for s in scene.shapes() if isinstance(s, TrilinearShape)]
