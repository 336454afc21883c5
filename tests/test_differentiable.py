"""Derivatives through isosurface hits (issue 11): ray flags at the interaction,
``iso_prb`` primal and its gradients against finite differences."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from tests.helpers import derivatives as dv

H = float(np.sqrt(0.5))
#: f = (y + z - 1) / sqrt(2) on the unit cube, samples [z, y, x]: the diagonal plane y + z = 1.
PLANE = np.array([-H, -H, 0, 0, 0, 0, H, H], dtype=np.float32).reshape(2, 2, 2)


def _plane_scene(kind: str) -> mi.Scene:
    if kind == "trilinear":
        shape = {"type": "trilinear", "data": PLANE, "iso": 0.0, "inside": "below"}
    else:
        shape = {"type": "tetrahedral", "mesh": mt.cube_grid_tets(PLANE), "iso": 0.0, "inside": "below"}
    return mt.load_dict({"type": "scene", "s": shape})


def _trace(scene: mi.Scene, flags) -> mi.SurfaceInteraction3f:
    shape = mt.iso_shapes(scene)[0]
    ray = mi.Ray3f(mi.Point3f(0.5, 0.5, 2.0), mi.Vector3f(0, 0, -1))
    return shape.compute_interaction(ray, shape.intersect_preliminary(ray), True, flags)


def _move(params, kind: str, what: str, theta):
    """Move the plane by ``theta`` along +y: by ``to_world``, by the samples or by the iso value."""
    if what == "to_world":
        params["s.to_world"] = mi.Transform4f().translate(mi.Vector3f(0, 1, 0) * theta)
    elif what == "data":
        key = "s.data" if kind == "trilinear" else "s.values"
        params[key] = type(params[key])(dr.detach(params[key])) - H * theta
    else:
        params["s.iso"] = mi.Float(0.0) + H * theta
    params.update()


@pytest.mark.parametrize("kind", ["trilinear", "tetrahedral"])
@pytest.mark.parametrize("what", ["to_world", "data", "iso"])
def test_interaction_follows_ray_flags(kind, what):
    # The plane y + z = 1 moves up (+y) at unit speed; a ray comes down the z axis at x = y = 0.5.
    scene = _plane_scene(kind)
    params = mi.traverse(scene)
    expected = {
        mi.RayFlags.All | mi.RayFlags.DetachShape: (0.0, [0, 0, 0]),  # no derivative from the shape
        mi.RayFlags.All: (-1.0, [0, 0, 1]),  # stays on the ray: the hit comes 1 closer
        # follows the surface: with the placement, or along the normal for a changed field
        mi.RayFlags.All | mi.RayFlags.FollowShape: (None, [0, 1, 0] if what == "to_world" else [0, 0.5, 0.5]),
    }
    for flags, (dt, dp) in expected.items():
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        _move(params, kind, what, theta)
        si = _trace(scene, flags)
        assert np.allclose(np.array(si.p).ravel(), [0.5, 0.5, 0.5], atol=1e-5)
        dr.forward(theta, dr.ADFlag.ClearNone)
        if dt is not None:
            assert np.allclose(dr.grad(si.t), dt, atol=1e-5), (flags, dr.grad(si.t))
        assert np.allclose(np.array(dr.grad(si.p)).ravel(), dp, atol=1e-5), (flags, dr.grad(si.p))
        assert np.allclose(np.array(dr.grad(si.n)).ravel(), 0.0, atol=1e-5)  # a plane does not turn
        _move(params, kind, what, mi.Float(0.0))


def test_normal_turns_with_the_samples():
    # Raising one edge of the plane's samples tilts it: the normal's derivative is the one
    # of the normalised interpolant gradient (central difference of the primal normal).
    scene = _plane_scene("trilinear")
    params = mi.traverse(scene)
    tilt = np.zeros_like(PLANE)
    tilt[:, :, 1] = 1.0  # samples at x = 1
    normals = []
    for eps in (1e-3, -1e-3):
        params["s.data"] = mi.TensorXf(PLANE + eps * tilt)
        params.update()
        normals.append(np.array(_trace(scene, mi.RayFlags.All).n).ravel())
    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    params["s.data"] = mi.TensorXf(PLANE) + theta * mi.TensorXf(tilt)
    params.update()
    si = _trace(scene, mi.RayFlags.All)
    dr.forward(theta, dr.ADFlag.ClearNone)
    fd = (normals[0] - normals[1]) / 2e-3
    assert np.abs(fd).max() > 0.1
    assert np.allclose(np.array(dr.grad(si.n)).ravel(), fd, atol=2e-3)


def test_iso_prb_primal_is_iso_path():
    # Same estimator, same samples: the primal images agree to float rounding.
    path = mt.load_dict(dv.interior_scene({"type": "iso_path", "max_depth": 3}))
    prb = mt.load_dict(dv.interior_scene({"type": "iso_prb", "max_depth": 3}))
    a, b = (np.array(mi.render(s, spp=8, seed=3)) for s in (path, prb))
    assert a.mean() > 0.05
    assert np.abs(a - b).max() <= 1e-5 * max(1.0, np.abs(a).max())


@pytest.mark.parametrize("move, eps", [
    (dv.iso_move("sheet"), 1e-2),
    (dv.data_move("sheet", 0.5 + 0.5 * dv.smooth_direction((24, 24, 24), seed=4)), 2e-2),
    (dv.translation_move("sheet", (0.3, 0.2, 1.0)), 1e-2),
    (dv.albedo_move("sheet"), 1e-2),
    (dv.Move("light.intensity.value", lambda base, theta: base + theta), 1e-2),
], ids=["iso", "data", "to_world", "albedo", "light"])
def test_iso_prb_matches_finite_differences_inside_the_surface(move, eps):
    # Every pixel sees the sheet, lit by a point light; no visibility changes.
    load = lambda: mt.load_dict(dv.interior_scene({"type": "iso_prb", "max_depth": 2}))  # noqa: E731
    r = dv.directional_derivatives(load, move, eps, spp=16)
    assert abs(r["fd"]) > 10.0  # the loss does move
    for mode in ("forward", "backward"):
        assert abs(r[mode] - r["fd"]) <= 0.05 * abs(r["fd"]), (mode, r)


def test_iso_prb_replays_bounces():
    # A sheet lit by a sky alone, moved as a whole: the image does not change (up to the
    # sky's occlusion at the borders), and the replay of 3 bounces must not invent a gradient.
    def load():
        d = dv.interior_scene({"type": "iso_prb", "max_depth": 4})
        del d["light"]
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}
        return mt.load_dict(d)

    r = dv.directional_derivatives(load, dv.iso_move("sheet"), 1e-2, spp=16, modes=("backward",))
    scale = dv.loss_weights(16).numpy().sum()  # the loss's size: weights times radiance ~1
    # Both sides are noisy at this level (the primal's bounce directions turn with the normal
    # at the moved hit, the replay's are fixed): a wrong replay term gives ~ +-scale.
    assert abs(r["fd"]) < 0.02 * scale
    assert abs(r["backward"] - r["fd"]) < 0.02 * scale, r


def test_tetrahedral_values_have_derivatives():
    # The sheet as a tet mesh (6 tets per cube of the same samples): same test as the grid's.
    def load():
        d = dv.interior_scene({"type": "iso_prb", "max_depth": 2})
        sheet = d.pop("sheet")
        d["tets"] = {"type": "tetrahedral", "mesh": mt.cube_grid_tets(sheet["data"], spacing=1 / 23), "iso": 0.0,
                     "inside": "below", "bsdf": sheet["bsdf"]}
        return mt.load_dict(d)

    direction = (0.5 + 0.5 * dv.smooth_direction((24, 24, 24), seed=4)).ravel()
    move = dv.Move("tets.values", lambda base, theta: base + theta * mi.Float(direction))
    r = dv.directional_derivatives(load, move, 2e-2, spp=16, modes=("forward",))
    assert abs(r["fd"]) > 10.0
    assert abs(r["forward"] - r["fd"]) <= 0.05 * abs(r["fd"]), r


def test_derivatives_flow_through_instances():
    # The plane in a shapegroup, placed by an instance 2 up in y: its iso value moves the
    # hit as for the plane placed directly (the ray comes down at y = 2.5).
    scene = mt.load_dict({
        "type": "scene",
        "group": {"type": "shapegroup", "s": {"type": "trilinear", "data": PLANE, "iso": 0.0, "inside": "below"}},
        "placed": {"type": "instance", "shape": {"type": "ref", "id": "group"},
                   "to_world": mi.ScalarTransform4f().translate([0, 2, 0])},
    })
    params = mi.traverse(scene)
    (shape,) = mt.iso_shapes(scene)
    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    params["group.s.iso"] = mi.Float(0.0) + H * theta
    params.update()
    ray = mi.Ray3f(mi.Point3f(0.5, 2.5, 2.0), mi.Vector3f(0, 0, -1))
    si = shape.compute_interaction(ray, shape.intersect_preliminary(ray), True, ray_flags=mi.RayFlags.All)
    dr.forward(theta, dr.ADFlag.ClearNone)
    assert np.allclose(np.array(si.p).ravel(), [0.5, 2.5, 0.5], atol=1e-5)
    assert np.allclose(dr.grad(si.t), -1.0, atol=1e-5)
    assert np.allclose(np.array(dr.grad(si.p)).ravel(), [0, 0, 1], atol=1e-5)


def test_an_empty_scene_hit_has_the_types_of_the_shapes_queries():
    """``common.no_hit`` (the path replay's loop state before its first query) holds, per
    isosurface shape (direct, tetrahedral, instanced), zeros of the type its query returns."""
    from mitsuba_trilinear.plugins.integrators import common

    scene = mt.load_dict({
        "type": "scene",
        "grid": {"type": "trilinear", "data": PLANE, "iso": 0.0},
        "tets": {"type": "tetrahedral", "mesh": mt.cube_grid_tets(PLANE), "iso": 0.0,
                 "to_world": mi.ScalarTransform4f().translate([3, 0, 0])},
        "group": {"type": "shapegroup", "s": {"type": "trilinear", "data": PLANE, "iso": 0.0}},
        "placed": {"type": "instance", "shape": {"type": "ref", "id": "group"},
                   "to_world": mi.ScalarTransform4f().translate([0, 3, 0])},
    })
    shapes = mt.iso_shapes(scene)
    ray = mi.Ray3f(mi.Point3f(0.5, 0.5, 2.0), mi.Vector3f(0, 0, -1))
    empty = common.no_hit(shapes)
    assert len(empty.shapes) == len(shapes) == 3 and int(empty.winner[0]) == 0 and not empty.scene.is_valid()[0]
    for shape, hit in zip(shapes, empty.shapes):
        assert type(hit) is type(shape.intersect_preliminary(ray))
        assert float(hit.t[0]) == 0.0
