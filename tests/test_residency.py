"""Sparse residency and native sample types: only the bricks the iso values need are stored,
in the samples' own type, read slab by slab from memory-mapped files; the hits do not change."""

from __future__ import annotations

import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear.grid import accel, layout
from mitsuba_trilinear.io import formats, mapped
from mitsuba_trilinear.plugins.base import iso_shapes


def _rays(rng, n=3000):
    """Rays from a sphere around the unit cube through random points inside it."""
    target = rng.uniform(-0.8, 0.8, (n, 3))
    origin = rng.normal(size=(n, 3))
    origin = 3.0 * origin / np.linalg.norm(origin, axis=1, keepdims=True)
    return origin, target - origin


@pytest.fixture(scope="module")
def blobs():
    return mt.data.blobs("cube", 64)


def _volume(blobs):
    return mt.Volume(blobs.values, spacing=blobs.spacing, offset=blobs.offset)  # a Volume of its own: its own store


def test_iso_stores_only_the_bricks_it_needs_and_hits_do_not_change(blobs, rng):
    o, d = _rays(rng)
    every = mt.Isosurface(_volume(blobs), 0.25, iso_range="all")
    only = mt.Isosurface(_volume(blobs), 0.25, iso_range="iso")
    assert only.stored_bricks == only.occupied_bricks < every.stored_bricks // 2
    assert only.sample_bytes == 4 * layout.record_stride(4) * only.stored_bricks
    a, b = every.intersect(o, d), only.intersect(o, d)
    assert np.isfinite(a.t).sum() > 500
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.normal, b.normal)
    # a value outside what is stored reads the samples again, and is as a fresh build
    only.set_iso(0.6)
    fresh = mt.Isosurface(_volume(blobs), 0.6, iso_range="all")
    np.testing.assert_array_equal(only.intersect(o, d).t, fresh.intersect(o, d).t)


def test_a_declared_range_serves_later_values_without_storing_again(blobs, rng):
    o, d = _rays(rng, 500)
    surf = mt.Isosurface(_volume(blobs), 0.3, iso_range=(0.2, 0.5))
    pool = surf._pool
    for iso in (0.2, 0.41, 0.5):
        surf.set_iso(iso)
        assert surf._pool is pool
        np.testing.assert_array_equal(surf.intersect(o, d).t,
                                      mt.Isosurface(_volume(blobs), iso, iso_range="all").intersect(o, d).t)
    surf.set_iso(0.7)
    assert surf._pool is not pool and surf.stored_bricks > pool.count


def test_isosurfaces_of_one_volume_share_one_store(blobs, rng):
    o, d = _rays(rng, 500)
    vol = _volume(blobs)
    low = mt.Isosurface(vol, 0.2, iso_range="iso")
    high = mt.Isosurface(vol, 0.6, iso_range="iso")  # needs bricks that low did not store
    assert low.grid.values.index == high.grid.values.index  # low was told and moved over
    for surf, iso in ((low, 0.2), (high, 0.6)):
        np.testing.assert_array_equal(surf.intersect(o, d).t,
                                      mt.Isosurface(_volume(blobs), iso, iso_range="all").intersect(o, d).t)


def test_large_volumes_store_by_iso_value_by_default(blobs, monkeypatch):
    from mitsuba_trilinear.grid import samples

    monkeypatch.setattr(samples, "ALL_BRICKS_SAMPLES", 1000)
    surf = mt.Isosurface(_volume(blobs), 0.25)
    assert surf.stored_bricks == surf.occupied_bricks


def test_numpy_data_of_a_scene_dict_keep_their_type_uncopied(rng):
    import mitsuba as mi

    values = np.round(mt.data.blobs("cube", 24).values * 1000).astype(np.uint16)
    shape = {"type": "trilinear", "data": values, "iso": 250.0}
    scene = mt.load_dict({"type": "scene", "a": shape, "b": dict(shape)})  # equal entries: still two shapes
    shapes = iso_shapes(scene)
    assert len(shapes) == 2 and shapes[0] is not shapes[1]
    for s in shapes:
        assert np.shares_memory(s.isosurface.volume.values, values)  # no copy, let alone a float32 one
        assert s.isosurface.grid.dtype == "uint16"
    # the same surface as the float32 tensor that plain mi.load_dict takes
    plain = mt.load_dict({"type": "scene", "a": {**shape, "data": mi.TensorXf(values.astype(np.float32))}})
    assert iso_shapes(plain)[0].isosurface.grid.dtype == "float32"
    o, d = _rays(rng, 2000)
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    t = [np.array(iso_shapes(sc)[0].intersect_preliminary(ray).t) for sc in (scene, plain)]
    assert np.isfinite(t[0]).sum() > 200
    np.testing.assert_array_equal(np.isfinite(t[0]), np.isfinite(t[1]))
    np.testing.assert_allclose(t[0][np.isfinite(t[0])], t[1][np.isfinite(t[1])], rtol=1e-5)


@pytest.mark.parametrize("macrocell, kind", [(1, "float32"), (4, "uint16")])
def test_the_field_near_the_surface_is_read_from_the_stored_bricks(blobs, rng, macrocell, kind):
    import mitsuba as mi

    values, iso = blobs.values, 0.25
    if kind == "uint16":
        values, iso = np.round(blobs.values * 1000).astype(np.uint16), 250
    surf = mt.Isosurface(mt.Volume(values), iso, iso_range="iso", macrocell=macrocell)
    nz, ny, nx = values.shape
    cells = np.stack([rng.integers(0, n - 1, 20000) for n in (nx, ny, nz)], axis=1)  # (i, j, k)
    local = rng.uniform(-0.5, 1.5, (cells.shape[0], 3)).astype(np.float32)  # also the polynomial beyond its cell

    def field():
        value, gradient = surf.field_kernel(mi.Vector3i(*cells.T.astype(np.int32)), mi.Vector3f(*local.T))
        return np.array(value), np.array(gradient).T

    # Reference: the interpolant of the raw samples minus iso, and its gradient, in float64.
    i, j, k = cells.T
    c = np.stack([values[k + dz, j + dy, i + dx].astype(np.float64) - iso
                  for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], axis=1)  # bit order x | y << 1 | z << 2
    u, v, w = local.astype(np.float64).T

    reference = _trilinear_at(c, u, v, w, 0, 0.0)
    h = 1e-3  # linear along each axis: central differences are exact up to float64 rounding
    ref_gradient = np.stack([(_trilinear_at(c, u, v, w, axis, h) - _trilinear_at(c, u, v, w, axis, -h)) / (2 * h)
                             for axis in range(3)], axis=1)
    # Cells whose corners bracket the iso value (every hit's), and those within two cells of one.
    corners = np.stack([values[dz:nz - 1 + dz, dy:ny - 1 + dy, dx:nx - 1 + dx].astype(np.float64) - iso
                        for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
    bracket = (corners.min(axis=0) <= 0) & (corners.max(axis=0) >= 0)
    at_hits = bracket[k, j, i]
    near = _grown(bracket, surf.NEAR_FIELD_CELLS)[k, j, i]
    assert at_hits.sum() > 100 and (near & ~at_hits).sum() > 100 and (~near).sum() > 100
    scale = np.abs(reference).max()

    value, gradient = field()  # at first: the cells of hits (from the occupied bricks' words)
    np.testing.assert_allclose(value[at_hits], reference[at_hits], rtol=0, atol=1e-5 * scale)
    assert np.isnan(value[~near]).any()  # not stored: no value
    stored_before = surf.stored_bricks
    surf.keep_field_near_surface()
    assert stored_before < surf.stored_bricks < np.prod(accel.brick_shape(surf.volume.resolution, macrocell))
    value, gradient = field()
    np.testing.assert_allclose(value[near], reference[near], rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(gradient[near], ref_gradient[near], rtol=0, atol=1e-4 * scale)
    # and for a later iso value (its own neighbourhood)
    surf.set_iso(iso * 1.2)
    assert surf.stored_bricks > surf.occupied_bricks


def _grown(mask, radius):
    """``mask`` with every cell within ``radius`` (Chebyshev) of a true one also true."""
    padded = np.pad(mask, radius)
    out = np.zeros_like(mask)
    nz, ny, nx = mask.shape
    for dz in range(2 * radius + 1):
        for dy in range(2 * radius + 1):
            for dx in range(2 * radius + 1):
                out |= padded[dz:dz + nz, dy:dy + ny, dx:dx + nx]
    return out


def _trilinear_at(c, u, v, w, axis, step):
    """The trilinear interpolant of corners ``c`` at ``(u, v, w)`` moved by ``step`` along ``axis``."""
    u, v, w = (q + step if a == axis else q for a, q in enumerate((u, v, w)))
    x = [c[:, 2 * e] * (1 - u) + c[:, 2 * e + 1] * u for e in range(4)]
    return (x[0] * (1 - v) + x[1] * v) * (1 - w) + (x[2] * (1 - v) + x[3] * v) * w


@pytest.mark.parametrize("dtype", ["uint8", "int8", "uint16", "int16", "float16"])
def test_native_types_stay_native_and_hit_like_float32(dtype, rng):
    scale = {"uint8": 200, "int8": 100, "uint16": 60000, "int16": 30000, "float16": 1.0}[dtype]
    values = (mt.data.blobs("cube", 40).values * scale).astype(dtype)
    vol = mt.Volume(values, spacing=2 / 39, offset=(-1, -1, -1))
    assert vol.values.dtype == np.dtype(dtype)
    iso = 0.25 * scale + 0.5
    surf = mt.Isosurface(vol, iso)
    assert surf.grid.dtype == dtype
    assert surf.sample_bytes == np.dtype(dtype).itemsize * layout.record_stride(4) * surf.stored_bricks
    wide = mt.Isosurface(values.astype(np.float32), iso, spacing=2 / 39, offset=(-1, -1, -1))
    o, d = _rays(rng)
    a, b = surf.intersect(o, d), wide.intersect(o, d)
    np.testing.assert_array_equal(np.isfinite(a.t), np.isfinite(b.t))
    hit = np.isfinite(a.t)
    assert hit.sum() > 500
    np.testing.assert_allclose(a.t[hit], b.t[hit], atol=2e-5)


def test_bool_and_wide_types():
    assert mt.Volume(np.zeros((2, 2, 2), bool)).values.dtype == np.uint8
    for dtype in ("int32", "uint32", "int64", "float64"):
        assert mt.Volume(np.zeros((2, 2, 2), dtype)).values.dtype == np.float64
    big = mt.Volume(np.zeros((2, 2, 2), ">u2"))
    assert big.values.dtype == np.dtype("uint16") and big.values.dtype.isnative


@pytest.mark.parametrize("suffix", [".raw", ".npy", ".nii"])
def test_large_files_are_memory_mapped_and_read_in_slabs(suffix, tmp_path, monkeypatch, rng):
    monkeypatch.setattr(formats, "MAP_BYTES", 0)  # map every file here
    values = (mt.data.blobs("cube", 33).values * 1000).astype(np.uint16)
    path = tmp_path / f"scan{suffix}"
    placement = {"spacing": 2 / 32, "offset": (-1, -1, -1)}
    if suffix == ".raw":
        values.tofile(path)
        vol = mt.load_volume(path, dims=(33, 33, 33), dtype="uint16", **placement)
    elif suffix == ".npy":
        np.save(path, values)
        vol = mt.load_volume(path, **placement)
    else:
        import nibabel

        affine = np.diag([2 / 32, 2 / 32, 2 / 32, 1.0])
        affine[:3, 3] = -1
        img = nibabel.Nifti1Image(np.asfortranarray(values.transpose(2, 1, 0)), affine)
        img.header.set_slope_inter(1, 0)
        nibabel.save(img, str(path))
        vol = mt.load_volume(path)
    assert vol.values.dtype == np.uint16 and mapped.mapping(vol.values) is not None
    np.testing.assert_array_equal(vol.values, values)
    lo, hi = accel.brick_ranges(vol.values, 4)
    np.testing.assert_array_equal((lo, hi), accel.brick_ranges(np.array(values), 4))
    o, d = _rays(rng, 500)
    got = mt.Isosurface(vol, 250.5).intersect(o, d).t
    assert np.isfinite(got).sum() > 100
    np.testing.assert_array_equal(got, mt.Isosurface(np.array(values), 250.5, spacing=vol.spacing,
                                                     offset=vol.offset).intersect(o, d).t)


def test_small_files_are_read():
    assert formats.MAP_BYTES >= 1 << 20  # a test file rewritten in place cannot change a Volume


@pytest.mark.parametrize("cores", [1, 2, 3])
def test_slabs_cover_every_brick_once_and_overlap_by_a_row(cores, monkeypatch):
    monkeypatch.setattr(mapped, "usable_cores", lambda: cores)
    values = np.arange(11 * 2 * 2).reshape(11, 2, 2)
    got = {}

    def work(z0, slab):
        assert slab.base is not None  # a view, not a copy
        got[z0] = list(slab[:, 0, 0] // 4)

    mapped.for_each_slab(values, 5, 4, work)
    assert got == {0: [0, 1, 2, 3, 4], 4: [4, 5, 6, 7, 8], 8: [8, 9, 10]}
    got.clear()
    mapped.for_each_slab(values, 5, 4, work, only=[2])
    assert list(got) == [8]


def test_a_failing_slab_is_raised(monkeypatch):
    monkeypatch.setattr(mapped, "usable_cores", lambda: 2)

    def work(z0, slab):
        if z0 == 4:
            raise RuntimeError("slab 4")

    with pytest.raises(RuntimeError, match="slab 4"):
        mapped.for_each_slab(np.zeros((11, 2, 2)), 5, 4, work)


@pytest.mark.parametrize("value, message", [
    ("some", "iso_range: expected \\(lo, hi\\), 'iso' or 'all', got 'some'"),
    ((1.0,), "iso_range: expected \\(lo, hi\\)"),
    ((0.5, 0.2), "iso_range: expected finite lo <= hi, got \\(0.5, 0.2\\)"),
    ((0.0, np.nan), "iso_range: expected finite lo <= hi"),
])
def test_bad_iso_range(blobs, value, message):
    with pytest.raises(ValueError, match=message):
        mt.Isosurface(blobs, 0.25, iso_range=value)


@pytest.mark.parametrize("given, options", [
    ("0.2, 0.5", (0.2, 0.5)), ("0.2 0.5", (0.2, 0.5)), ("iso", "iso"), ("all", "all"),
])
def test_shape_iso_range_property(given, options):
    import mitsuba as mi

    values = mt.data.blobs("cube", 16).values
    shape = mi.load_dict({"type": "trilinear", "data": mi.TensorXf(values), "iso": 0.3, "iso_range": given})
    assert shape.isosurface.options["iso_range"] == options
    pool = shape.isosurface._pool
    shape.set_iso(0.45)  # in the range (or every brick stored): nothing is stored again
    assert (shape.isosurface._pool is pool) == (options != "iso")
    # "iso": the new value's bricks are stored (here the same ones: their records are kept)
    assert shape.isosurface._pool.samples is pool.samples


@pytest.mark.parametrize("given, message", [
    ("0.5, 0.2", r"trilinear shape 'blob': iso_range: expected finite lo <= hi, got \(0\.5, 0\.2\)"),
    ("some", r"trilinear shape 'blob': iso_range: expected \(lo, hi\), 'iso' or 'all', got 'some'"),
    ("0.1, 0.2, 0.3", r"trilinear shape 'blob': iso_range: expected \(lo, hi\), 'iso' or 'all', got \(0\.1, 0\.2, 0\.3\)"),
])
def test_bad_shape_iso_range_property(given, message):
    import mitsuba as mi

    values = mt.data.blobs("cube", 16).values
    with pytest.raises(Exception, match=message):  # Mitsuba's loader carries the shape's message
        mi.load_dict({"type": "scene", "blob": {"type": "trilinear", "data": mi.TensorXf(values), "iso": 0.3,
                                                "iso_range": given}})


def test_large_volumes_do_not_offer_their_samples_as_a_parameter(monkeypatch):
    import mitsuba as mi

    from mitsuba_trilinear.plugins import trilinear

    values = mt.data.blobs("cube", 16).values
    scene = mt.load_dict({"type": "scene", "blob": {"type": "trilinear", "data": mi.TensorXf(values), "iso": 0.3}})
    assert "blob.data" in mi.traverse(scene)
    monkeypatch.setattr(trilinear, "DATA_PARAM_SAMPLES", values.size - 1)
    scene = mt.load_dict({"type": "scene", "blob": {"type": "trilinear", "data": mi.TensorXf(values), "iso": 0.3}})
    params = mi.traverse(scene)
    assert "blob.data" not in params and "blob.iso" in params  # no float32 copy of a large scan
    params["blob.iso"] = 0.4
    params.update()
    assert iso_shapes(scene)[0].iso == pytest.approx(0.4)
