"""What the isosurface shape plugins share: a stand-in ``mi.Mesh`` and the glue around it.

Mitsuba 3.9 lets Python derive shapes only from ``mi.Mesh``, and its C++
integrators never call Python intersection code. An isosurface shape is
therefore a mesh of 8 vertices at the corners of its bounding box (so that it
counts in the scene's bounds) with one degenerate face (so that Embree never
hits it); the package's integrators find it with :func:`iso_shapes` and call
its ``intersect_preliminary`` / ``ray_test`` / ``compute_interaction``.

The shapes' scene parameters (``mi.traverse``) are their own (iso value,
samples, ``to_world``, cuts) and the BSDF's; the stand-in's buffers are hidden
from the scene and written through the mesh's own ``traverse`` internally.

This module is re-imported for every newly selected variant (see
:mod:`mitsuba_trilinear.plugins`), before the shapes that derive from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .. import clipping
from ..hits import NORMALS
from ..io.series import frame_index
from ..volume import validate_iso

_INSIDE = ("above", "below")


def refuse_emitter(props: mi.Properties, describe: str) -> None:
    for name in props.keys():
        if isinstance(props[name], mi.Emitter):
            raise ValueError(f"{describe}: cannot be an emitter (isosurfaces are not sampled as lights)")


def surface_props(props: mi.Properties, describe: str) -> tuple[float, str, str]:
    """The ``iso`` (required), ``inside`` and ``normals`` properties every isosurface shape has."""
    if "iso" not in props:
        raise ValueError(f"{describe}: parameter 'iso' is required")
    iso = validate_iso(props["iso"], f"{describe} parameter 'iso'")
    inside = str(props.get("inside", "above"))
    if inside not in _INSIDE:
        raise ValueError(f"{describe}: 'inside' must be one of {', '.join(_INSIDE)}, got {inside!r}")
    normals = str(props.get("normals", "analytic"))
    if normals not in NORMALS:
        raise ValueError(f"{describe}: 'normals' must be one of {', '.join(NORMALS)}, got {normals!r}")
    return iso, inside, normals


def clip_props(props: mi.Properties, describe: str) -> dict | None:
    """Cut regions given in object space: ``clip_point``/``clip_normal`` and ``clip_min``/``clip_max``,
    as :meth:`IsosurfaceShape.set_clip` arguments (``None`` if none is given)."""
    given = {name: props[name] for name in ("clip_point", "clip_normal", "clip_min", "clip_max") if name in props}
    if not given:
        return None
    for a, b in (("clip_point", "clip_normal"), ("clip_min", "clip_max")):
        if (a in given) != (b in given):
            raise ValueError(f"{describe}: '{a}' and '{b}' go together (got only '{a if a in given else b}')")
    plane = (given["clip_point"], given["clip_normal"]) if "clip_point" in given else None
    box = (given["clip_min"], given["clip_max"]) if "clip_min" in given else None
    return {"plane": plane, "box": box}


#: Flags of the parameters that move the surface (its iso value, samples, placement): like
#: Mitsuba's vertex positions, differentiable, and moving silhouettes (discontinuous).
_MOVING = mi.ParamFlags.Differentiable | mi.ParamFlags.Discontinuous

#: Cut-region parameters, in object space; NaN in all three components means "no cut".
CLIP_PARAMS = ("clip_point", "clip_normal", "clip_min", "clip_max")

#: Parameters without derivatives: the cuts, and the frame index of a series.
NON_DIFFERENTIABLE = CLIP_PARAMS + ("frame",)


def transform_matrix(value, describe: str) -> np.ndarray:
    """The 4x4 float64 matrix of a ``to_world`` transform (scalar or a single JIT one);
    ``ValueError`` unless it is finite, affine and invertible in float32."""
    m = np.array(value.matrix, dtype=np.float64)
    if m.shape == (4, 4, 1):
        m = m[..., 0]
    if m.shape != (4, 4):
        raise ValueError(f"{describe}: expected one 4x4 transform, got matrix shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{describe}: the matrix has non-finite entries")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{describe}: expected an affine transform (last row 0, 0, 0, 1), got {m[3].tolist()}")
    # Rays are mapped by the float32 inverse: it must exist and undo the float32 matrix
    # (diagonal scales of any spread pass; nearly singular matrices do not).
    linear = m[:3, :3]
    invertible = np.linalg.det(linear) != 0
    if invertible:
        inverse = np.linalg.inv(linear)
        residual = inverse.astype(np.float32) @ linear.astype(np.float32) - np.eye(3)
        invertible = bool(np.all(np.isfinite(inverse)) and np.abs(residual).max() < 1e-3)
    if not invertible:
        raise ValueError(f"{describe}: the transform is not invertible in float32 (singular or nearly so)")
    return m


def _same_cuts(a: dict, b: dict) -> bool:
    """Whether two ``{"plane": pair | None, "box": pair | None}`` describe the same cuts."""
    def same(p, q) -> bool:
        if p is None or q is None:
            return p is None and q is None
        return all(np.array_equal(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)) for x, y in zip(p, q))
    return same(a["plane"], b["plane"]) and same(a["box"], b["box"])


def _vector3(value) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    return arr.reshape(3) if arr.size == 3 else arr


@dataclass
class SilhouettePoint:
    """Where a ray just inside an isosurface silhouette (it hits the surface at ``t_hit``)
    is closest to missing it: the point ``x*`` of ``G = max sign * (f - iso)`` over the
    ray near the hit, ``G > 0`` on hitting rays, 0 on the silhouette (see
    :mod:`mitsuba_trilinear.plugins.integrators.silhouettes`). Kernel coordinates."""

    t: mi.Float  # ray parameter of x*
    sign: mi.Float  # +-1
    q: mi.Point3f  # x*
    normal: mi.Vector3f  # unit normal of the plane x* is held on (cell face, cut, mesh face); zero if none
    gradient: mi.Vector3f  # field gradient at x* (one-sided on a plane: its in-plane part is what counts)
    value: mi.Float  # G
    valid: mi.Bool
    hit: object  # the cell or tetrahedron of x*, for ``_field``


def held_plane(candidates: list, tol: float) -> mi.Vector3f:
    """Of ``(unit normal, signed distance)`` pairs, the normal of the plane nearest to the point
    if within ``tol``, else zero (the point is free)."""
    best, normal = mi.Float(tol), mi.Vector3f(0.0)
    for n, distance in candidates:
        nearer = dr.abs(distance) < best
        best = dr.select(nearer, dr.abs(distance), best)
        normal = dr.select(nearer, n, normal)
    return normal


class IsosurfaceShape(mi.Mesh):
    """Base of the ``trilinear`` and ``tetrahedral`` shapes: the stand-in mesh, the
    iso value, the side that is inside, the cut regions, the placement, the scene
    parameters, and the interaction of a hit.

    Subclasses define :meth:`_move` (apply a ``to_world``) and, for their own
    parameters (``OWN_PARAMS``), :meth:`_own_value` and :meth:`_stage_own`.
    """

    IS_ISOSURFACE = True  # how iso_shapes() recognises the package's shapes
    KIND = "isosurface"  # the plugin name, for messages
    OWN_PARAMS: tuple[str, ...] = ()  # scene parameters besides iso, to_world and the cuts

    def __init__(self, props: mi.Properties, isosurface, shape_id: str, inside: str,
                 kernel_to_object: np.ndarray, to_world: np.ndarray, clip: dict | None = None) -> None:
        """``isosurface``: the :class:`~mitsuba_trilinear.grid.isosurface.Isosurface` or
        :class:`~mitsuba_trilinear.tet.isosurface.TetIsosurface` it intersects;
        ``kernel_to_object``: 4x4 map from its kernel coordinates to object space;
        ``to_world``: 4x4 object -> world (see :func:`transform_matrix`);
        ``clip``: cut regions of :func:`clip_props`."""
        super().__init__(self.KIND, 8, 1, props)
        # Mitsuba's scene optimisation merges meshes of equal BSDFs into one plain mesh, which
        # would replace this shape (and hide the isosurface); meshes with attributes are kept.
        self.add_attribute("face_isosurface", 1, [1.0])
        # While True, traverse() and parameters_changed() are the stand-in mesh's own
        # (its buffers are written through them); the scene never sees those buffers.
        self._mesh_buffers = False
        # The objects traverse() offers, kept: params.update() writes into them.
        self._params: dict[str, object] = {}
        self.isosurface = isosurface
        self.shape_id = shape_id
        self.inside = inside
        self._orientation = -1.0 if inside == "above" else 1.0  # normal = orientation * grad f
        self._kernel_to_object = kernel_to_object
        self._to_world_matrix = to_world
        self._clip: dict = {"plane": None, "box": None}
        self._write_faces()
        self._move(to_world)
        if clip is not None:
            try:
                self.set_clip(**clip)
            except ValueError as exc:
                raise ValueError(f"{self.describe()}: {exc}") from None

    def describe(self) -> str:
        """``<kind> shape '<id>'``, the prefix of this shape's messages."""
        return f"{self.KIND} shape {self.shape_id!r}"

    @property
    def iso(self) -> float:
        return self.isosurface.iso

    def set_iso(self, iso: float) -> None:
        """Change the iso value; the next render of the scene shows it."""
        self.isosurface.set_iso(validate_iso(iso, f"{self.describe()} parameter 'iso'"))
        self._publish(("iso",))

    def set_clip(self, plane: tuple | None = None, box: tuple | None = None) -> None:
        """Cut regions in object space (see ``clip_point`` / ``clip_min``); ``None`` removes;
        the next render shows them."""
        self.isosurface.set_clip(plane, box, kernel_to_space=self._kernel_to_object)
        self._clip = {"plane": plane, "box": box}
        self._publish(CLIP_PARAMS)

    @property
    def to_world(self) -> np.ndarray:
        """4x4 object -> world matrix in effect (float64, a copy)."""
        return self._to_world_matrix.copy()

    # -- frames of a time series (one frame unless a subclass shows a series) ----
    @property
    def frame_count(self) -> int:
        """Frames this shape can show: the length of its volume series, 1 for one volume."""
        return 1

    @property
    def frame(self) -> int:
        """The frame shown (0 for one volume)."""
        return 0

    def set_frame(self, k: int) -> None:
        """Show frame ``k`` (``0 <= k < frame_count``); the next render uses it, with no scene
        reload and no kernel compiled anew. ``ValueError`` naming the shape, ``frame`` and the
        valid range otherwise (the shape is left as it was)."""
        k = self._frame_index(k)
        if k != self.frame:
            self._show_frame(k)
        self._publish(("frame",) + self._frame_params())

    def _frame_index(self, k) -> int:
        try:
            return frame_index(k, self.frame_count, "'frame'")
        except ValueError as exc:
            raise ValueError(f"{self.describe()} parameter {exc}") from None

    def _frame_params(self) -> tuple[str, ...]:
        """The parameters besides ``frame`` whose values a new frame changes."""
        return ()

    def _show_frame(self, k: int) -> None:
        raise NotImplementedError  # only shapes with more than one frame get here

    # -- stand-in mesh -----------------------------------------------------
    def _mesh_params(self) -> mi.SceneParameters:
        self._mesh_buffers = True
        try:
            return mi.traverse(self)
        finally:
            self._mesh_buffers = False

    def _update_mesh(self, params: mi.SceneParameters) -> None:
        self._mesh_buffers = True
        try:
            params.update()  # recomputes the mesh's bbox; the scene rebuilds its own on its update
        finally:
            self._mesh_buffers = False

    def _write_faces(self) -> None:
        params = self._mesh_params()
        params["faces"] = mi.UInt32([0, 0, 0])  # degenerate: Embree never hits it
        self._update_mesh(params)

    def _write_corners(self, corners: np.ndarray) -> None:
        """Place the stand-in's 8 vertices at ``corners`` ((8, 3) world positions)."""
        params = self._mesh_params()
        params["vertex_positions"] = mi.Float(np.asarray(corners, dtype=np.float32).ravel())
        self._update_mesh(params)

    def _move(self, to_world: np.ndarray) -> None:
        """Apply ``to_world`` (4x4 float64): kernel transforms and stand-in corners."""
        raise NotImplementedError

    # -- scene parameters (mi.traverse / params.update) ----------------------
    def _param_names(self) -> tuple[str, ...]:
        return ("iso",) + self.OWN_PARAMS + ("to_world",) + CLIP_PARAMS

    def _value(self, name: str):
        """A new Mitsuba value of parameter ``name`` as in effect."""
        if name == "iso":
            return mi.Float(self.iso)
        if name == "to_world":
            return mi.Transform4f(self._to_world_matrix.astype(np.float32))
        if name == "frame":
            return mi.Int32(self.frame)
        if name in CLIP_PARAMS:
            pair = self._clip["plane" if name in ("clip_point", "clip_normal") else "box"]
            if pair is None:
                return mi.Point3f(dr.nan) if name != "clip_normal" else mi.Vector3f(dr.nan)
            v = [float(x) for x in pair[0 if name in ("clip_point", "clip_min") else 1]]
            return mi.Vector3f(*v) if name == "clip_normal" else mi.Point3f(*v)
        return self._own_value(name)

    def _own_value(self, name: str):
        raise KeyError(name)

    def _publish(self, names) -> None:
        """Make the offered parameter objects (if any yet) show the state in effect."""
        for name in names:
            if name in self._params:
                mi.set_property(self._params[name], self._value(name))

    def _param(self, name: str):
        """The object offered as parameter ``name`` (made on first use: ``data`` is a copy of
        the samples); it holds the state in effect, and its derivatives once enabled."""
        if name not in self._params:
            self._params[name] = self._value(name)
        return self._params[name]

    def traverse(self, cb) -> None:
        if self._mesh_buffers:
            super().traverse(cb)
            return
        for name in self._param_names():
            cb.put(name, self._param(name), mi.ParamFlags.NonDifferentiable if name in NON_DIFFERENTIABLE else _MOVING)
        if self.bsdf() is not None:
            cb.put("bsdf", self.bsdf(), mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys: list[str] | None = None) -> None:
        keys = keys or []
        if self._mesh_buffers:
            super().parameters_changed(keys)
            return
        changed = [name for name in self._param_names() if name in keys and name in self._params]
        if not changed:
            return
        try:
            staged = self._stage({name: self._params[name] for name in changed})
        except ValueError:
            self._publish(changed)  # nothing was applied: the objects show the previous state again
            raise
        self._commit(staged)

    def _bad(self, names: str, message: str) -> ValueError:
        return ValueError(f"{self.describe()} parameter {names}: {message}")

    def _stage(self, new: dict) -> dict:
        """Validated changes, built but not applied (``ValueError`` naming the parameter)."""
        staged: dict = {}
        if "iso" in new:
            value = new["iso"]
            if dr.width(value) != 1:
                raise self._bad("'iso'", f"expected one value, got {dr.width(value)}")
            staged["iso"] = validate_iso(float(np.array(value).ravel()[0]), f"{self.describe()} parameter 'iso'")
        if "to_world" in new:
            staged["to_world"] = transform_matrix(new["to_world"], f"{self.describe()} parameter 'to_world'")
        if any(name in new for name in CLIP_PARAMS):
            staged["clip"] = self._stage_clip()
        self._stage_own(new, staged)
        return staged

    def _stage_clip(self) -> dict:
        clip = {}
        for kind, (a, b) in (("plane", ("clip_point", "clip_normal")), ("box", ("clip_min", "clip_max"))):
            va, vb = (_vector3(self._params[n]) for n in (a, b))
            off_a, off_b = (bool(np.all(np.isnan(v))) for v in (va, vb))
            if off_a != off_b:
                raise self._bad(f"'{a}', '{b}'", "go together: both NaN (no cut) or neither")
            clip[kind] = None if off_a else (va, vb)
            try:  # each pair alone first, so that the message names the pair at fault
                clipping.cut_regions(**{kind: clip[kind]}, kernel_to_space=self._kernel_to_object)
            except ValueError as exc:
                raise self._bad(f"'{a}', '{b}'", str(exc)) from None
        # kernel_to_object does not depend on to_world: a staged to_world changes nothing here
        clip["data"] = clipping.cut_regions(clip["plane"], clip["box"], self._kernel_to_object)
        return clip

    def _stage_own(self, new: dict, staged: dict) -> None:
        """Validate (and build) the changes of ``OWN_PARAMS`` into ``staged``."""

    def _commit(self, staged: dict) -> None:
        """Apply validated changes (an isosurface rebuilt by :meth:`_stage_own` replaces the old one)."""
        if "isosurface" in staged:  # built with the staged iso value and cuts
            self.isosurface = staged["isosurface"]
        elif "iso" in staged and staged["iso"] != self.iso:
            self.isosurface.set_iso(staged["iso"])
        if "clip" in staged and "isosurface" not in staged and _same_cuts(staged["clip"], self._clip):
            del staged["clip"]  # e.g. the values restored after a refused update, applied again
        if "clip" in staged:
            self.isosurface.clip = staged["clip"]["data"]
            self._clip = {"plane": staged["clip"]["plane"], "box": staged["clip"]["box"]}
        if "to_world" in staged and not np.array_equal(staged["to_world"], self._to_world_matrix):
            self._to_world_matrix = staged["to_world"]
            self._move(self._to_world_matrix)

    # -- derivatives (hits attached to the AD graph of the scene parameters) ----
    def _moving_params(self) -> bool:
        """Does any parameter that moves the surface track derivatives now? (Checked when a
        kernel is traced: inside ``dr.suspend_grad`` -- primal passes -- it is ``False``.)"""
        return any(name not in NON_DIFFERENTIABLE and dr.grad_enabled(value) for name, value in self._params.items())

    def _kernel_to_world(self) -> mi.Transform4f:
        """Kernel -> world with the derivatives of the ``to_world`` parameter."""
        return mi.Transform4f(self._param("to_world")) @ mi.Transform4f(self._kernel_to_object.astype(np.float32))

    def _field(self, hit, q: mi.Point3f, active) -> tuple[mi.Float, mi.Vector3f]:
        """Field minus iso value, and its gradient, at kernel point ``q`` in the hit's cell,
        differentiable in the parameters offered and in ``q``. Readable at the hits; near
        them (within two cells) after :meth:`prepare_field_near_surface`."""
        raise NotImplementedError

    def prepare_field_near_surface(self) -> None:
        """Make :meth:`_field` readable within two cells of the surface, for searches next
        to the hits (silhouette points); called outside kernels. Nothing to do by default."""

    def _attach(self, si: mi.SurfaceInteraction3f, ray: mi.Ray3f, hit, q0: mi.Point3f, valid: mi.Bool,
                ray_flags) -> mi.SurfaceInteraction3f:
        """Attach ``si`` (the detached hit at kernel point ``q0``) to the parameters' AD graph.

        Implicit differentiation of ``f(p) = iso``: a change of the samples, the iso
        value or the placement moves the surface at the hit, to first order, by
        ``-f g / |g|^2`` along the field gradient ``g``. Following Mitsuba's ray
        flags, the point follows that motion (``FollowShape``) or stays on the ray
        where the moving tangent plane crosses it (the default); the shading normal
        is the gradient of the interpolant at the moving point. Primal values are
        unchanged (``replace_grad``).
        """
        to_world = self._kernel_to_world()
        f, g = self._field(hit, q0, valid)
        g0 = dr.detach(g)
        g2 = dr.squared_norm(g0)
        usable = valid & (g2 > 0) & dr.isfinite(g2)
        motion = dr.select(usable, -f * g0 / dr.select(usable, g2, 1.0), 0.0)
        p_att = to_world @ mi.Point3f(dr.replace_grad(q0, q0 + motion))
        if mi.has_flag(ray_flags, mi.RayFlags.FollowShape):
            t_att = dr.norm(p_att - ray.o) / dr.norm(ray.d)
            p = p_att
        else:
            nd = dr.detach(si.n)
            cosine = dr.dot(nd, ray.d)
            t_att = dr.dot(p_att - ray.o, nd) / dr.select(usable & (cosine != 0), cosine, 1.0)
            p = dr.fma(ray.d, t_att, ray.o)
        _, g_p = self._field(hit, to_world.inverse() @ dr.replace_grad(si.p, p), valid)
        # (si.t and si.p are made last so that they stay leaves of the AD graph: gradients
        # of interior nodes are cleared by a default dr.forward.)
        si.t = dr.select(usable, dr.replace_grad(si.t, t_att), si.t)
        si.p = dr.select(usable, dr.replace_grad(si.p, p), si.p)
        n = dr.normalize(to_world @ mi.Normal3f(dr.select(usable, g_p, mi.Vector3f(0, 0, 1)))) * self._orientation
        si.n = dr.select(usable, dr.replace_grad(si.n, n), si.n)
        si.sh_frame = mi.Frame3f(si.n)
        si.dp_du, si.dp_dv = si.sh_frame.s, si.sh_frame.t
        si.wi = dr.select(valid, si.to_local(-dr.normalize(ray.d)), 0.0)
        return si

    def _interaction(self, ray: mi.Ray3f, hit, q0: mi.Point3f, p, n, prim_index, valid: mi.Bool,
                     ray_flags) -> mi.SurfaceInteraction3f:
        """The interaction of a hit (see :func:`surface_interaction`), attached to the
        derivatives of the parameters unless ``ray_flags`` has ``DetachShape``."""
        si = surface_interaction(self, ray, hit.t, p, n, prim_index, valid)
        if not mi.has_flag(ray_flags, mi.RayFlags.DetachShape) and self._moving_params():
            si = self._attach(si, ray, hit, q0, valid, ray_flags)
        return si


    # -- silhouettes (iso_prb_projective) -----------------------------------------
    def silhouette_point(self, ray: mi.Ray3f, hit, active: mi.Bool) -> SilhouettePoint:
        """The :class:`SilhouettePoint` of ``ray``, which hits this surface at ``hit`` (an
        ``intersect_preliminary`` result) just inside a silhouette. Detached."""
        raise NotImplementedError

    def _kernel_ray(self, ray: mi.Ray3f) -> tuple[mi.Point3f, mi.Vector3f]:
        """``ray`` in kernel coordinates (the parameter t is unchanged: an affine map)."""
        raise NotImplementedError

    def kernel_vector(self, v: mi.Vector3f) -> mi.Vector3f:
        """A world vector (a displacement) in kernel coordinates."""
        return self._kernel_ray(mi.Ray3f(mi.Point3f(0.0), v))[1]

    def _kept_interval(self, o: mi.Point3f, d: mi.Vector3f, t: mi.Float) -> tuple[mi.Float, mi.Float]:
        """The part of the kernel ray ``o + t d`` outside the cut regions that holds ``t``."""
        a0, b0, a1, b1 = clipping.kept_intervals(self.isosurface.clip, o, d, mi.Float(-dr.inf), mi.Float(dr.inf))
        second = (a1 <= b1) & (t > b0)
        return dr.select(second, a1, a0), dr.select(second, b1, b0)

    def _cut_planes(self, q: mi.Point3f) -> list:
        """``(unit normal, signed distance of q)`` of the cut regions' planes (kernel coordinates)."""
        clip = self.isosurface.clip
        planes = []
        if clip.has_plane:
            length = dr.norm(clip.plane_n)
            planes.append((clip.plane_n / length, (dr.dot(clip.plane_n, q) - clip.plane_c) / length))
        if clip.has_box:
            for n, lo, hi in ((clip.box_n0, clip.box_lo.x, clip.box_hi.x), (clip.box_n1, clip.box_lo.y, clip.box_hi.y),
                              (clip.box_n2, clip.box_lo.z, clip.box_hi.z)):
                length = dr.norm(n)
                planes += [(n / length, (dr.dot(n, q) - lo) / length), (n / length, (dr.dot(n, q) - hi) / length)]
        return planes


def surface_interaction(shape: mi.Shape, ray: mi.Ray3f, t, p, n, prim_index, valid) -> mi.SurfaceInteraction3f:
    """The interaction of an isosurface hit: position ``p``, unit normal ``n`` (world),
    frames from the normal (isosurfaces have no UV parameterisation), ``shape``."""
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.t = dr.select(valid, t, dr.inf)
    si.p = p
    si.n = n
    si.sh_frame = mi.Frame3f(n)
    si.dp_du = si.sh_frame.s
    si.dp_dv = si.sh_frame.t
    si.wi = dr.select(valid, si.to_local(-dr.normalize(ray.d)), 0.0)
    si.time = ray.time
    si.wavelengths = ray.wavelengths
    # Mitsuba's primitive index is 32-bit: a 64-bit cell index (grids of more than 2^32 - 1
    # cells) keeps its low 32 bits.
    si.prim_index = dr.select(valid, mi.UInt32(prim_index), 0)
    si.shape = dr.select(valid, mi.ShapePtr(shape), dr.zeros(mi.ShapePtr))
    return si


def iso_shapes(scene: mi.Scene) -> list:
    """The isosurface shapes of ``scene`` (``trilinear`` and ``tetrahedral``), as Python objects:
    the scene's own, then one :class:`~mitsuba_trilinear.plugins.instances.InstancedShape` per
    (``instance``, isosurface shape of its ``shapegroup``) pair. ``ValueError`` for what cannot
    be traced (see :func:`~mitsuba_trilinear.plugins.instances.scene_placements`)."""
    from .instances import InstancedShape, scene_placements  # instances.py imports nothing from here: no cycle

    direct, placed = scene_placements(scene)
    return direct + [
        InstancedShape(shape, instance, transform_matrix(to_world, f"instance {instance.id()!r} parameter 'to_world'"),
                       surface_interaction)
        for shape, instance, to_world in placed
    ]
