"""Public Python API for tetrahedral meshes: the isosurface of the piecewise-linear interpolant.

:class:`TetIsosurface` mirrors :class:`~mitsuba_trilinear.grid.isosurface.Isosurface`:
it owns the device-side mesh, runs :mod:`mitsuba_trilinear.tet.kernel` (the
kernel the renderer uses too), and its numpy methods convert arrays.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from . import kernel as tet_kernel
from ..hits import NORMALS, Hits, validated_rays
from .mesh import TetMesh, tet_mesh
from ..volume import validate_iso, warn_if_empty


class TetIsosurface:
    """The iso-value surface of the piecewise-linear interpolant on a tetrahedral mesh.

    Parameters
    ----------
    points : (P, 3) array_like or TetMesh
        Vertex positions (world units), or a :class:`~mitsuba_trilinear.tet.mesh.TetMesh`
        (then ``tets`` and ``values`` are not given).
    tets : (T, 4) array_like of int
        Vertex indices of each tetrahedron (any orientation).
    values : (P,) array_like
        Field value at each vertex; tetrahedra touching a non-finite value never produce hits.
    iso : float
        Iso value.
    normals : {"analytic", "smooth"}
        The tetrahedron's constant gradient, or barycentric interpolation of
        per-vertex gradients (volume-weighted means of the surrounding
        tetrahedra's gradients).
    """

    def __init__(self, points, tets=None, values=None, iso: float | None = None, normals: str = "analytic") -> None:
        if isinstance(points, TetMesh):
            if tets is not None or values is not None:
                raise ValueError("tets/values: a TetMesh carries its own; do not pass them as well")
            self.mesh = points
        else:
            if tets is None or values is None:
                raise ValueError("tets and values: required with an array of points")
            self.mesh = tet_mesh(points, tets, values)
        if iso is None:
            raise ValueError("iso: required")
        if normals not in NORMALS:
            raise ValueError(f"normals: expected one of {', '.join(NORMALS)}, got {normals!r}")
        self.normals = normals
        self.method = "tet_walk"  # for image metadata, like Isosurface.method
        self.options = {"normals": normals}
        mesh = self.mesh
        finite = mesh.values[np.isfinite(mesh.values)]
        if finite.size == 0:
            raise ValueError(f"{mesh.source}: no finite vertex values")
        self._range = (float(finite.min()), float(finite.max()))
        # values centred on their mid-range before float32 (as for grids)
        self._centre = 0.5 * (self._range[0] + self._range[1])
        # per-tetrahedron ranges of the float32 values the kernel sees, so that
        # "active" agrees with the kernel's sign tests; non-finite: never active
        v32 = (mesh.values - self._centre).astype(np.float32)[mesh.tets]
        finite_tet = np.all(np.isfinite(v32), axis=1)
        self._tet_min = np.where(finite_tet, v32.min(axis=1), np.inf)
        self._tet_max = np.where(finite_tet, v32.max(axis=1), -np.inf)
        neighbors = np.where(mesh.neighbors >= 0, 4 * mesh.neighbors.astype(np.int64) + mesh.neighbor_face, -1)
        lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
        #: The kernel works in local coordinates, mesh coordinates minus this point (the
        #: bounding box centre), so that meshes far from the origin keep float32 precision.
        self.origin = 0.5 * (lo + hi)
        self.data = tet_kernel.TetData(
            points=mi.Float((mesh.points - self.origin).astype(np.float32).ravel()),
            values=mi.Float((mesh.values - self._centre).astype(np.float32)),
            iso=dr.opaque(mi.Float, 0.0, 1),
            tets=mi.UInt32(mesh.tets.astype(np.uint32).ravel()),
            neighbors=mi.Int32(neighbors.astype(np.int32).ravel()),
            active=mi.UInt32(0), boundary=None, face_tet=mi.UInt32(0),
            extent=float(np.linalg.norm(hi - lo)) or 1.0,
            grads=mi.Float(mesh.tet_gradients().astype(np.float32).ravel()),
        )
        self._vertex_gradients = None
        if normals == "smooth":
            self._vertex_gradients = mi.Float(mesh.vertex_gradients().astype(np.float32).ravel())
        self.set_iso(iso)

    # -- iso value ---------------------------------------------------------
    @property
    def iso(self) -> float:
        return self._iso

    def set_iso(self, iso: float) -> None:
        """Change the iso value: the active set and the boundary of the active region are rebuilt."""
        self._iso = validate_iso(iso)
        warn_if_empty(self.mesh.source, self._range, self._iso, kind="mesh")
        iso_k = float(np.float32(self._iso - self._centre))
        self.data.iso = dr.opaque(mi.Float, iso_k, 1)
        active = (self._tet_min <= np.float32(iso_k)) & (self._tet_max >= np.float32(iso_k))
        self.active_tets = int(active.sum())
        self.data.active = mi.UInt32(active.astype(np.uint32))
        mesh = self.mesh
        nb = mesh.neighbors
        nb_active = np.where(nb >= 0, active[np.maximum(nb, 0)], False)
        owner, face = np.nonzero(active[:, None] & ~nb_active)
        if owner.size == 0:
            self.data.boundary, self.data.face_tet = None, mi.UInt32(0)
            return
        local = np.array(tet_kernel.FACES)[face]  # (F, 3) local vertex indices, outward
        triangles = np.take_along_axis(mesh.tets[owner], local, axis=1)
        self.data.boundary = triangle_scene(mesh.points - self.origin, triangles)  # local coordinates
        self.data.face_tet = mi.UInt32((4 * owner + face).astype(np.uint32))

    # -- drjit level -------------------------------------------------------
    def intersect_local(self, o: mi.Point3f, d: mi.Vector3f, tmin, tmax, active=True,
                        any_hit: bool = False) -> tet_kernel.TetHit:
        """Kernel call on rays in local coordinates, mesh coordinates minus :attr:`origin`
        (see :func:`tet_kernel.intersect_tets`); ``t`` is the same as in mesh coordinates."""
        return tet_kernel.intersect_tets(self.data, mi.Point3f(o), mi.Vector3f(d), mi.Float(tmin), mi.Float(tmax),
                                         mi.Bool(active), any_hit)

    def gradient(self, o: mi.Point3f, d: mi.Vector3f, hit: tet_kernel.TetHit, active=True) -> mi.Vector3f:
        """Field gradient at ``hit`` of the local-coordinate ray ``o + t d`` (per the ``normals`` option)."""
        active = mi.Bool(active) & hit.is_valid()
        if self._vertex_gradients is None:
            return mi.Vector3f(*(dr.gather(mi.Float, self.data.grads, 3 * hit.tet + a, active) for a in range(3)))
        bary = self.barycentric(o + hit.t * d, hit.tet, active)
        ids = [dr.gather(mi.UInt32, self.data.tets, 4 * hit.tet + k, active) for k in range(4)]
        g = mi.Vector3f(0.0)
        for k in range(4):
            gk = mi.Vector3f(*(dr.gather(mi.Float, self._vertex_gradients, 3 * ids[k] + a, active) for a in range(3)))
            g += gk * bary[k]
        return g

    def barycentric(self, p: mi.Point3f, tet, active=True) -> list:
        """Barycentric coordinates of the local-coordinate point ``p`` in tetrahedron ``tet`` (four weights)."""
        ids = [dr.gather(mi.UInt32, self.data.tets, 4 * tet + k, active) for k in range(4)]
        q = [tet_kernel._point(self.data, ids[k], active) for k in range(4)]
        e1, e2, e3 = q[1] - q[0], q[2] - q[0], q[3] - q[0]
        edges = mi.Matrix3f(e1.x, e2.x, e3.x, e1.y, e2.y, e3.y, e1.z, e2.z, e3.z)  # columns: the edges
        lam = dr.inverse(edges) @ mi.Vector3f(p - q[0])
        return [1.0 - lam.x - lam.y - lam.z, lam.x, lam.y, lam.z]

    # -- numpy level -------------------------------------------------------
    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf) -> Hits:
        """First crossings of world-space rays ``origins + t * directions`` (float32).

        Returns :class:`~mitsuba_trilinear.grid.isosurface.Hits` with ``cell`` the
        hit tetrahedron and ``local`` its barycentric coordinates 1..3.
        """
        o, d, lo, hi = validated_rays(origins, directions, tmin, tmax)
        if o.shape[0] == 0:
            return Hits.empty()
        local = (o - self.origin).astype(np.float32)  # in float64 first
        o_mi = mi.Point3f(*(mi.Float(local[:, a]) for a in range(3)))
        d_mi = mi.Vector3f(*(mi.Float(d[:, a].astype(np.float32)) for a in range(3)))
        hit = self.intersect_local(o_mi, d_mi, mi.Float(lo.astype(np.float32)), mi.Float(hi.astype(np.float32)))
        valid = hit.is_valid()
        g = self.gradient(o_mi, d_mi, hit, valid)
        normal = dr.select(valid, -dr.normalize(g), 0.0)
        bary = self.barycentric(o_mi + hit.t * d_mi, hit.tet, valid)
        dr.eval(hit, normal, bary)
        t = np.array(hit.t)
        ok = np.isfinite(t)
        local = np.stack([np.array(b) for b in bary[1:]], axis=1).astype(np.float32)
        return Hits(
            t=t,
            normal=np.nan_to_num(np.array(normal).T.astype(np.float32)),
            cell=np.where(ok, np.array(hit.tet).astype(np.int64), -1),
            local=np.where(ok[:, None], local, 0.0).astype(np.float32),
        )


def triangle_scene(points: np.ndarray, triangles: np.ndarray) -> mi.Scene:
    """A Mitsuba scene holding one triangle mesh (for Embree queries)."""
    mesh = mi.Mesh("tet_region_boundary", int(points.shape[0]), int(triangles.shape[0]), has_vertex_normals=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(points.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(triangles.astype(np.uint32).ravel())
    params.update()
    return mi.load_dict({"type": "scene", "boundary": mesh})
