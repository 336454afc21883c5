"""What the isosurface shape plugins share: a stand-in ``mi.Mesh`` and the glue around it.

Mitsuba 3.9 lets Python derive shapes only from ``mi.Mesh``, and its C++
integrators never call Python intersection code. An isosurface shape is
therefore a mesh of 8 vertices at the corners of its bounding box (so that it
counts in the scene's bounds) with one degenerate face (so that Embree never
hits it); the package's integrators find it with :func:`iso_shapes` and call
its ``intersect_preliminary`` / ``ray_test`` / ``compute_interaction``.

This module is re-imported for every newly selected variant (see
:mod:`mitsuba_trilinear.plugins`), before the shapes that derive from it.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..hits import NORMALS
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


class IsosurfaceShape(mi.Mesh):
    """Base of the ``trilinear`` and ``tetrahedral`` shapes: the stand-in mesh, the
    iso value, the side that is inside, the cut regions, and the interaction of a hit."""

    IS_ISOSURFACE = True  # how iso_shapes() recognises the package's shapes
    KIND = "isosurface"  # the plugin name, for messages

    def __init__(self, props: mi.Properties, corners: np.ndarray, isosurface, shape_id: str, inside: str,
                 kernel_to_object: np.ndarray, clip: dict | None = None) -> None:
        """``corners``: (8, 3) world positions of the bounding-box corners; ``isosurface``:
        the :class:`~mitsuba_trilinear.grid.isosurface.Isosurface` or
        :class:`~mitsuba_trilinear.tet.isosurface.TetIsosurface` it intersects;
        ``kernel_to_object``: 4x4 map from its kernel coordinates to object space;
        ``clip``: cut regions of :func:`clip_props`."""
        super().__init__(self.KIND, 8, 1, props)
        # Mitsuba's scene optimisation merges meshes of equal BSDFs into one plain mesh, which
        # would replace this shape (and hide the isosurface); meshes with attributes are kept.
        self.add_attribute("face_isosurface", 1, [1.0])
        self.isosurface = isosurface
        self.shape_id = shape_id
        self.inside = inside
        self._orientation = -1.0 if inside == "above" else 1.0  # normal = orientation * grad f
        self._kernel_to_object = kernel_to_object
        params = mi.traverse(self)
        params["vertex_positions"] = mi.Float(np.asarray(corners, dtype=np.float32).ravel())
        params["faces"] = mi.UInt32([0, 0, 0])
        params.update()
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

    def set_clip(self, plane: tuple | None = None, box: tuple | None = None) -> None:
        """Cut regions in object space (see ``clip_point`` / ``clip_min``); ``None`` removes;
        the next render shows them."""
        self.isosurface.set_clip(plane, box, kernel_to_space=self._kernel_to_object)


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
    si.prim_index = dr.select(valid, prim_index, 0)
    si.shape = dr.select(valid, mi.ShapePtr(shape), dr.zeros(mi.ShapePtr))
    return si


def iso_shapes(scene: mi.Scene) -> list:
    """The isosurface shapes of ``scene`` (``trilinear`` and ``tetrahedral``), as Python objects."""
    return [s for s in scene.shapes() if getattr(s, "IS_ISOSURFACE", False)]
