"""The ``trilinear`` shape plugin: parameters, placement, errors."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear import data
from mitsuba_trilinear.io.formats import write_vol
from mitsuba_trilinear.plugins.base import iso_shapes
from mitsuba_trilinear.plugins.trilinear import TrilinearShape



def _to_world(vol: mt.Volume) -> mi.ScalarTransform4f:
    return mi.ScalarTransform4f().translate(list(vol.offset)).scale(list(vol.extent))


def _rays(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-0.7, 0.7, size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _shape_hits(shape: TrilinearShape, o, d):
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a]) for a in range(3))), mi.Vector3f(*(mi.Float(d[:, a]) for a in range(3))))
    hit = shape.intersect_preliminary(ray)
    si = shape.compute_interaction(ray, hit)
    dr.eval(hit, si)
    return np.array(hit.t), np.array(si.n).T, np.array(si.p).T


def test_shape_matches_isosurface_api():
    vol = mt.Volume(data.blobs("tetrahedron", 24).values, spacing=(0.1, 0.08, 0.09), offset=(-1.1, -0.9, -1.0))
    iso = 0.35
    scene = mt.load_dict({
        "type": "scene",
        "integrator": {"type": "iso_path"},
        "blob": {"type": "trilinear", "data": mi.TensorXf(vol.values), "iso": iso, "to_world": _to_world(vol)},
    })
    (shape,) = iso_shapes(scene)
    o, d = _rays()
    t, n, p = _shape_hits(shape, o, d)
    ref = mt.Isosurface(vol, iso).intersect(o, d)
    assert ref.hit.sum() > 300
    np.testing.assert_array_equal(np.isfinite(t), ref.hit)
    np.testing.assert_allclose(t[ref.hit], ref.t[ref.hit], rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(n[ref.hit], ref.normal[ref.hit], atol=1e-3)
    # The interaction's position lies on the ray at t.
    np.testing.assert_allclose(p[ref.hit], o[ref.hit] + t[ref.hit, None] * d[ref.hit], atol=1e-4)
    # The box corners are the mesh vertices, so the scene's bounding box holds the volume.
    bbox = scene.bbox()
    np.testing.assert_allclose([bbox.min, bbox.max], [vol.offset, np.add(vol.offset, vol.extent)], atol=1e-5)


def test_xml_filename_npy_and_vol(tmp_path):
    vol = data.blobs("cube", 16)
    np.save(tmp_path / "blobs.npy", vol.values)
    write_vol(tmp_path / "blobs.vol", vol)
    o, d = _rays(500, seed=1)
    results = []
    for name in ("blobs.npy", "blobs.vol"):
        xml = f"""<scene version="3.0.0">
            <integrator type="iso_path"/>
            <shape type="trilinear" id="s">
                <string name="filename" value="{name}"/>
                <float name="iso" value="0.4"/>
                <transform name="to_world"><scale value="2"/><translate value="-1, -1, -1"/></transform>
                <bsdf type="diffuse"/>
            </shape>
        </scene>"""
        (tmp_path / "scene.xml").write_text(xml)
        scene = mt.load_file(tmp_path / "scene.xml")
        (shape,) = iso_shapes(scene)
        assert shape.iso == pytest.approx(0.4)
        results.append(_shape_hits(shape, o, d)[0])
    np.testing.assert_array_equal(results[0], results[1])
    ref = mt.Isosurface(vol, 0.4).intersect(o, d)
    np.testing.assert_allclose(results[0][ref.hit], ref.t[ref.hit], rtol=2e-5, atol=2e-5)
    assert np.isfinite(results[0]).sum() == ref.hit.sum() > 50


def test_inside_flips_normals_and_set_iso():
    vol = data.blobs("cube", 16)
    common = {"type": "trilinear", "data": mi.TensorXf(vol.values), "iso": 0.4, "to_world": _to_world(vol)}
    above = mi.load_dict(common)
    below = mi.load_dict({**common, "data": mi.TensorXf(-vol.values), "iso": -0.4, "inside": "below"})
    o, d = _rays(500, seed=2)
    t_a, n_a, _ = _shape_hits(above, o, d)
    t_b, n_b, _ = _shape_hits(below, o, d)
    hit = np.isfinite(t_a)
    np.testing.assert_array_equal(hit, np.isfinite(t_b))
    np.testing.assert_allclose(n_a[hit], n_b[hit], atol=1e-5)
    # Outward: normals face the incoming rays.
    assert np.all(np.sum(n_a[hit] * d[hit], axis=1) < 1e-3)

    above.set_iso(0.6)
    t_new, _, _ = _shape_hits(above, o, d)
    fresh = mt.Isosurface(vol, 0.6).intersect(o, d)
    np.testing.assert_allclose(t_new[fresh.hit], fresh.t[fresh.hit], rtol=2e-5, atol=2e-5)
    assert np.array_equal(np.isfinite(t_new), fresh.hit)
    with pytest.raises(ValueError, match="parameter 'iso': expected a finite number"):
        above.set_iso(np.nan)


def test_smooth_normals_option():
    vol = data.blobs("cube", 24)
    shape = mi.load_dict({"type": "trilinear", "data": mi.TensorXf(vol.values), "iso": 0.4,
                          "to_world": _to_world(vol), "normals": "smooth"})
    o, d = _rays(500, seed=3)
    t, n, _ = _shape_hits(shape, o, d)
    ref = mt.Isosurface(vol, 0.4, normals="smooth").intersect(o, d)
    hit = ref.hit
    np.testing.assert_allclose(n[hit], ref.normal[hit], atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(n[hit], axis=1), 1, atol=1e-5)


@pytest.mark.parametrize(
    "params, message",
    [
        ({}, "give exactly one of 'filename', 'data' or 'dataset'"),
        ({"data": "X", "filename": "a.npy", "iso": 0}, r"give exactly one of 'filename', 'data' or 'dataset' \(got filename, data\)"),
        ({"data": "X", "iso": 0, "placement": "world"}, "'placement' must be one of unit, volume, got 'world'"),
        ({"data": "X", "iso": 0, "clip_point": mi.ScalarPoint3f(0, 0, 0)}, "'clip_point' and 'clip_normal' go together"),
        ({"data": "X", "iso": 0, "clip_point": mi.ScalarPoint3f(0, 0, 0), "clip_normal": mi.ScalarVector3f(0, 0, 0)},
         "clip normal: must not be zero"),
        ({"data": "X", "iso": 0, "clip_min": mi.ScalarPoint3f(0, 0, 0), "clip_max": mi.ScalarPoint3f(1, -1, 1)},
         r"clip box: minimum \[0.0, 0.0, 0.0\] must be below maximum"),
        ({"data": "X"}, "parameter 'iso' is required"),
        ({"data": "X", "iso": 0, "normals": "flat"}, "'normals' must be one of analytic, smooth, got 'flat'"),
        ({"data": "X", "iso": 0, "inside": "out"}, "'inside' must be one of above, below"),
        ({"data": "X", "iso": 0, "depth": 40}, "depth: expected an integer in \\[1, 22\\]"),
        ({"data": "X", "iso": 0, "method": "magic"}, "method: expected one of interval"),
        ({"data": "X", "iso": 0, "emitter": {"type": "area"}}, "cannot be an emitter"),
        ({"data": mi.TensorXf(np.zeros((3, 3, 3, 2), np.float32)), "iso": 0}, "has 2 channels, expected 1"),
        ({"data": mi.TensorXf(np.zeros((3, 3), np.float32)), "iso": 0}, "expected a 3-D array"),
        ({"filename": "does_not_exist.npy", "iso": 0}, "does_not_exist.npy: no such file"),
    ],
)
def test_shape_errors(params, message):
    params = {k: (mi.TensorXf(np.zeros((3, 3, 3), np.float32)) if isinstance(v, str) and v == "X" else v)
              for k, v in params.items()}
    with pytest.raises(Exception, match=message):
        mi.load_dict({"type": "trilinear", **params})


def test_set_iso_rerenders_without_reload_or_recompile():
    from mitsuba_trilinear.examples import demo

    scene = mt.load_dict(demo.paper_scene("cube", 0.6, res=32, spp=2))
    (shape,) = iso_shapes(scene)
    mt.render(scene, spp=2)
    shape.set_iso(0.25)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        changed = np.array(mt.render(scene, spp=2))
        history = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert history and all(k["cache_hit"] for k in history), "a new iso value must reuse the compiled kernels"
    fresh = np.array(mt.render(mt.load_dict(demo.paper_scene("cube", 0.25, res=32, spp=2)), spp=2))
    np.testing.assert_allclose(changed, fresh, atol=1e-5)


@pytest.mark.parametrize("method", ["interval", "march"])
def test_ray_test_is_occlusion_by_any_crossing(method):
    """``ray_test`` (any-hit) is true exactly where the first-hit query with the
    same ``maxt`` finds a crossing, for windows that end just before or just
    after the first crossing."""
    vol = mt.Volume(data.blobs("cube", 33).values, spacing=0.06, offset=(-0.96, -0.96, -0.96))
    scene = mt.load_dict({
        "type": "scene",
        "blob": {"type": "trilinear", "data": mi.TensorXf(vol.values), "iso": 0.25, "to_world": _to_world(vol),
                 "method": method},
    })
    (shape,) = iso_shapes(scene)
    o, d = _rays(6000, seed=3)
    first = mt.Isosurface(vol, 0.25, method=method).intersect(o, d)
    assert first.hit.sum() > 1000
    rng = np.random.default_rng(4)
    t_first = np.where(first.hit, first.t, 10.0)
    maxt = t_first * np.where(rng.random(o.shape[0]) < 0.5, 0.999, 1.001)
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a]) for a in range(3))), mi.Vector3f(*(mi.Float(d[:, a]) for a in range(3))))
    ray.maxt = mi.Float(maxt.astype(np.float32))
    occluded = np.array(shape.ray_test(ray))
    windowed = mt.Isosurface(vol, 0.25, method=method).intersect(o, d, tmax=maxt.astype(np.float32))
    np.testing.assert_array_equal(occluded, windowed.hit)
    if method == "interval":  # exact: the window decides
        np.testing.assert_array_equal(occluded, first.hit & (first.t <= maxt.astype(np.float32)))
        assert 0.3 < occluded[first.hit].mean() < 0.7


def test_xml_loader_options_raw_and_npz(tmp_path):
    vol = data.blobs("cube", 16)
    (tmp_path / "blobs.raw").write_bytes(vol.values.astype(">f4").tobytes())
    np.savez(tmp_path / "blobs.npz", other=np.zeros((2, 2, 2)), density=vol.values)
    o, d = _rays(500, seed=2)
    ref = mt.Isosurface(vol, 0.4).intersect(o, d)
    shapes = {
        "blobs.raw": '<string name="dims" value="16, 16, 16"/><string name="dtype" value="float32"/>'
                     '<string name="byte_order" value="big"/>',
        "blobs.npz": '<string name="key" value="density"/>',
    }
    for name, extra in shapes.items():
        xml = f"""<scene version="3.0.0">
            <integrator type="iso_path"/>
            <shape type="trilinear" id="s">
                <string name="filename" value="{name}"/>{extra}
                <float name="iso" value="0.4"/>
                <transform name="to_world"><scale value="2"/><translate value="-1, -1, -1"/></transform>
            </shape>
        </scene>"""
        (tmp_path / "scene.xml").write_text(xml)
        (shape,) = iso_shapes(mt.load_file(tmp_path / "scene.xml"))
        t = _shape_hits(shape, o, d)[0]
        np.testing.assert_array_equal(np.isfinite(t), ref.hit)
    bad = '<string name="filename" value="blobs.raw"/><string name="dims" value="16, 16"/><string name="dtype" value="float32"/>'
    (tmp_path / "bad.xml").write_text(f'<scene version="3.0.0"><shape type="trilinear" id="s">{bad}'
                                      '<float name="iso" value="0.4"/></shape></scene>')
    with pytest.raises(Exception, match="trilinear shape .*dims: expected three integers 'nx, ny, nz', got '16, 16'"):
        mt.load_file(tmp_path / "bad.xml")
    with pytest.raises(Exception, match="key: loader options need 'filename'"):
        mt.load_dict({"type": "scene", "s": {"type": "trilinear", "data": mi.TensorXf(vol.values), "iso": 0.4,
                                             "key": "density"}})


def test_shapes_with_equal_bsdfs_are_not_merged_away(mt, tmp_path):
    """Mitsuba's scene optimisation merges meshes of equal BSDFs into one plain mesh; the
    isosurface shapes (stand-in meshes to it) must survive it, from dicts, XML and plain Mitsuba."""
    vol = mt.data.blobs("cube", 12)

    def shapes(data):
        return {"type": "scene",
                "a": {"type": "trilinear", "data": data, "iso": 0.3, "bsdf": {"type": "diffuse"}},
                "b": {"type": "trilinear", "data": data, "iso": 0.5, "bsdf": {"type": "diffuse"}},
                "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"}}}

    def ids(scene):
        return sorted(s.shape_id for s in mt.iso_shapes(scene))

    assert ids(mt.load_dict(shapes(vol.values))) == ["a", "b"]
    assert ids(mi.load_dict(shapes(mi.TensorXf(vol.values.astype(np.float32))))) == ["a", "b"]
    np.save(tmp_path / "blobs.npy", vol.values)
    xml = "".join(f'<shape type="trilinear" id="{name}"><string name="filename" value="blobs.npy"/>'
                  f'<float name="iso" value="{iso}"/><bsdf type="diffuse"/></shape>'
                  for name, iso in (("a", 0.3), ("b", 0.5)))
    (tmp_path / "two.xml").write_text(f'<scene version="3.0.0">{xml}</scene>')
    assert ids(mt.load_file(tmp_path / "two.xml")) == ["a", "b"]
