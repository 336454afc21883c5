"""Public Python API for tetrahedral meshes: the isosurface of the piecewise-linear interpolant.

:class:`TetIsosurface` mirrors :class:`~mitsuba_trilinear.grid.isosurface.Isosurface`:
it owns the device-side mesh, runs :mod:`mitsuba_trilinear.tet.kernel` (the
kernel the renderer uses too), and its numpy methods convert arrays.
"""

from __future__ import annotations

import threading

import drjit as dr
import mitsuba as mi
import numpy as np

from . import kernel as tet_kernel
from .. import clipping
from ..hits import (Hits, check_ray_faults, device_hits, device_rays, hit_buffers, hits_from_device, kernel_rays,
                    ray_faults, validated_normals, validated_rays)
from .mesh import TetMesh, tet_mesh
from ..volume import validate_iso, warn_if_empty
from ..frozen import frozen_kernel, package_call


def as_tet_mesh(mesh) -> TetMesh:
    """``mesh`` itself if a :class:`TetMesh`, else the mesh of a ``(points, tets, values)`` tuple."""
    if isinstance(mesh, TetMesh):
        return mesh
    if isinstance(mesh, (tuple, list)) and len(mesh) == 3:
        return tet_mesh(*mesh)
    raise ValueError(f"mesh: expected a TetMesh or a (points, tets, values) tuple, got {type(mesh).__name__}")


class TetIsosurface:
    """The iso-value surface of the piecewise-linear interpolant on a tetrahedral mesh.

    Parameters
    ----------
    mesh : TetMesh or (points, tets, values)
        A :class:`~mitsuba_trilinear.tet.mesh.TetMesh`, or its arrays: vertex
        positions (P, 3) in world units, vertex indices (T, 4) of each
        tetrahedron (any orientation), and the field value (P,) at each
        vertex; tetrahedra touching a non-finite value never produce hits.
    iso : float
        Iso value.
    normals : {"analytic", "smooth"}
        The tetrahedron's constant gradient, or barycentric interpolation of
        per-vertex gradients (volume-weighted means of the surrounding
        tetrahedra's gradients).

    The drjit-level methods work in kernel space: mesh coordinates minus
    :attr:`origin`.

    Threads may share a mesh isosurface as they may share an
    :class:`~mitsuba_trilinear.grid.isosurface.Isosurface`: each intersection
    sees the data of one iso value and one cut.
    """

    def __init__(self, mesh, iso: float, normals: str = "analytic") -> None:
        self.mesh = mesh = as_tet_mesh(mesh)
        self.normals = validated_normals(normals)
        self.method = "tet_walk"  # for image metadata, like Isosurface.method
        self.options = {"normals": normals}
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
        with package_call():  # device data (see frozen.package_call)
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
        self.clip = clipping.ClipData()
        self._lock = threading.Lock()  # held while the kernel's data are replaced or traced
        self.set_iso(iso)

    # -- iso value ---------------------------------------------------------
    @property
    def iso(self) -> float:
        return self._iso

    def set_iso(self, iso: float) -> None:
        """Change the iso value: the active set and the boundary of the active region are rebuilt."""
        iso = validate_iso(iso)
        warn_if_empty(self.mesh.source, self._range, iso, kind="mesh")
        with package_call():  # no decorator: the warning names the caller's line
            self._set_iso(iso)

    def _set_iso(self, iso: float) -> None:
        """:meth:`set_iso` of a checked value: the new data are made, then put in place at once."""
        iso_k = float(np.float32(iso - self._centre))
        active = (self._tet_min <= np.float32(iso_k)) & (self._tet_max >= np.float32(iso_k))
        mesh = self.mesh
        nb = mesh.neighbors
        nb_active = np.where(nb >= 0, active[np.maximum(nb, 0)], False)
        owner, face = np.nonzero(active[:, None] & ~nb_active)
        boundary, face_tet = None, mi.UInt32(0)
        if owner.size:
            local = np.array(tet_kernel.FACES)[face]  # (F, 3) local vertex indices, outward
            triangles = np.take_along_axis(mesh.tets[owner], local, axis=1)
            boundary = triangle_scene(mesh.points - self.origin, triangles)  # local coordinates
            face_tet = mi.UInt32((4 * owner + face).astype(np.uint32))
        device_active = mi.UInt32(active.astype(np.uint32))
        iso_opaque = dr.opaque(mi.Float, iso_k, 1)
        with self._lock:  # all at once: an intersection sees one iso value (see the class docstring)
            self._iso = iso
            self.active_tets = int(active.sum())
            self.data.iso, self.data.active = iso_opaque, device_active
            self.data.boundary, self.data.face_tet = boundary, face_tet

    # -- cut regions -------------------------------------------------------
    @package_call()
    def set_clip(self, plane: tuple | None = None, box: tuple | None = None,
                 kernel_to_space: np.ndarray | None = None) -> None:
        """Cut regions away from the surface (rays see what lies beyond); ``None`` for none.

        ``plane = (point, normal)`` cuts away the half-space into which
        ``normal`` points; ``box = (min_corner, max_corner)`` cuts away the
        box. Coordinates are mesh coordinates, or those of the space that
        ``kernel_to_space`` (4x4, from kernel coordinates: mesh coordinates
        minus :attr:`origin`) leads to.
        """
        if kernel_to_space is None:
            kernel_to_space = np.eye(4)
            kernel_to_space[:3, 3] = self.origin
        clip = clipping.cut_regions(plane, box, kernel_to_space)
        with self._lock:
            self.clip = clip

    @property
    @package_call()
    def memory_bytes(self) -> int:
        """Bytes held beyond the mesh's own points and values (and their float32 device copies).

        Per tetrahedron: its vertex indices and neighbours (4 + 4 words), gradient
        (3 floats), active flag (1 word) and value range (2 floats, host). The
        boundary of the active region (per iso value): per triangle its code (1
        word) and vertex indices (3 words), and the boundary mesh's copy of all
        vertex positions (3 floats per point). With smooth normals, per-vertex
        gradients (3 floats per point). Not counted: Embree's BVH over the
        boundary (Mitsuba does not report its size).
        """
        data = self.data
        extra = self._tet_min.nbytes + self._tet_max.nbytes
        extra += 4 * sum(dr.width(a) for a in (data.tets, data.neighbors, data.grads, data.active, data.face_tet))
        if data.boundary is not None:
            shape = data.boundary.shapes()[0]
            extra += 4 * 3 * (shape.vertex_count() + shape.face_count())
        if self._vertex_gradients is not None:
            extra += 4 * dr.width(self._vertex_gradients)
        return extra

    # -- drjit level -------------------------------------------------------
    @package_call()
    def intersect_kernel(self, o: mi.Point3f, d: mi.Vector3f, tmin, tmax, active=True,
                         any_hit: bool = False, frozen: bool = False) -> tet_kernel.TetHit:
        """Kernel call on rays in kernel space, mesh coordinates minus :attr:`origin`
        (see :func:`tet_kernel.intersect_tets`); ``t`` is the same as in mesh coordinates.

        ``any_hit=True`` answers occlusion queries (any crossing in range will do).
        ``frozen=True`` replays the kernel that an earlier call with the same
        layout recorded (``dr.freeze``), as for grids; a new iso value builds a
        new boundary scene, so its first call records anew.
        """
        args = (mi.Point3f(o), mi.Vector3f(d), mi.Float(tmin), mi.Float(tmax), mi.Bool(active))
        with self._lock:  # traced (or replayed) on the data of one iso value and cut
            return self._hits(args, any_hit, frozen)

    def _hits(self, args, any_hit: bool, frozen: bool) -> tet_kernel.TetHit:
        """:meth:`intersect_kernel` with :attr:`_lock` held."""
        clip = self.clip
        if frozen:
            return _frozen_hits(self.data, clip, (clip.has_plane, clip.has_box), *args, any_hit)
        return _clipped_hits(self.data, clip, *args, any_hit)

    @package_call()
    def gradient_kernel(self, o: mi.Point3f, d: mi.Vector3f, hit: tet_kernel.TetHit, active=True) -> mi.Vector3f:
        """Field gradient at ``hit`` of the kernel-space ray ``o + t d`` (per the ``normals`` option)."""
        active = mi.Bool(active) & hit.is_valid()
        if self._vertex_gradients is None:
            return mi.Vector3f(*(dr.gather(mi.Float, self.data.grads, 3 * hit.tet + a, active) for a in range(3)))
        bary = tet_kernel.barycentric(self.data, o + hit.t * d, hit.tet, active)
        ids = [dr.gather(mi.UInt32, self.data.tets, 4 * hit.tet + k, active) for k in range(4)]
        g = mi.Vector3f(0.0)
        for k in range(4):
            gk = mi.Vector3f(*(dr.gather(mi.Float, self._vertex_gradients, 3 * ids[k] + a, active) for a in range(3)))
            g += gk * bary[k]
        return g

    # -- numpy level -------------------------------------------------------
    @package_call()
    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf) -> Hits:
        """First crossings of world-space rays ``origins + t * directions`` (float32).

        Returns :class:`~mitsuba_trilinear.hits.Hits` with ``cell`` the
        hit tetrahedron and ``local`` its barycentric coordinates 1..3.
        """
        o, d, lo, hi = validated_rays(origins, directions, tmin, tmax, for_kernel=True)
        if o.shape[0] == 0:
            return Hits.empty()
        o_flat, d_flat, lo, hi = device_rays(o, d, lo, hi)
        faults = ray_faults()
        o_mi, d_mi, lo, hi, good = kernel_rays(o_flat, d_flat, lo, hi, mi.Matrix3d(1.0),
                                               mi.Point3d(*(float(v) for v in self.origin)), faults)
        args = (o_mi, d_mi, lo, hi, good)
        with self._lock:  # the whole trace on one iso value; the traced arrays keep their data
            hit = self._hits(args, False, False)
            valid = hit.is_valid()
            g = self.gradient_kernel(o_mi, d_mi, hit, valid)
            bary = tet_kernel.barycentric(self.data, o_mi + hit.t * d_mi, hit.tet, valid)
        out = device_hits(hit.t, -dr.normalize(g), hit.tet, mi.Vector3f(bary[1], bary[2], bary[3]), valid,
                          *hit_buffers(o.shape[0]))
        dr.eval(out)
        check_ray_faults(faults)  # read by the trace itself: the rays are read once
        return hits_from_device(*out)


def _clipped_hits(data, clip, o, d, tmin, tmax, active, any_hit):
    """The walk on the parts of ``[tmin, tmax]`` outside the cut regions (one or two calls)."""
    return clipping.clipped(lambda lo, hi, on: tet_kernel.intersect_tets(data, o, d, lo, hi, on, any_hit),
                            clip, o, d, tmin, tmax, active)


# As for grids (see grid/isosurface.py): a module-level function, so that no
# isosurface owns a recording. The boundary's Embree scene is an input that
# drjit traverses; a new iso value (a new scene) records anew (drjit 1.5), which
# frozen_kernel does not warn about. Another number of rays replays the same
# recording: nothing in the kernel may be sized by the rays.
@frozen_kernel(limit=16)
def _frozen_hits(data, clip, cuts, o, d, tmin, tmax, active, any_hit):
    return _clipped_hits(data, clip, o, d, tmin, tmax, active, any_hit)


def triangle_scene(points: np.ndarray, triangles: np.ndarray) -> mi.Scene:
    """A Mitsuba scene holding one triangle mesh (for Embree queries)."""
    mesh = mi.Mesh("tet_region_boundary", int(points.shape[0]), int(triangles.shape[0]), has_vertex_normals=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(points.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(triangles.astype(np.uint32).ravel())
    params.update()
    return mi.load_dict({"type": "scene", "boundary": mesh})
