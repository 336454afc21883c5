"""Scene parameters of the isosurface shapes: ``mi.traverse`` lists them, ``params.update()``
applies them (equal to a freshly loaded scene), and bad values leave the scene as it was."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear import data
from mitsuba_trilinear.plugins.base import iso_shapes
from mitsuba_trilinear.tet.build import cube_grid_tets
from mitsuba_trilinear.tet.mesh import TetMesh
from tests.helpers.kernels import kernel_hashes
from tests.helpers.scenes import blob_scene

STAND_IN = ("faces", "vertex_positions", "vertex_normals", "vertex_texcoords")
VALUES = data.blobs("cube", 16).values.astype(np.float32)
MOVED = np.array([[1.2, 0.1, 0.0, -0.2], [0.0, 0.9, 0.2, 0.1], [0.1, 0.0, 1.1, -0.1], [0, 0, 0, 1]], dtype=np.float32)


def _scene(iso: float = 0.4, values: np.ndarray = VALUES, to_world: np.ndarray | None = None,
           shape: dict | None = None, **extra) -> mi.Scene:
    """A trilinear shape ``blob`` (``extra``: more of its properties), or ``shape`` instead."""
    if shape is None:
        shape = {"type": "trilinear", "data": mi.TensorXf(values), "iso": iso, "bsdf": {"type": "diffuse"}, **extra}
        if to_world is not None:
            shape["to_world"] = mi.ScalarTransform4f(to_world)
    return blob_scene(shape)


def _render(scene: mi.Scene) -> np.ndarray:
    return np.array(mt.render(scene, spp=4, seed=3))


def _renders_without_recompiling(scene: mi.Scene, update) -> None:
    """``update()`` changes ``scene``; the render after it runs the kernels of the render before."""
    before = kernel_hashes(lambda: _render(scene))
    update()
    assert kernel_hashes(lambda: _render(scene)) <= before


def test_trilinear_parameters_are_listed():
    scene = _scene(clip_point=[0.5, 0.5, 0.5], clip_normal=[1, 0, 0])
    params = mi.traverse(scene)
    keys = [k for k in params.keys() if k.startswith("blob.")]
    for name in ("iso", "data", "to_world", "clip_point", "clip_normal", "clip_min", "clip_max",
                 "bsdf.reflectance.value"):
        assert f"blob.{name}" in keys
    assert not any(k.endswith(name) for k in keys for name in STAND_IN)
    assert isinstance(params["blob.iso"], mi.Float) and dr.width(params["blob.iso"]) == 1
    assert float(params["blob.iso"][0]) == pytest.approx(0.4)
    tensor = params["blob.data"]
    assert isinstance(tensor, mi.TensorXf) and tuple(tensor.shape) == VALUES.shape
    np.testing.assert_array_equal(np.array(tensor), VALUES)
    np.testing.assert_array_equal(np.array(params["blob.clip_normal"]).ravel(), [1, 0, 0])
    # no box: NaN corners
    assert np.all(np.isnan(np.array(params["blob.clip_min"]))) and np.all(np.isnan(np.array(params["blob.clip_max"])))


def test_trilinear_iso_update_equals_a_fresh_scene_without_recompiling():
    scene = _scene(0.4)
    before = _render(scene)
    params = mi.traverse(scene)
    params["blob.iso"] = 0.3
    _renders_without_recompiling(scene, params.update)
    assert iso_shapes(scene)[0].iso == pytest.approx(0.3)
    after = _render(scene)
    assert not np.array_equal(after, before)
    np.testing.assert_array_equal(after, _render(_scene(0.3)))


def test_trilinear_data_update_equals_a_fresh_scene_without_recompiling():
    scene = _scene()
    new = np.ascontiguousarray(VALUES[::-1, :, ::-1]) * np.float32(1.1)
    params = mi.traverse(scene)
    params["blob.data"] = mi.TensorXf(new)
    _renders_without_recompiling(scene, params.update)
    np.testing.assert_array_equal(_render(scene), _render(_scene(values=new)))
    np.testing.assert_array_equal(np.array(mi.traverse(scene)["blob.data"]), new)


def test_trilinear_to_world_update_moves_surface_and_bbox():
    scene = _scene()
    params = mi.traverse(scene)
    params["blob.to_world"] = mi.Transform4f(MOVED)
    _renders_without_recompiling(scene, params.update)
    fresh = _scene(to_world=MOVED)
    bbox, ref = scene.bbox(), fresh.bbox()
    np.testing.assert_array_equal([bbox.min, bbox.max], [ref.min, ref.max])
    np.testing.assert_array_equal(_render(scene), _render(fresh))


def test_trilinear_clip_and_bsdf_updates():
    scene = _scene()
    params = mi.traverse(scene)
    params["blob.clip_point"] = mi.Point3f(0.5, 0.5, 0.5)
    params["blob.clip_normal"] = mi.Vector3f(0, 0, 1)
    params["blob.clip_min"] = mi.Point3f(-1, -1, -1)
    params["blob.clip_max"] = mi.Point3f(0.4, 0.5, 2)
    params["blob.bsdf.reflectance.value"] = 0.25
    params.update()
    fresh = _scene(clip_point=[0.5, 0.5, 0.5], clip_normal=[0, 0, 1], clip_min=[-1, -1, -1], clip_max=[0.4, 0.5, 2],
                   bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.25}})
    np.testing.assert_array_equal(_render(scene), _render(fresh))
    # NaN removes a cut
    params["blob.clip_point"] = mi.Point3f(dr.nan)
    params["blob.clip_normal"] = mi.Vector3f(dr.nan)
    params["blob.clip_min"] = mi.Point3f(dr.nan)
    params["blob.clip_max"] = mi.Point3f(dr.nan)
    params["blob.bsdf.reflectance.value"] = 0.5
    params.update()
    np.testing.assert_array_equal(_render(scene), _render(_scene()))


@pytest.mark.parametrize("name, value, message", [
    ("data", mi.TensorXf(np.zeros((3, 3), np.float32)),
     r"^trilinear shape 'blob' parameter 'data': expected shape \(nz, ny, nx\) = \(16, 16, 16\), got \(3, 3\)$"),
    ("data", mi.TensorXf(np.zeros((16, 16, 15), np.float32)), r"parameter 'data': expected shape"),
    ("iso", mi.Float(dr.nan), r"^trilinear shape 'blob' parameter 'iso': expected a finite number, got nan$"),
    ("to_world", mi.Transform4f().scale([1, 0, 1]), r"^trilinear shape 'blob' parameter 'to_world': .*not invertible"),
    ("clip_normal", {"clip_point": mi.Point3f(0.5, 0.5, 0.5), "clip_normal": mi.Vector3f(0, 0, 0)},
     r"^trilinear shape 'blob' parameter 'clip_point', 'clip_normal': clip normal: must not be zero$"),
    ("clip_min", mi.Point3f(0, 0, 0), r"^trilinear shape 'blob' parameter 'clip_min', 'clip_max': go together"),
])
def test_trilinear_bad_update_is_refused_and_changes_nothing(name, value, message):
    scene = _scene()
    before = _render(scene)
    bbox = scene.bbox()
    params = mi.traverse(scene)
    params["blob.iso"] = 0.3 if name != "iso" else params["blob.iso"]  # a good change in the same update
    for key, v in (value if isinstance(value, dict) else {name: value}).items():
        params[f"blob.{key}"] = v
    with pytest.raises(ValueError, match=message) as info:
        params.update()
    assert "\n" not in str(info.value)
    np.testing.assert_array_equal(_render(scene), before)
    assert scene.bbox() == bbox
    assert _shape_params(scene) == _shape_params(_scene())  # the parameters show the state in effect
    # Mitsuba still holds the keys as changed: the next update re-applies the restored values
    params.update()
    np.testing.assert_array_equal(_render(scene), before)


def _shape_params(scene: mi.Scene) -> dict[str, list]:
    """The values of the shape's own parameters (NaN as None), comparable with ``==``."""
    out = {}
    for key, value in mi.traverse(scene).items():
        if key.startswith("blob.") and not key.startswith("blob.bsdf"):
            arr = np.array(value.matrix if isinstance(value, mi.Transform4f) else value, dtype=np.float64)
            out[key] = [None if np.isnan(x) else x for x in arr.ravel()]
    return out


# -- tetrahedral ---------------------------------------------------------------
TET_MESH = cube_grid_tets(data.blobs("cube", 8).values, spacing=(1 / 7, 1 / 7, 1 / 7))


def _tet_scene(iso: float = 0.4, values: np.ndarray | None = None, to_world: np.ndarray | None = None) -> mi.Scene:
    mesh = TET_MESH if values is None else TetMesh(TET_MESH.points, TET_MESH.tets, values)
    scene = {"type": "tetrahedral", "mesh": mesh, "iso": iso, "bsdf": {"type": "diffuse"}}
    if to_world is not None:
        scene["to_world"] = mi.ScalarTransform4f(to_world)
    return _scene(shape=scene)


def test_tetrahedral_parameters_are_listed():
    params = mi.traverse(_tet_scene())
    keys = [k for k in params.keys() if k.startswith("blob.")]
    for name in ("iso", "values", "to_world", "clip_point", "clip_normal", "clip_min", "clip_max",
                 "bsdf.reflectance.value"):
        assert f"blob.{name}" in keys
    assert not any(k.endswith(name) for k in keys for name in STAND_IN)
    values = params["blob.values"]
    assert isinstance(values, mi.Float) and dr.width(values) == TET_MESH.num_points
    np.testing.assert_array_equal(np.array(values), TET_MESH.values.astype(np.float32))


def test_tetrahedral_updates_equal_a_fresh_scene():
    scene = _tet_scene()
    params = mi.traverse(scene)
    params["blob.iso"] = 0.3
    # not asserted without recompiling: a new iso value builds a new Embree scene of the
    # active region's boundary, which the walk's kernel is compiled with (TetIsosurface.set_iso)
    params.update()
    np.testing.assert_array_equal(_render(scene), _render(_tet_scene(0.3)))
    params["blob.to_world"] = mi.Transform4f(MOVED)
    _renders_without_recompiling(scene, params.update)
    np.testing.assert_array_equal(_render(scene), _render(_tet_scene(0.3, to_world=MOVED)))
    new = (TET_MESH.values[::-1] * 1.1).astype(np.float32)
    params["blob.values"] = mi.Float(new)
    params.update()
    fresh = _tet_scene(0.3, new, MOVED)
    assert scene.bbox() == fresh.bbox()
    np.testing.assert_array_equal(_render(scene), _render(fresh))


@pytest.mark.parametrize("name, value, message", [
    ("values", mi.Float(1.0, 2.0), r"^tetrahedral shape 'blob' parameter 'values': expected \d+ values .*got 2$"),
    ("iso", mi.Float(dr.nan), r"^tetrahedral shape 'blob' parameter 'iso': expected a finite number, got nan$"),
    ("to_world", mi.Transform4f().scale([0, 0, 0]), r"^tetrahedral shape 'blob' parameter 'to_world': "),
])
def test_tetrahedral_bad_update_is_refused_and_changes_nothing(name, value, message):
    scene = _tet_scene()
    before = _render(scene)
    params = mi.traverse(scene)
    params[f"blob.{name}"] = value
    with pytest.raises(ValueError, match=message):
        params.update()
    np.testing.assert_array_equal(_render(scene), before)


def test_python_api_changes_show_in_the_parameters():
    scene = _scene()
    params = mi.traverse(scene)
    (shape,) = iso_shapes(scene)
    shape.set_iso(0.35)
    shape.set_clip(box=([0, 0, 0], [0.5, 0.5, 0.5]))
    for p in (params, mi.traverse(scene)):
        assert float(p["blob.iso"][0]) == pytest.approx(0.35)
        np.testing.assert_array_equal(np.array(p["blob.clip_max"]).ravel(), [0.5, 0.5, 0.5])
        assert np.all(np.isnan(np.array(p["blob.clip_normal"])))


def test_new_data_leaves_shapes_sharing_the_volume_alone():
    vol = mt.Volume(VALUES)
    # optimize=False: Mitsuba's loader would merge two stand-ins of equal BSDFs into one plain mesh
    scene = mt.load_dict({"type": "scene", "a": {"type": "trilinear", "data": vol, "iso": 0.4},
                          "b": {"type": "trilinear", "data": vol, "iso": 0.4}}, optimize=False)
    params = mi.traverse(scene)
    params["a.data"] = mi.TensorXf(VALUES * np.float32(2))
    params.update()
    a, b = sorted(iso_shapes(scene), key=lambda s: s.shape_id)
    np.testing.assert_array_equal(a.isosurface.volume.values, VALUES * np.float32(2))
    assert b.isosurface.volume is vol
    # the placement (a Volume's own) is kept
    np.testing.assert_array_equal(a.isosurface.volume.grid_to_world, vol.grid_to_world)


@pytest.mark.parametrize("kind", ["trilinear", "tetrahedral"])
def test_singular_to_world_at_load_names_the_parameter(kind):
    source = {"data": mi.TensorXf(VALUES)} if kind == "trilinear" else {"mesh": TET_MESH}
    shear = np.eye(4)
    shear[:2, :2] = [[1, 1], [1, 1 + 1e-9]]  # singular once rounded to float32
    for matrix in (np.diag([1.0, 0.0, 1.0, 1.0]), shear):
        # (Mitsuba's loader re-raises a plugin's ValueError as a RuntimeError with its message)
        with pytest.raises(Exception, match=rf"ValueError: {kind} shape 's' parameter 'to_world': .*not invertible"):
            mt.load_dict({"type": "scene", "s": {"type": kind, "iso": 0.4, **source,
                                                 "to_world": mi.ScalarTransform4f(matrix.astype(np.float32))}})
    # wildly different but exact scales are fine
    mt.load_dict({"type": "scene", "s": {"type": kind, "iso": 0.4, **source,
                                         "to_world": mi.ScalarTransform4f().scale([1e-4, 1, 1e4])}})
