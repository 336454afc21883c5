"""Placement of volumes in scenes (unit box, file coordinates, oblique axes), one copy of the
data for several shapes, cut regions, and the empty-surface checks."""

from __future__ import annotations

import numpy as np
import pytest

import mitsuba as mi
import mitsuba_trilinear as mt
from mitsuba_trilinear.grid.reference import reference_crossings
from mitsuba_trilinear.volume import EmptySurfaceWarning


def _rays(rng, n, centre, radius, spread=0.6):
    """Rays from a sphere of ``radius`` around ``centre`` towards random points within
    ``spread * radius`` of the centre (per axis)."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = centre + radius * u
    target = centre + rng.uniform(-spread, spread, (n, 3)) * radius
    return o, target - o


def _shape_hits(shape, o, d) -> np.ndarray:
    """t of ``shape.intersect_preliminary`` for world-space numpy rays (inf on a miss)."""
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a].astype(np.float32)) for a in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, a].astype(np.float32)) for a in range(3))))
    return np.array(shape.intersect_preliminary(ray).t)


def _cut_reference(vol, iso, o, d, cut):
    """First crossing (float64 reference) whose point is not in the cut region; ``cut(points)`` -> bool."""
    ref = reference_crossings(vol.values, iso, o, d, vol.spacing, vol.offset)
    t_first = np.full(len(o), np.inf)
    margin = np.zeros(len(o), bool)
    for i, ts in enumerate(ref.crossings_list):
        for t in ts:
            inside, near = cut(o[i] + t * d[i])
            margin[i] |= near
            if not inside:
                t_first[i] = t
                break
    return t_first, margin


def test_cut_plane_and_box_against_the_reference(rng):
    vol = mt.data.blobs("cube", 33)
    iso = 0.25
    p0, normal = np.array([0.1, 0.2, -0.1]), np.array([0.3, 1.0, -0.4])
    lo, hi = np.array([-0.4, -1.5, -0.3]), np.array([0.5, 0.2, 1.5])

    def cut(p):
        s = (p - p0) @ normal / np.linalg.norm(normal)
        box_gap = np.minimum(p - lo, hi - p)
        in_box = np.all(box_gap > 0)
        return (s > 0) or in_box, abs(s) < 1e-3 or (np.all(box_gap > -1e-3) and np.min(np.abs(box_gap)) < 1e-3)

    o, d = _rays(rng, 3000, np.zeros(3), 3.0)
    surf = mt.Isosurface(vol, iso)
    plain = surf.intersect(o, d).t
    surf.set_clip(plane=(p0, normal), box=(lo, hi))
    got = surf.intersect(o, d).t
    want, near = _cut_reference(vol, iso, o, d, cut)
    ok = ~near
    assert ok.sum() > 2900
    np.testing.assert_array_equal(np.isfinite(got[ok]), np.isfinite(want[ok]))
    both = ok & np.isfinite(want)
    np.testing.assert_allclose(got[both], want[both], atol=2e-3)
    changed = np.isfinite(plain) & (np.abs(plain - got) > 1e-2)
    assert changed.sum() > 300  # the cut matters for many rays
    surf.set_clip()
    np.testing.assert_array_equal(surf.intersect(o, d).t, plain)


def test_cut_plane_alone_and_parallel_rays():
    x = np.linspace(-1, 1, 40)
    z, y, xx = np.meshgrid(x, x, x, indexing="ij")
    surf = mt.Isosurface(np.sqrt(xx**2 + y**2 + z**2), 0.8, spacing=2 / 39, offset=(-1, -1, -1))
    surf.set_clip(plane=((0, 0, 0.5), (0, 0, 1)))  # cuts the cap z > 0.5 away
    o = np.array([[0, 0, 5.0], [0.3, 0.2, 0.7], [0.3, 0.2, 0.2], [0, 0, -5]])
    d = np.array([[0, 0, -1.0], [1, 0, 0], [1, 0, 0], [0, 0, 1]])
    t = surf.intersect(o, d).t
    assert t[0] == pytest.approx(5.8, abs=2e-3)  # through the hole to the far side
    assert np.isinf(t[1])  # parallel to the plane, inside the cut
    assert t[2] == pytest.approx(np.sqrt(0.64 - 0.04 - 0.04) - 0.3, abs=5e-3)  # parallel, kept side
    assert t[3] == pytest.approx(4.2, abs=2e-3)


def _nifti(tmp_path, name, data, affine):
    nib = pytest.importorskip("nibabel")
    path = tmp_path / name
    nib.save(nib.Nifti1Image(data, affine), str(path))
    return path


def _oblique_sphere(tmp_path):
    a = 0.5
    affine = np.eye(4)
    affine[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]) @ np.diag([0.8, 0.5, 0.6])
    affine[:3, 3] = (30.0, -20.0, 10.0)
    n = 24
    i, j, k = np.meshgrid(*(np.arange(n),) * 3, indexing="ij")
    world = np.einsum("ab,bijk->aijk", affine[:3, :3], np.stack([i, j, k])) + affine[:3, 3, None, None, None]
    centre = affine[:3, :3] @ np.full(3, 11.5) + affine[:3, 3]
    r = np.sqrt(((world - centre[:, None, None, None]) ** 2).sum(axis=0)).astype(np.float32)
    return _nifti(tmp_path, "tilted.nii.gz", r, affine), centre


def test_shape_placement_follows_the_file(tmp_path, rng):
    """A NIfTI file with an oblique affine sits where the affine puts it; ``placement=unit``
    brings back the unit box."""
    path, centre = _oblique_sphere(tmp_path)
    scene = mt.load_dict({"type": "scene", "s": {"type": "trilinear", "filename": str(path), "iso": 4.0},
                          "u": {"type": "trilinear", "filename": str(path), "iso": 4.0, "placement": "unit"}})
    shapes = {s.shape_id: s for s in mt.iso_shapes(scene)}
    assert shapes["s"].placement == "volume" and shapes["u"].placement == "unit"
    o, d = _rays(rng, 400, centre, 12.0, spread=0.25)
    t = _shape_hits(shapes["s"], o, d)
    want = mt.Isosurface(mt.load_volume(path), 4.0).intersect(o, d).t
    assert np.isfinite(want).sum() > 300
    np.testing.assert_allclose(t, want, atol=1e-3)
    p = o + t[:, None] * d
    np.testing.assert_allclose(np.linalg.norm(p[np.isfinite(t)] - centre, axis=1), 4.0, atol=0.05)  # interpolation error of |p|
    box = shapes["u"].bbox()
    np.testing.assert_allclose([box.min, box.max], [[0, 0, 0], [1, 1, 1]], atol=1e-6)


def test_shape_cut_regions_in_object_space(rng):
    """Unit placement: a cut given in the unit box equals the same cut in the volume's world."""
    vol = mt.data.blobs("tetrahedron", 33)  # world [-1, 1]^3 = 2 u - 1
    p_u, n_u = np.array([0.5, 0.6, 0.5]), np.array([0.0, 1.0, 0.2])
    lo_u, hi_u = np.array([0.2, 0.0, 0.45]), np.array([0.6, 0.55, 1.0])
    scene = mt.load_dict({"type": "scene", "s": {
        "type": "trilinear", "data": vol.values, "iso": 0.3,
        "clip_point": mi.ScalarPoint3f(*p_u), "clip_normal": mi.ScalarVector3f(*n_u),
        "clip_min": mi.ScalarPoint3f(*lo_u), "clip_max": mi.ScalarPoint3f(*hi_u)}})
    (shape,) = mt.iso_shapes(scene)
    o_u, d_u = _rays(rng, 2000, np.full(3, 0.5), 1.5)
    surf = mt.Isosurface(vol, 0.3)
    surf.set_clip(plane=(2 * p_u - 1, n_u), box=(2 * lo_u - 1, 2 * hi_u - 1))
    want = surf.intersect(2 * o_u - 1, 2 * d_u).t
    got = _shape_hits(shape, o_u, d_u)
    agree = (np.isinf(got) & np.isinf(want)) | (np.abs(got - want) < 1e-3)
    assert agree.mean() > 0.998
    shape.set_clip()  # removed: the full surface again
    plain = mt.Isosurface(vol, 0.3).intersect(2 * o_u - 1, 2 * d_u).t
    agree = (np.isinf(_shape_hits(shape, o_u, d_u)) & np.isinf(plain)) | (np.abs(_shape_hits(shape, o_u, d_u) - plain) < 1e-3)
    assert agree.mean() > 0.998 and np.sum(np.abs(np.nan_to_num(plain - want, posinf=9, neginf=9)) > 1e-2) > 100


def test_shapes_of_one_file_share_one_copy(tmp_path, rng):
    vol = mt.data.blobs("cube", 24)
    np.save(tmp_path / "v.npy", vol.values)
    xml = f"""<scene version="3.0.0">
        <shape type="trilinear" id="outer"><string name="filename" value="{tmp_path / 'v.npy'}"/>
            <float name="iso" value="0.2"/><bsdf type="thindielectric"/></shape>
        <shape type="trilinear" id="inner"><string name="filename" value="{tmp_path / 'v.npy'}"/>
            <float name="iso" value="0.6"/><string name="normals" value="smooth"/></shape>
        <shape type="trilinear" id="other"><string name="filename" value="{tmp_path / 'v.npy'}"/>
            <float name="iso" value="0.6"/><integer name="macrocell" value="2"/></shape>
    </scene>"""
    scene = mt.load_string(xml)
    outer, inner, other = sorted(mt.iso_shapes(scene), key=lambda s: ["outer", "inner", "other"].index(s.shape_id))
    assert outer.isosurface.volume is inner.isosurface.volume is other.isosurface.volume
    # one device copy per brick size (the stored records are bricks with their aprons)
    assert outer.isosurface.grid.values.index == inner.isosurface.grid.values.index
    assert other.isosurface._shared is outer.isosurface._shared and other.isosurface.grid.brick == 2
    assert not outer.isosurface.volume.values.flags.writeable
    o, d = _rays(rng, 500, np.full(3, 0.5), 1.5)
    for shape, iso, options in ((outer, 0.2, {}), (inner, 0.6, {"normals": "smooth"}), (other, 0.6, {"macrocell": 2})):
        want = mt.Isosurface(vol.values, iso, spacing=1 / 23, **options).intersect(o, d).t
        np.testing.assert_allclose(_shape_hits(shape, o, d), want, atol=1e-4)
    # Python: Isosurfaces of one Volume object share it too; a changed file is read anew.
    a, b = mt.Isosurface(vol, 0.3), mt.Isosurface(vol, 0.5)
    assert a.grid.values.index == b.grid.values.index
    again = mt.load_volume(tmp_path / "v.npy")
    assert again is outer.isosurface.volume
    np.save(tmp_path / "v.npy", vol.values * 2)
    assert mt.load_volume(tmp_path / "v.npy") is not again


def test_empty_surfaces_warn_and_no_finite_samples_is_an_error():
    values = np.linspace(0, 1, 27).reshape(3, 3, 3)
    with pytest.warns(EmptySurfaceWarning, match=r"iso value 2 is outside the data range \[0, 1\]: the surface is empty"):
        surf = mt.Isosurface(values, 2.0)
    assert not surf.intersect([[1, 1, -5]], [[0, 0, 1]]).hit.any()
    with pytest.warns(EmptySurfaceWarning, match="outside the data range"):
        surf.set_iso(-0.5)
    with pytest.warns(EmptySurfaceWarning, match="constant volume"):
        mt.Isosurface(np.full((3, 3, 3), 7.0), 7.0)
    with pytest.raises(ValueError, match="no finite samples"):
        mt.Isosurface(np.full((3, 3, 3), np.nan), 0.0)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mt.Isosurface(values, 1.0)  # the range's end still counts as inside it


def test_parallel_shape_construction_still_shares(tmp_path):
    """Mitsuba builds shapes in parallel threads; every load of the scene gets one Volume."""
    import gc

    np.save(tmp_path / "v.npy", mt.data.blobs("cube", 16).values)
    shape = f'<shape type="trilinear"><string name="filename" value="{tmp_path / "v.npy"}"/><float name="iso" value="0.3"/></shape>'
    xml = f'<scene version="3.0.0">{shape * 4}</scene>'
    for _ in range(6):
        gc.collect()  # no Volume of the file survives from the previous round
        shapes = mt.iso_shapes(mt.load_string(xml))
        assert len({id(s.isosurface.volume) for s in shapes}) == 1
        assert len({s.isosurface.grid.values.index for s in shapes}) == 1
        del shapes


def test_raw_file_with_spacing_in_xml_is_placed(tmp_path, rng):
    """Anisotropic spacing for a raw file from the scene: the shape sits in its coordinates."""
    vol = mt.data.blobs("cube", 20)
    vol.values.astype("<f4").tofile(tmp_path / "b.raw")
    xml = f"""<scene version="3.0.0"><shape type="trilinear">
        <string name="filename" value="{tmp_path / 'b.raw'}"/><string name="dims" value="20 20 20"/>
        <string name="dtype" value="float32"/><vector name="spacing" value="0.5, 1.0, 2.0"/>
        <point name="offset" value="3, 0, -1"/><float name="iso" value="0.3"/></shape></scene>"""
    (shape,) = mt.iso_shapes(mt.load_string(xml))
    assert shape.placement == "volume"
    box = shape.bbox()
    np.testing.assert_allclose([box.min, box.max], [[3, 0, -1], [3 + 9.5, 19, -1 + 38]], atol=1e-5)
    o, d = _rays(rng, 300, np.array([7.75, 9.5, 18.0]), 30.0, 0.2)
    want = mt.Isosurface(vol.values, 0.3, spacing=(0.5, 1.0, 2.0), offset=(3, 0, -1)).intersect(o, d).t
    assert np.isfinite(want).sum() > 50
    np.testing.assert_allclose(_shape_hits(shape, o, d), want, atol=1e-3)


def test_device_copy_lives_as_long_as_an_isosurface_uses_it():
    import gc

    from mitsuba_trilinear.grid import samples

    vol = mt.data.blobs("cube", 12)
    a = mt.Isosurface(vol, 0.3)
    shared = samples._SHARED.get(vol)
    assert shared is a._shared
    del a, shared
    gc.collect()
    assert samples._SHARED.get(vol) is None  # the Volume lives on, its device copy does not
    b = mt.Isosurface(vol, 0.3)
    assert samples._SHARED.get(vol) is b._shared
