"""Mitsuba adapter: the ``tetrahedral`` shape plugin.

A stand-in mesh at the corners of the mesh's bounding box (see :mod:`.base`);
the isosurface is intersected by :mod:`mitsuba_trilinear.tet.kernel` through
the methods below, which the package's integrators call.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..io.meshes import load_tet_mesh
from ..tet import kernel as tet_kernel
from ..tet.isosurface import TetIsosurface
from ..tet.mesh import TetMesh
from .base import IsosurfaceShape, SilhouettePoint, clip_props, held_plane, refuse_emitter, surface_props, transform_matrix
from .refs import resolve_reference


def _error(shape_id: str, message: str) -> ValueError:
    return ValueError(f"tetrahedral shape {shape_id!r}: {message}")


class TetrahedralShape(IsosurfaceShape):
    """Tetrahedral-mesh isosurface (``tetrahedral``)
    ----------------------------------------------

    The surface where the piecewise-linear interpolant of values at the
    vertices of a tetrahedral mesh crosses an iso value, ray traced directly.
    Render it with ``iso_path``, ``iso_direct`` or ``iso_aov``, next to
    ``trilinear`` and ordinary shapes.

    .. list-table::
       :widths: 20 80

       * - filename
         - |string| A mesh file meshio reads (``.vtu``, ``.vtk``, ``.msh``,
           ...; extra ``tet``): its tetrahedral cells.
       * - values
         - |string| With ``filename``: the point-data array (default: the
           only one).
       * - mesh, points / tets / values
         - Python (``mitsuba_trilinear.load_dict``): a
           :class:`~mitsuba_trilinear.tet.mesh.TetMesh`, or its three arrays.
       * - iso
         - |float| Iso value (required).
       * - normals
         - |string| ``analytic`` (the tetrahedron's constant gradient,
           default) or ``smooth`` (barycentric interpolation of vertex
           gradients).
       * - inside
         - |string| ``above`` (default) or ``below``: which side faces away
           from the normal.
       * - to_world
         - |transform| Places the mesh (object space: the mesh's coordinates).
       * - clip_point, clip_normal
         - |point|, |vector| Cut away the half-space through ``clip_point``
           into which ``clip_normal`` points (object space), as for ``trilinear``.
       * - clip_min, clip_max
         - |point| Cut away the box between these corners (object space).
       * - (nested bsdf)
         - |bsdf| Material of the surface.

    Python: ``shape.iso``, ``shape.set_iso(value)``, ``shape.set_clip(plane=(point,
    normal), box=(lo, hi))`` (object space; ``None`` removes), ``shape.to_world``,
    ``shape.isosurface`` (the :class:`~mitsuba_trilinear.tet.isosurface.TetIsosurface`).

    Scene parameters (``mi.traverse(scene)``, keys ``<id>.<name>``, applied by
    ``params.update()``) as for ``trilinear``, with ``values`` in place of ``data``:

    .. list-table::
       :widths: 20 80

       * - iso
         - ``mi.Float`` of one value; applied as ``set_iso`` (which builds a new
           boundary of the active region, so the next render compiles anew).
       * - values
         - ``mi.Float``, one value per vertex, float32. New values (as many)
           rebuild this shape's mesh data; points and tetrahedra stay.
       * - to_world
         - |transform| Moves the surface and its bounding box (no recompiling).
       * - clip_point, clip_normal, clip_min, clip_max
         - The cuts in object space; NaN in all components of both of a pair:
           no cut.
       * - bsdf.*
         - The nested BSDF's own parameters.

    A bad value raises a one-line ``ValueError`` naming the parameter; the
    shape keeps its previous state. ``iso``, ``values`` and ``to_world`` are
    differentiable (as for ``trilinear``); the cuts are not.
    """

    KIND = "tetrahedral"
    OWN_PARAMS = ("values",)

    def __init__(self, props: mi.Properties) -> None:
        shape_id = props.id() or "<unnamed>"
        refuse_emitter(props, f"tetrahedral shape {shape_id!r}")
        has_file, has_ref = "filename" in props, "mesh_ref" in props
        if has_file == has_ref:
            raise _error(shape_id, "give exactly one of 'filename' or (from Python) a mesh / points, tets and values")
        try:
            if has_file:
                values = str(props["values"]) if "values" in props else None
                mesh = load_tet_mesh(str(mi.file_resolver().resolve(str(props["filename"]))), values=values)
            else:
                mesh = resolve_reference(props, "mesh_ref", TetMesh, f"tetrahedral shape {shape_id!r}")
        except ValueError as exc:
            raise _error(shape_id, str(exc)) from None
        clip = clip_props(props, f"tetrahedral shape {shape_id!r}")
        iso, inside, normals = surface_props(props, f"tetrahedral shape {shape_id!r}")
        to_world = transform_matrix(props.get("to_world", mi.ScalarTransform4f()),
                                    f"tetrahedral shape {shape_id!r} parameter 'to_world'")

        try:
            isosurface = TetIsosurface(mesh, iso, normals=normals)
        except ValueError as exc:
            raise _error(shape_id, str(exc)) from None
        # object space is the mesh's coordinates, kernel space the same minus the isosurface's origin
        to_object = np.eye(4)
        to_object[:3, 3] = isosurface.origin
        super().__init__(props, isosurface, shape_id, inside, to_object, to_world, clip)

    def _move(self, to_world: np.ndarray) -> None:
        lo, hi = self.isosurface.mesh.points.min(axis=0), self.isosurface.mesh.points.max(axis=0)
        corners = [(to_world @ np.array([(lo, hi)[x][0], (lo, hi)[y][1], (lo, hi)[z][2], 1.0]))[:3]
                   for z in (0, 1) for y in (0, 1) for x in (0, 1)]
        self._write_corners(np.array(corners))
        self._to_world = mi.Transform4f(to_world.astype(np.float32))
        # world -> kernel space, in double precision
        to_local = np.eye(4)
        to_local[:3, 3] = -self.isosurface.origin
        self._to_local = mi.Transform4f((to_local @ np.linalg.inv(to_world)).astype(np.float32))
        # Opaque, so that moving the shape (params.update) does not recompile the kernels.
        dr.make_opaque(self._to_world, self._to_local)

    # -- scene parameter ``values`` (see IsosurfaceShape.traverse) -----------
    def _own_value(self, name: str):
        return mi.Float(self.isosurface.mesh.values.astype(np.float32))

    def _stage_own(self, new: dict, staged: dict) -> None:
        if "values" not in new:
            return
        value, old = new["values"], self.isosurface.mesh
        if not isinstance(value, mi.Float):
            raise self._bad("'values'", f"expected a mi.Float, got {type(value).__name__}")
        if dr.width(value) != old.num_points:
            raise self._bad("'values'", f"expected {old.num_points} values (one per vertex), got {dr.width(value)}")
        surface = self.isosurface
        try:  # a mesh of its own: shapes that shared the old mesh keep it
            mesh = TetMesh(old.points, old.tets, np.array(value), source=old.source)
            rebuilt = TetIsosurface(mesh, staged.get("iso", self.iso), normals=surface.normals)
        except ValueError as exc:
            raise self._bad("'values'", str(exc)) from None
        rebuilt.clip = staged["clip"]["data"] if "clip" in staged else surface.clip
        staged["isosurface"] = rebuilt

    def to_string(self) -> str:
        m = self.isosurface.mesh
        return f"TetrahedralShape[id={self.shape_id!r}, tets={len(m.tets)}, iso={self.iso}, inside={self.inside}]"

    # -- intersection (called by the package's integrators) ----------------
    def _local_ray(self, ray: mi.Ray3f) -> tuple[mi.Point3f, mi.Vector3f]:
        return self._to_local @ ray.o, self._to_local @ ray.d

    def intersect_preliminary(self, ray: mi.Ray3f, active: mi.Bool = True):
        """First crossing with ``0 <= t <= ray.maxt`` (``t`` in units of ``ray.d``; inf on a miss)."""
        return self.isosurface.intersect_kernel(*self._local_ray(ray), 0.0, ray.maxt, active)

    def hit_type(self) -> type:
        """The type :meth:`intersect_preliminary` returns."""
        return tet_kernel.TetHit

    def ray_test(self, ray: mi.Ray3f, active: mi.Bool = True) -> mi.Bool:
        """Does the ray cross the surface with ``0 <= t <= ray.maxt``?"""
        return self.isosurface.intersect_kernel(*self._local_ray(ray), 0.0, ray.maxt, active, any_hit=True).is_valid()

    def compute_interaction(self, ray: mi.Ray3f, hit, active: mi.Bool = True,
                            ray_flags=mi.RayFlags.All) -> mi.SurfaceInteraction3f:
        """Surface interaction at ``hit``: position, oriented normal, frames, this shape;
        attached to the derivatives of ``iso``, ``values`` and ``to_world`` (see
        :meth:`IsosurfaceShape._attach`) unless ``ray_flags`` has ``DetachShape``."""
        valid = mi.Bool(active) & hit.is_valid()
        o, d = self._local_ray(ray)
        grad = self.isosurface.gradient_kernel(o, d, hit, valid)
        # gradients transform with the inverse transpose of object -> world
        n = dr.normalize(self._to_world @ mi.Normal3f(grad)) * self._orientation
        t = dr.select(valid, hit.t, 0.0)
        p = ray.o + t * ray.d
        return self._interaction(ray, hit, dr.fma(d, t, o), p, n, hit.tet, valid, ray_flags)

    _kernel_ray = _local_ray

    def silhouette_point(self, ray: mi.Ray3f, hit, active: mi.Bool) -> SilhouettePoint:
        """See :meth:`IsosurfaceShape.silhouette_point`. The field is linear in each
        tetrahedron, so ``sign * (f - iso)``, rising past the hit, peaks on the face
        where it starts to fall, on the mesh boundary or at a cut: found by walking the
        mesh along the ray. Walking back, the cut or mesh boundary the ray enters
        through gives the other candidate, ``-sign * (f - iso)`` there; the smaller wins."""
        o, d = self._local_ray(ray)
        data = self.isosurface.data
        _, grad_hit = self._field(hit, dr.fma(d, hit.t, o), active)
        sign = dr.sign(dr.dot(grad_hit, d))
        ta, tb = self._kept_interval(o, d, hit.t)
        # (the peak is next to the hit; the entry may be far, e.g. across a cut-open bowl)
        t_after, tet_after, n_after, ok_after = tet_kernel.walk(data, o, d, hit.tet, hit.t, tb, sign, active, 16)
        back, tet_before, n_before, ok_before = tet_kernel.walk(data, o, -d, hit.tet, -hit.t, -ta, None, active, 1024)

        def field(t, tet):
            q = dr.fma(d, t, o)
            return self._field(tet_kernel.TetHit(t, tet), q, active)

        after = sign * field(t_after, tet_after)[0]
        before = dr.select(ok_before, -sign * field(-back, tet_before)[0], dr.inf)
        use_before = before < after
        sign = dr.select(use_before, -sign, sign)
        t = dr.select(use_before, -back, t_after)
        tet = dr.select(use_before, tet_before, tet_after)
        walked = dr.select(use_before, n_before, n_after)
        value, gradient = field(t, tet)
        q = dr.fma(d, t, o)
        on_face = dr.select(dr.squared_norm(walked) > 0, 0.0, dr.inf)
        normal = held_plane(self._cut_planes(q) + [(walked, on_face)], 1e-5 * data.extent)
        valid = active & dr.isfinite(t) & dr.select(use_before, ok_before, ok_after)
        return SilhouettePoint(t, sign, q, normal, gradient, sign * value, valid, tet_kernel.TetHit(t, tet))

    def _field(self, hit, q: mi.Point3f, active) -> tuple[mi.Float, mi.Vector3f]:
        value, gradient = tet_kernel.interpolant(self.isosurface.data, self._param("values"), hit.tet, q, active)
        return value - self._param("iso"), gradient
