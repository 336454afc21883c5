"""Isosurface shapes in a ``shapegroup``, placed by ``instance`` shapes: rendered and traced
as the same shapes placed directly; shapegroups never instanced render nothing; moving an
instance moves its surface; what cannot be traced is refused with a clear message."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear.plugins.base import iso_shapes
from mitsuba_trilinear.plugins.instances import InstancedShape
from mitsuba_trilinear.plugins.integrators import common
from mitsuba_trilinear.scene import integrator_name
from mitsuba_trilinear.tet.build import cube_grid_tets
from tests.helpers.kernels import kernel_hashes

T = mi.ScalarTransform4f
KINDS = ("trilinear", "tetrahedral")


def _sphere_field(n: int) -> np.ndarray:
    """Distance to a sphere's surface (positive inside) on ``[-1, 1]^3``, samples ``[z, y, x]``.
    Off-centre, so that no normal has an exactly zero component: the sign of such a zero,
    which float rounding may give either way, picks Mitsuba's tangent frame."""
    axis = np.linspace(-1.0, 1.0, n)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return 0.7 - np.sqrt((x - 0.07) ** 2 + (y + 0.05) ** 2 + (z - 0.03) ** 2)


VOLUME = mt.Volume(_sphere_field(12), spacing=2 / 11, offset=(-1, -1, -1))
MESH = cube_grid_tets(_sphere_field(7), spacing=(1 / 3,) * 3, offset=(-1, -1, -1))
#: Two placements: a uniform scale, and a rotation with a non-uniform scale (normals
#: then need the inverse transpose).
PLACEMENTS = (T().translate([-0.7, 0.1, 0]).scale(0.45),
              T().translate([0.65, -0.1, 0.2]).rotate([0.3, 1, 0.2], 35).scale([0.5, 0.35, 0.4]))
INTEGRATORS = {
    "iso_path": {"type": "iso_path", "max_depth": 3},
    "iso_direct": {"type": "iso_direct"},
    "iso_aov": {"type": "iso_aov", "aovs": "depth,position,sh_normal,geo_normal,dp_du,albedo,cell"},
}


def _shape(kind: str, **extra) -> dict:
    source = {"data": VOLUME} if kind == "trilinear" else {"mesh": MESH}
    return {"type": kind, **source, "iso": 0.0, "inside": "above", "bsdf": {"type": "diffuse"}, **extra}


def _scene(entries: dict, integrator: dict | None = None) -> mi.Scene:
    return mt.load_dict({
        "type": "scene", "integrator": integrator or INTEGRATORS["iso_aov"],
        # a box filter: no splat reaches two pixels, so renders are reproducible pixel by pixel
        "sensor": {"type": "perspective", "fov": 45, "to_world": T().look_at([0.3, 0.5, 3.2], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 24, "rfilter": {"type": "box"}}},
        "light": {"type": "constant"},
        **entries,
    })


def _instanced(kind: str, placements=PLACEMENTS, integrator: dict | None = None) -> mi.Scene:
    instances = {f"i{k}": {"type": "instance", "group": {"type": "ref", "id": "grp"}, "to_world": m}
                 for k, m in enumerate(placements)}
    return _scene({"grp": {"type": "shapegroup", "blob": _shape(kind)}, **instances}, integrator)


def _placed(kind: str, placements=PLACEMENTS, integrator: dict | None = None) -> mi.Scene:
    return _scene({f"s{k}": _shape(kind, to_world=m) for k, m in enumerate(placements)}, integrator)


def _render(scene: mi.Scene) -> np.ndarray:
    return np.array(mt.render(scene, spp=2, seed=7))


def _assert_same_image(a: np.ndarray, b: np.ndarray) -> None:
    """Equal up to float rounding: the placement maps rays in two steps (instance, shape)
    where a placed shape maps them in one, so hits differ in their last bits."""
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("integrator", INTEGRATORS)
@pytest.mark.parametrize("kind", KINDS)
def test_instances_render_like_placed_shapes(kind, integrator):
    scene = _instanced(kind, integrator=INTEGRATORS[integrator])
    image = _render(scene)
    if integrator == "iso_aov":
        covered = image[..., -1] >= 0  # the last AOV, 'cell': -1 off the isosurfaces
        assert 0.1 < covered.mean() < 0.9
    _assert_same_image(image, _render(_placed(kind, integrator=INTEGRATORS[integrator])))


@pytest.mark.parametrize("integrator", ["iso_path", "iso_direct"])
def test_instances_render_after_the_scene_is_traversed(integrator):
    """``mi.traverse`` makes the shape's parameter objects (its samples among them); the
    loops of a render must not take them in through the placements."""
    scene = _instanced("trilinear", integrator=INTEGRATORS[integrator])
    params = mi.traverse(scene)
    assert "grp.blob.data" in params.keys()
    _assert_same_image(_render(scene), _render(_placed("trilinear", integrator=INTEGRATORS[integrator])))


@pytest.mark.parametrize("kind", KINDS)
def test_intersections_through_an_instance_are_the_placed_shapes(kind):
    scene, placed = _instanced(kind), _placed(kind)
    shapes, placed_shapes = iso_shapes(scene), iso_shapes(placed)
    assert [type(s) for s in shapes] == [InstancedShape, InstancedShape]
    (blob,) = {id(s.shape): s.shape for s in shapes}.values()  # one shape, two placements
    assert blob.shape_id == "blob" and blob.IS_ISOSURFACE
    for shape, placed_shape, instance in zip(shapes, placed_shapes, ("i0", "i1")):
        assert shape.instance.id() == instance
        np.testing.assert_allclose(shape.to_world, placed_shape.to_world, atol=1e-6)

    rng = np.random.default_rng(3)
    o = rng.normal(size=(3000, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-0.9, 0.9, size=o.shape) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a]) for a in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, a]) for a in range(3))))
    got = common.intersect(scene, shapes, ray)
    want = common.intersect(placed, placed_shapes, ray)
    shadow = mi.Ray3f(ray)
    shadow.maxt = 2.5  # some rays end before the surface
    occluded = [common.ray_test(s, found, shadow) for s, found in ((scene, shapes), (placed, placed_shapes))]
    dr.eval(got, want, occluded)  # one kernel
    hit = np.array(want[1])
    assert hit.mean() > 0.1
    np.testing.assert_array_equal(np.array(got[1]), hit)
    for name in ("t", "p", "n"):
        a, b = (np.array(getattr(si, name)).reshape(-1, len(o))[:, hit] for si in (got[0], want[0]))
        np.testing.assert_allclose(a, b, atol=1e-4, err_msg=name)
    si = got[0]
    np.testing.assert_allclose(np.array(si.sh_frame.n)[:, hit], np.array(si.n)[:, hit], atol=1e-6)
    # wi: in the local frame, towards the ray's origin
    np.testing.assert_allclose(np.array(si.to_world(si.wi))[:, hit], -d.T[:, hit], atol=1e-5)
    # the interaction is the grouped shape's (its BSDF scatters), the instance that placed it is recorded
    np.testing.assert_array_equal(np.array(si.shape == mi.ShapePtr(blob)), hit)
    instances = {s.id(): s for s in scene.shapes()}
    on_first = np.array(si.instance == mi.ShapePtr(instances["i0"]))
    on_second = np.array(si.instance == mi.ShapePtr(instances["i1"]))
    np.testing.assert_array_equal(on_first | on_second, hit)
    assert on_first.any() and on_second.any()
    np.testing.assert_array_equal(*(np.array(o) for o in occluded))
    assert 0 < np.array(occluded[0]).sum() < hit.sum()


def test_extra_arguments_reach_the_shapes_interaction(monkeypatch):
    placement = iso_shapes(_instanced("trilinear"))[0]
    seen = {}
    own = placement.shape.compute_interaction

    def spy(ray, hit, active=True, **kwargs):
        seen.update(kwargs)
        return own(ray, hit, active)

    monkeypatch.setattr(placement.shape, "compute_interaction", spy)
    ray = mi.Ray3f(mi.Point3f(-0.7, 0.1, 3), mi.Vector3f(0, 0, -1))
    si = placement.compute_interaction(ray, placement.intersect_preliminary(ray), ray_flags=mi.RayFlags.All)
    assert seen == {"ray_flags": mi.RayFlags.All}
    assert float(si.t[0]) == pytest.approx(3 - 0.45 * (0.7 + 0.03), abs=0.01)  # the front of the first placement


def test_a_shapegroup_never_instanced_renders_nothing():
    alone = _scene({"grp": {"type": "shapegroup", "blob": _shape("trilinear")}})
    assert iso_shapes(alone) == []
    image = _render(alone)
    assert np.all(image[..., :-1] == 0) and np.all(image[..., -1] == -1)  # AOVs of misses; 'cell' last
    one = _scene({"grp": {"type": "shapegroup", "blob": _shape("trilinear")},
                  "unused": {"type": "shapegroup", "other": _shape("tetrahedral")},
                  "i": {"type": "instance", "group": {"type": "ref", "id": "grp"}}})
    (placement,) = iso_shapes(one)
    assert placement.shape_id == "blob"


def test_moving_an_instance_moves_its_surface_without_recompiling():
    scene = _instanced("trilinear")
    params = mi.traverse(scene)
    assert "i1.to_world" in params and "grp.blob.iso" in params
    before = kernel_hashes(lambda: _render(scene))
    moved = T().translate([0.5, 0.2, -0.1]).rotate([1, 0, 0], 20).scale(0.4)
    params["i1.to_world"] = moved
    params.update()
    assert kernel_hashes(lambda: _render(scene)) <= before
    _assert_same_image(_render(scene), _render(_placed("trilinear", (PLACEMENTS[0], moved))))
    # the grouped shape's own parameters change every placement
    params["grp.blob.iso"] = 0.1
    params.update()
    assert all(s.iso == pytest.approx(0.1) for s in iso_shapes(scene))


def test_xml_shapegroup_and_instances(tmp_path):
    np.save(tmp_path / "sphere.npy", VOLUME.values)
    (tmp_path / "scene.xml").write_text("""<scene version="3.0.0">
        <shape type="shapegroup" id="ball">
            <shape type="trilinear" id="surface">
                <string name="filename" value="sphere.npy"/>
                <float name="iso" value="0"/>
                <bsdf type="diffuse"/>
            </shape>
        </shape>
        <shape type="instance" id="left">
            <ref id="ball"/>
            <transform name="to_world"><translate x="-1"/></transform>
        </shape>
        <shape type="instance" id="right">
            <ref id="ball"/>
            <transform name="to_world"><scale value="2"/><translate x="1"/></transform>
        </shape>
    </scene>""")
    scene = mt.load_file(tmp_path / "scene.xml")
    assert integrator_name(scene.integrator()) == "iso_path"  # added: the scene has isosurfaces
    left, right = iso_shapes(scene)
    assert left.shape is right.shape and left.shape_id == "surface"
    np.testing.assert_allclose(left.instance_to_world, np.array(T().translate([-1, 0, 0]).matrix), atol=1e-6)
    np.testing.assert_allclose(right.instance_to_world, np.array(T().translate([1, 0, 0]).scale(2).matrix), atol=1e-6)


def test_a_shape_both_in_the_scene_and_in_a_shapegroup_is_refused():
    scene = _scene({"blob": _shape("trilinear"),
                    "grp": {"type": "shapegroup", "again": {"type": "ref", "id": "blob"}},
                    "i": {"type": "instance", "group": {"type": "ref", "id": "grp"}}})
    message = r"^trilinear shape 'blob': is both a shape of the scene and in shapegroup 'grp'; give it once"
    with pytest.raises(ValueError, match=message):
        iso_shapes(scene)
    with pytest.raises(ValueError, match=message):
        mt.render(scene)


def test_a_singular_instance_transform_is_refused():
    scene = _instanced("trilinear", (PLACEMENTS[0], T().scale([1, 0, 1])))
    with pytest.raises(ValueError, match=r"^instance 'i1' parameter 'to_world': the transform is not invertible"):
        mt.render(scene)
