"""Isosurface shapes in a ``shapegroup``, placed by Mitsuba ``instance`` shapes.

Mitsuba traces an instance by mapping the ray into the shapegroup's space
(Embree), which never reaches Python, so a ``trilinear`` or ``tetrahedral``
shape in a shapegroup would render nothing. :func:`scene_placements` finds
each (instance, isosurface shape of its group) pair, and
:class:`InstancedShape` traces that placement with the interface of the
shapes themselves; :func:`~mitsuba_trilinear.plugins.base.iso_shapes` hands
both the scene's own isosurface shapes and these placements to the
integrators.

What Mitsuba 3.9.1 lets Python see of instancing (found by trying it):

* ``scene.shapes()`` lists the instances (``class_name() == "Instance"``),
  but neither the shapegroups nor the shapes inside them;
* the scene's ``traverse`` hands over every shapegroup as a child object
  (``class_name()`` ``"ShapeGroupPlugin"``), and a shapegroup's ``traverse``
  its shapes -- as the Python objects of this package's shape classes, with
  ``IS_ISOSURFACE`` and every attribute intact;
* an instance's ``traverse`` offers only ``to_world``
  (``mi.traverse(instance)["to_world"]``, in the scene's parameters
  ``<instance id>.to_world``), not its shapegroup. The group's id appears only
  in the instance's description (``str(instance)``: ``shapegroup = ShapeGroup[ name =
  "<id>" ...``), so instances are matched to groups by that id (a shapegroup
  must be a scene child with an id for an instance to refer to it, and ids
  are unique in XML and dict scenes); what cannot be matched is refused;
* Mitsuba itself refuses nested instancing (an instance or a shapegroup in a
  shapegroup) and a shapegroup defined inside an instance, at load; Mitsuba 3
  has no animated transforms.

This module imports nothing from :mod:`.base`, which imports it (lazily, in
``iso_shapes``): base's helpers come in as arguments, so there is no import
cycle.
"""

from __future__ import annotations

import re
from typing import Callable

import drjit as dr
import mitsuba as mi
import numpy as np

from .placement import opaque_affine

#: The shapegroup's id in an instance's description, ``str(instance)`` (Mitsuba 3.9).
_GROUP_ID = re.compile(r'shapegroup = ShapeGroup\[\s*name = "([^"]*)"')


def _is_iso(obj) -> bool:
    return getattr(obj, "IS_ISOSURFACE", False)


def _is_shapegroup(obj) -> bool:
    return isinstance(obj, mi.Shape) and obj.class_name().startswith("ShapeGroup")


class _Children(mi.TraversalCallback):
    """Collects the objects a ``traverse`` hands over (values are skipped)."""

    def __init__(self, node: mi.Object) -> None:
        super().__init__()
        self.objects: list = []
        node.traverse(self)

    def put(self, name, value, flags, cpptype=None) -> None:
        if isinstance(value, mi.Object):
            self.objects.append(value)


def _name(obj) -> str:
    return obj.id() or "<unnamed>"


def scene_placements(scene: mi.Scene) -> tuple[list, list[tuple[object, mi.Shape, mi.Transform4f]]]:
    """The isosurface shapes of ``scene`` itself, and ``(shape, instance, to_world)`` for
    each isosurface shape of each instanced shapegroup (``to_world``: the instance's, in
    effect now). A shapegroup that no instance places contributes nothing, as in Mitsuba.

    ``ValueError`` (one line, naming the shape or instance) for what cannot be traced:
    a shape both in the scene and in a shapegroup, or an instance whose shapegroup
    cannot be told apart when that may hold isosurface shapes.
    """
    shapes = scene.shapes()
    direct = [s for s in shapes if _is_iso(s)]
    groups = [(g, [s for s in _Children(g).objects if _is_iso(s)])
              for g in _Children(scene).objects if _is_shapegroup(g)]
    if not any(members for _, members in groups):
        return direct, []  # no isosurface shape is instanced: instances are Mitsuba's alone
    for group, members in groups:
        for shape in members:
            if any(shape is s for s in direct):
                raise ValueError(f"{shape.describe()}: is both a shape of the scene and in shapegroup "
                                 f"{_name(group)!r}; give it once (an instance without to_world places it as is)")
    placed = []
    for instance in shapes:
        if instance.class_name() == "Instance":
            to_world = mi.traverse(instance)["to_world"]
            placed += [(shape, instance, to_world) for shape in _group_members(instance, groups)]
    return direct, placed


def _group_members(instance: mi.Shape, groups: list) -> list:
    """The isosurface shapes of the shapegroup that ``instance`` places (``groups``:
    ``(shapegroup, its isosurface shapes)`` of the scene)."""
    describe = f"instance {_name(instance)!r}"
    match = _GROUP_ID.search(str(instance))
    if match is None:
        raise ValueError(f"{describe}: cannot tell which shapegroup it places (Mitsuba {mi.__version__} "
                         "describes instances otherwise), so its isosurface shapes cannot be traced")
    found = [members for group, members in groups if group.id() == match.group(1)]
    if not found:
        raise ValueError(f"{describe}: its shapegroup {match.group(1)!r} is not among the scene's shapegroups, "
                         "so its isosurface shapes cannot be traced")
    if len(found) > 1 and any(found):
        raise ValueError(f"{describe}: several shapegroups have the id {match.group(1)!r}; give them distinct ids")
    return found[0]


class InstancedShape:
    """One placement of an isosurface shape by an ``instance``: the shape's ray queries
    (``intersect_preliminary``, ``ray_test``, ``compute_interaction``) in world space.

    Rays are mapped into the shapegroup's space by the inverse of the instance's
    ``to_world`` (affine, so the ray parameter ``t`` is unchanged); interactions come
    back with ``p`` mapped by ``to_world``, normals by its inverse transpose, the frames
    rebuilt from the normal, ``si.shape`` the isosurface shape (its BSDF scatters) and
    ``si.instance`` the instance, as Mitsuba's instances set them. Other attributes
    (``iso``, ``set_iso``, ``shape_id``, ``isosurface``, ``inside``, ...) are the
    shape's: changing them changes every placement of the shape. The instance's
    ``to_world`` is read as a value: gradients with respect to it are not tracked.
    """

    def __init__(self, shape, instance: mi.Shape, to_world: np.ndarray,
                 interaction: Callable[..., mi.SurfaceInteraction3f]) -> None:
        """``to_world``: the instance's 4x4 matrix, float64, validated by the caller
        (finite, affine, invertible in float32); ``interaction``: builds the interaction
        of a world-space hit (:func:`~mitsuba_trilinear.plugins.base.surface_interaction`)."""
        self.shape = shape
        self.instance = instance
        self.instance_to_world = to_world
        self._interaction = interaction
        # As the trilinear shape does (see .placement): translation first, then the linear map.
        self._linear, self._inverse, self._offset = opaque_affine(to_world)

    def __getattr__(self, name: str):
        # Only called for names not found on the placement: the shape's own attributes,
        # but not Python's protocols nor drjit's: drjit traverses loop state through
        # ``_traverse_1_cb_rw``, and the shape's would hand it the shape's own arrays (once
        # ``mi.traverse`` has made them, a render's loops then took their size).
        if name == "shape" or name.startswith("__") or name.startswith("_traverse"):
            raise AttributeError(name)  # ("shape": not set yet, e.g. while unpickling)
        return getattr(self.shape, name)

    def describe(self) -> str:
        """``<kind> shape '<id>' placed by instance '<id>'``, the prefix of messages."""
        return f"{self.shape.describe()} placed by instance {_name(self.instance)!r}"

    @property
    def to_world(self) -> np.ndarray:
        """4x4 shape object -> world matrix (the instance's ``to_world`` after the shape's)."""
        return self.instance_to_world @ self.shape.to_world

    def to_string(self) -> str:
        return f"InstancedShape[{self.shape.to_string()}, instance={_name(self.instance)!r}]"

    def _local_ray(self, ray: mi.Ray3f) -> mi.Ray3f:
        o = mi.Point3f(self._inverse @ mi.Vector3f(ray.o - self._offset))
        return mi.Ray3f(o, self._inverse @ ray.d, ray.maxt, ray.time, ray.wavelengths)

    def intersect_preliminary(self, ray: mi.Ray3f, active: mi.Bool = True):
        """The shape's first crossing with ``0 <= t <= ray.maxt`` (``t`` in units of ``ray.d``)."""
        return self.shape.intersect_preliminary(self._local_ray(ray), active)

    def hit_type(self) -> type:
        """The type :meth:`intersect_preliminary` returns: the shape's."""
        return self.shape.hit_type()

    def ray_test(self, ray: mi.Ray3f, active: mi.Bool = True) -> mi.Bool:
        """Does the ray cross the placed surface with ``0 <= t <= ray.maxt``?"""
        return self.shape.ray_test(self._local_ray(ray), active)

    def compute_interaction(self, ray: mi.Ray3f, hit, active: mi.Bool = True, **kwargs) -> mi.SurfaceInteraction3f:
        """World-space interaction at ``hit`` (from :meth:`intersect_preliminary` with this
        ray); extra keyword arguments go to the shape's ``compute_interaction``."""
        valid = mi.Bool(active) & hit.is_valid()
        local = self.shape.compute_interaction(self._local_ray(ray), hit, active, **kwargs)
        p = self._linear @ mi.Vector3f(local.p) + self._offset
        n = dr.normalize(self._linear @ mi.Normal3f(local.n))  # the inverse transpose of to_world
        si = self._interaction(self.shape, ray, local.t, p, n, local.prim_index, valid)
        si.instance = dr.select(valid, mi.ShapePtr(self.instance), dr.zeros(mi.ShapePtr))
        return si
