"""The tetrahedral-mesh isosurface: the drjit walk against the float64 brute-force reference,
on scattered samples, the cube grid split into tetrahedra (rays along shared faces, edges and
vertices), a non-convex mesh, and the ``tetrahedral`` shape in scenes."""

from __future__ import annotations

import numpy as np
import pytest

import mitsuba as mi
import mitsuba_trilinear as mt
from mitsuba_trilinear.tet.build import cube_grid_tets, from_scattered
from mitsuba_trilinear.tet.reference import reference_first_hits
from mitsuba_trilinear.tet.mesh import tet_mesh
from mitsuba_trilinear.tet.isosurface import TetIsosurface

pytest.importorskip("scipy")


def _sphere_rays(rng, n, centre, radius, spread):
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = centre + radius * u
    return o, centre + rng.uniform(-spread, spread, (n, 3)) - o


def _agree(got, want, atol):
    """Same hit/miss and t within ``atol`` (relative to |t| + 1)."""
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    both = np.isfinite(want)
    np.testing.assert_allclose(got[both], want[both], atol=atol * (1 + np.abs(want[both])).max())
    return both.sum()


@pytest.fixture(scope="module")
def scattered():
    rng = np.random.default_rng(7)
    points = rng.uniform(-1, 1, (4000, 3))
    return from_scattered(points, np.linalg.norm(points, axis=1))


@pytest.mark.parametrize("where", ["outside", "inside", "on the surface"])
def test_scattered_samples_against_the_reference(scattered, rng, where):
    surf = TetIsosurface(scattered, iso=0.6)
    n = 400
    if where == "outside":
        o, d = _sphere_rays(rng, n, np.zeros(3), 3.0, 0.5)
    elif where == "inside":  # origins in the inactive core
        o, d = rng.uniform(-0.3, 0.3, (n, 3)), rng.normal(size=(n, 3))
    else:  # origins in active tetrahedra, as for rays leaving a hit point
        u = rng.normal(size=(n, 3))
        o = 0.6 * u / np.linalg.norm(u, axis=1, keepdims=True) + 0.02 * rng.normal(size=(n, 3))
        d = rng.normal(size=(n, 3))
    hits = surf.intersect(o, d)
    want, tet = reference_first_hits(scattered, 0.6, o, d)
    assert _agree(hits.t, want, 1e-5) > 0.5 * n
    ok = np.isfinite(want)
    # the hit tetrahedron is the reference's unless the crossing lies on a shared face
    assert np.mean(hits.cell[ok] == tet[ok]) > 0.97
    points = o[ok] + hits.t[ok, None] * d[ok]
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 0.6, atol=0.05)  # piecewise-linear |p|


def test_cube_grid_rays_along_faces_edges_and_vertices():
    """A linear field on the cube grid split 6 tets per cube: rays along grid lines (edges),
    face diagonals and the cube diagonals (the split's shared faces and edges) and through
    vertices never leak: each one hits exactly where the plane is."""
    n = 9
    z, y, x = np.meshgrid(*(np.arange(n, dtype=float),) * 3, indexing="ij")
    grad = np.array([1.0, 0.7, 0.4])
    values = grad[0] * x + grad[1] * y + grad[2] * z
    mesh = cube_grid_tets(values)
    iso = 6.45  # not a value at any vertex: no crossing exactly on the mesh boundary
    surf = TetIsosurface(mesh, iso=iso)
    starts, dirs = [], []
    for i in range(1, n - 1):  # lines inside the mesh (a ray within its boundary plane is ambiguous)
        for j in range(1, n - 1):
            for d in ((0, 0, 1), (0, 1, 0), (1, 0, 0), (1, 1, 0), (0, 1, 1), (1, 0, 1), (1, 1, 1)):
                p = np.array([i, j, 0.0]) if d[2] else (np.array([i, 0.0, j]) if d[1] else np.array([0.0, i, j]))
                starts.append(p - 2.0 * np.array(d))
                dirs.append(d)
    o, d = np.array(starts, float), np.array(dirs, float)
    hits = surf.intersect(o, d)
    t_plane = (iso - o @ grad) / (d @ grad)
    inside = np.all((o + t_plane[:, None] * d >= -1e-9) & (o + t_plane[:, None] * d <= n - 1 + 1e-9), axis=1)
    assert inside.sum() > 150
    np.testing.assert_array_equal(np.isfinite(hits.t), inside)
    np.testing.assert_allclose(hits.t[inside], t_plane[inside], atol=1e-4)
    np.testing.assert_allclose(hits.normal[inside], np.tile(-grad / np.linalg.norm(grad), (inside.sum(), 1)),
                               atol=1e-5)
    # the same rays against the reference (float64, tetrahedron by tetrahedron)
    want, _ = reference_first_hits(mesh, iso, o, d)
    _agree(hits.t, want, 1e-4)


def test_non_convex_mesh_is_left_and_reentered(rng):
    """A slab with a slot cut out of its middle: rays cross the slot (leave the mesh, enter it
    again) and must still find crossings beyond it."""
    n = 10
    z, y, x = np.meshgrid(*(np.arange(n, dtype=float),) * 3, indexing="ij")
    full = cube_grid_tets(np.sin(0.7 * x) + np.cos(0.5 * y) * 0.5 + 0.1 * z)
    centroids = full.points[full.tets].mean(axis=1)
    keep = ~((centroids[:, 0] > 3) & (centroids[:, 0] < 6) & (centroids[:, 2] > 2))
    mesh = tet_mesh(full.points, full.tets[keep], full.values)
    surf = TetIsosurface(mesh, iso=0.4)
    o = np.c_[np.full(500, -1.0), rng.uniform(0.2, 8.8, 500), rng.uniform(2.5, 8.8, 500)]
    d = np.c_[np.ones(500), rng.normal(0, 0.05, (500, 2))]
    hits = surf.intersect(o, d)
    want, _ = reference_first_hits(mesh, 0.4, o, d)
    _agree(hits.t, want, 1e-4)
    beyond = np.isfinite(want) & (o[:, 0] + want * d[:, 0] > 6)
    assert beyond.sum() > 20  # crossings found only after re-entering the mesh


def test_set_iso_matches_a_fresh_surface_and_empty_cases(scattered, rng):
    o, d = _sphere_rays(rng, 300, np.zeros(3), 3.0, 0.6)
    surf = TetIsosurface(scattered, iso=0.6)
    surf.set_iso(0.35)
    np.testing.assert_array_equal(surf.intersect(o, d).t, TetIsosurface(scattered, iso=0.35).intersect(o, d).t)
    with pytest.warns(mt.EmptySurfaceWarning, match="outside the data range"):
        surf.set_iso(5.0)
    assert not surf.intersect(o, d).hit.any()
    with pytest.raises(ValueError, match="no finite vertex values"):
        TetIsosurface((scattered.points, scattered.tets, np.full(len(scattered.points), np.nan)), 0.0)


def test_constructor_takes_a_mesh_or_its_arrays(scattered, rng):
    o, d = _sphere_rays(rng, 200, np.zeros(3), 3.0, 0.6)
    arrays = TetIsosurface((scattered.points, scattered.tets, scattered.values), 0.6)
    np.testing.assert_array_equal(arrays.intersect(o, d).t, TetIsosurface(scattered, 0.6).intersect(o, d).t)
    assert arrays.normals == "analytic" and arrays.options == {"normals": "analytic"}
    with pytest.raises(ValueError, match=r"mesh: expected a TetMesh or a \(points, tets, values\) tuple, got ndarray"):
        TetIsosurface(scattered.points, 0.6)
    with pytest.raises(ValueError, match="normals: expected one of analytic, smooth, got 'flat'"):
        TetIsosurface(scattered, 0.6, normals="flat")
    with pytest.raises(TypeError):
        TetIsosurface(scattered)  # iso is required


def _first_hits_outside_cuts(mesh, iso, o, d, point, normal, lo, hi):
    """Reference first hits with the half-space ``(p - point) . normal > 0`` and the box
    ``(lo, hi)`` cut away: the reference on the kept intervals of each ray."""
    s0, ds = (o - point) @ normal, d @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = -s0 / ds
        a = np.where(ds < 0, np.maximum(t_plane, 0.0), 0.0)
        b = np.where(ds > 0, t_plane, np.inf)
        b = np.where((ds == 0) & (s0 > 0), -np.inf, b)
        t_lo, t_hi = (lo - o) / d, (hi - o) / d
    t_in = np.max(np.minimum(t_lo, t_hi), axis=1)
    t_out = np.min(np.maximum(t_lo, t_hi), axis=1)
    crosses = t_in < t_out
    first, _ = reference_first_hits(mesh, iso, o, d, a, np.where(crosses, np.minimum(b, t_in), b))
    second, _ = reference_first_hits(mesh, iso, o, d, np.where(crosses, np.maximum(a, t_out), np.inf),
                                     np.where(crosses, b, -np.inf))
    return np.where(np.isfinite(first), first, second)


@pytest.mark.parametrize("offset", [0.0, 1e3])
def test_set_clip_cuts_regions_in_mesh_coordinates(scattered, rng, offset):
    """A half-space and a box cut away (mesh coordinates, also far from the origin): rays see
    the surface beyond them, as the reference on the kept parts of each ray does."""
    mesh = tet_mesh(scattered.points + offset, scattered.tets, scattered.values)
    centre = np.full(3, offset)
    o, d = _sphere_rays(rng, 600, centre, 3.0, 0.5)
    surf = TetIsosurface(mesh, 0.6)
    full = surf.intersect(o, d).t
    point, normal = centre + [0.0, 0.0, 0.2], np.array([0.3, 0.0, 1.0])
    lo, hi = centre + [-0.5, -0.4, -2.0], centre + [0.4, 0.5, 0.1]
    surf.set_clip(plane=(point, normal), box=(lo, hi))
    got = surf.intersect(o, d).t
    want = _first_hits_outside_cuts(mesh, 0.6, o, d, point, normal, lo, hi)
    assert _agree(got, want, 2e-6) > 200
    assert np.sum(got != full) > 100  # the cuts changed many hits
    # the drjit level and its frozen replay agree
    k_o = mi.Point3f(*(mi.Float((o - surf.origin)[:, a].astype(np.float32)) for a in range(3)))
    k_d = mi.Vector3f(*(mi.Float(d[:, a].astype(np.float32)) for a in range(3)))
    for _ in range(2):
        frozen = surf.intersect_kernel(k_o, k_d, 0.0, np.inf, frozen=True)
        np.testing.assert_array_equal(np.array(frozen.t), got)
    surf.set_clip()
    np.testing.assert_array_equal(surf.intersect(o, d).t, full)
    with pytest.raises(ValueError, match="clip normal: must not be zero"):
        surf.set_clip(plane=(point, (0, 0, 0)))


def test_tetrahedral_shape_clip_properties_in_object_space(scattered, rng):
    """clip_point/clip_normal/clip_min/clip_max of the shape are in object space (the mesh's
    coordinates, before to_world), like the trilinear shape's."""
    T = mi.ScalarTransform4f
    point, normal, lo, hi = [0.0, 0.1, 0.0], [0.2, 1.0, 0.0], [-0.3, -2.0, -0.3], [0.3, -0.2, 0.4]
    scene = mt.load_dict({"type": "scene", "s": {
        "type": "tetrahedral", "mesh": scattered, "iso": 0.6, "to_world": T().translate([0, 0, 1]),
        "clip_point": mi.ScalarPoint3f(point), "clip_normal": mi.ScalarVector3f(normal),
        "clip_min": mi.ScalarPoint3f(lo), "clip_max": mi.ScalarPoint3f(hi)}})
    (shape,) = mt.iso_shapes(scene)
    o = np.c_[rng.uniform(-0.8, 0.8, (300, 2)), np.full(300, 5.0)]
    d = np.tile([0.0, 0.0, -1.0], (300, 1))
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a].astype(np.float32)) for a in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, a].astype(np.float32)) for a in range(3))))
    surf = TetIsosurface(scattered, 0.6)
    surf.set_clip(plane=(point, normal), box=(lo, hi))
    want = surf.intersect(o - [0, 0, 1], d).t
    np.testing.assert_allclose(np.array(shape.intersect_preliminary(ray).t), want, atol=1e-5)
    shape.set_clip()
    assert np.sum(np.array(shape.intersect_preliminary(ray).t) != want) > 20
    with pytest.raises(Exception, match="'clip_min' and 'clip_max' go together"):
        mt.load_dict({"type": "tetrahedral", "mesh": scattered, "iso": 0.6, "clip_min": mi.ScalarPoint3f(lo)})


@pytest.mark.parametrize("normals", ["analytic", "smooth"])
def test_memory_bytes_counts_the_buffers_beyond_points_and_values(scattered, normals):
    surf = TetIsosurface(scattered, 0.6, normals=normals)
    T, P = scattered.num_tets, scattered.num_points
    faces = len(np.array(surf.data.face_tet))
    smooth = 12 * P if normals == "smooth" else 0
    # per tet: ranges 2 floats, indices 4, neighbours 4, gradient 3, active flag 1; per boundary
    # triangle its code and 3 indices, plus the boundary mesh's copy of the vertex positions
    assert surf.memory_bytes == 8 * T + 4 * 12 * T + 4 * faces + 12 * faces + 12 * P + smooth
    surf.set_iso(0.3)
    assert len(np.array(surf.data.face_tet)) != faces  # another boundary, another count
    assert surf.memory_bytes == 8 * T + 4 * 12 * T + 16 * len(np.array(surf.data.face_tet)) + 12 * P + smooth
    with pytest.warns(mt.EmptySurfaceWarning):
        surf.set_iso(5.0)
    assert surf.memory_bytes == 8 * T + 4 * (12 * T + 1) + smooth  # no boundary scene


def test_smooth_normals_follow_the_sphere(scattered, rng):
    o, d = _sphere_rays(rng, 300, np.zeros(3), 3.0, 0.4)
    flat = TetIsosurface(scattered, iso=0.6).intersect(o, d)
    smooth = TetIsosurface(scattered, iso=0.6, normals="smooth").intersect(o, d)
    ok = flat.hit
    radial = (o + flat.t[:, None] * d)[ok]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    err_flat = np.arccos(np.clip(np.sum(-flat.normal[ok] * radial, axis=1), -1, 1))
    err_smooth = np.arccos(np.clip(np.sum(-smooth.normal[ok] * radial, axis=1), -1, 1))
    assert np.median(err_smooth) < 0.6 * np.median(err_flat)
    np.testing.assert_allclose(np.linalg.norm(smooth.normal[ok], axis=1), 1.0, atol=1e-5)


def test_tetrahedral_shape_next_to_trilinear_and_mitsuba_shapes(scattered, rng):
    """One scene: a tetrahedral sphere, a trilinear blob and a Mitsuba rectangle; iso_aov's cell
    channel and the shape's own query agree with TetIsosurface."""
    T = mi.ScalarTransform4f
    blob = mt.data.blobs("cube", 24)
    scene = mt.load_dict({
        "type": "scene",
        "integrator": {"type": "aov", "aovs": "c:cell,s:shape_index,dd:depth"},
        "sensor": {"type": "perspective", "fov": 50, "to_world": T().look_at([0, 0, 6], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 48, "height": 48, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 1}},
        "tet": {"type": "tetrahedral", "mesh": scattered, "iso": 0.6, "to_world": T().translate([-1.2, 0, 0]),
                "bsdf": {"type": "diffuse"}},
        "tri": {"type": "trilinear", "data": blob.values, "iso": 0.3,
                "to_world": T().translate([0.4, -0.8, -0.8]).scale(1.6)},
        "wall": {"type": "rectangle", "to_world": T().translate([0, 0, -3]).scale(4)},
    })
    image = np.array(mt.render(scene, spp=1))
    cell, shape_index, depth = image[..., 0], image[..., 1], image[..., 2]
    # both isosurfaces and the wall are seen; the isosurface pixels belong to two shapes
    assert (cell >= 0).mean() > 0.03 and (cell < 0).mean() > 0.2
    assert len(np.unique(shape_index[cell >= 0])) == 2
    shapes = {s.shape_id: s for s in mt.iso_shapes(scene)}
    assert set(shapes) == {"tet", "tri"}
    o = np.c_[rng.uniform(-2, -0.4, 200), rng.uniform(-0.8, 0.8, 200), np.full(200, 5.0)]
    d = np.tile([0.0, 0.0, -1.0], (200, 1))
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a].astype(np.float32)) for a in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, a].astype(np.float32)) for a in range(3))))
    got = np.array(shapes["tet"].intersect_preliminary(ray).t)
    want = TetIsosurface(scattered, iso=0.6).intersect(o + [1.2, 0, 0], d).t
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert np.isfinite(depth).all()


def test_tetrahedral_shape_errors():
    with pytest.raises(Exception, match="give exactly one of 'filename'"):
        mt.load_dict({"type": "tetrahedral", "iso": 0.0})
    with pytest.raises(Exception, match="give points, tets and values together"):
        mt.load_dict({"type": "scene", "s": {"type": "tetrahedral", "points": np.zeros((4, 3)), "iso": 0.0}})


def test_tetrahedral_shape_from_a_mesh_file_in_xml(tmp_path, rng):
    meshio = pytest.importorskip("meshio")
    n = 6
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n),) * 3, indexing="ij")
    mesh = cube_grid_tets(np.sqrt(x**2 + y**2 + z**2), spacing=2 / (n - 1), offset=(-1, -1, -1))
    meshio.write(str(tmp_path / "ball.vtu"),
                 meshio.Mesh(mesh.points, [("tetra", mesh.tets)], point_data={"r": mesh.values, "other": mesh.values * 2}))
    xml = f"""<scene version="3.0.0"><shape type="tetrahedral" id="ball">
        <string name="filename" value="{tmp_path / 'ball.vtu'}"/><string name="values" value="r"/>
        <float name="iso" value="0.7"/><transform name="to_world"><translate value="0, 0, 1"/></transform>
    </shape></scene>"""
    (shape,) = mt.iso_shapes(mt.scene.load_string(xml))
    o = np.c_[rng.uniform(-0.4, 0.4, (100, 2)), np.full(100, 5.0)]
    d = np.tile([0.0, 0.0, -1.0], (100, 1))
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, a].astype(np.float32)) for a in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, a].astype(np.float32)) for a in range(3))))
    got = np.array(shape.intersect_preliminary(ray).t)
    want, _ = reference_first_hits(mesh, 0.7, o - [0, 0, 1], d)
    np.testing.assert_allclose(got, want, atol=1e-4)
    with pytest.raises(Exception, match="values"):  # two point-data arrays and none named
        mt.scene.load_string(xml.replace('<string name="values" value="r"/>', ""))


def test_cube_grid_hits_equal_the_marching_tetrahedra_mesh(rng):
    """The isosurface of the split grid is exactly the marching-tetrahedra mesh: the same rays
    traced through that mesh by Embree hit where the walk does."""
    from mitsuba_trilinear.bench.baselines import Baseline
    from mitsuba_trilinear.tet.marching import marching_tetrahedra
    from mitsuba_trilinear.tet.isosurface import triangle_scene

    blob = mt.data.blobs("tetrahedron", 20)
    mesh = cube_grid_tets(blob.values, blob.spacing, blob.offset)
    surf = TetIsosurface(mesh, iso=0.3)
    o, d = _sphere_rays(rng, 3000, np.zeros(3), 3.0, 0.8)
    ours = surf.intersect(o, d).t
    verts, faces = marching_tetrahedra(mesh, 0.3)
    ray, shift = Baseline.make_rays(o, d, 0.0, np.inf)
    mt_t = Baseline.hit_t(triangle_scene(verts, faces).ray_intersect_preliminary(ray), shift)
    same = np.isfinite(ours) == np.isfinite(mt_t)
    assert same.mean() > 0.999 and np.isfinite(ours).sum() > 1000  # a ray may graze an edge of the mesh
    both = np.isfinite(ours) & np.isfinite(mt_t)
    np.testing.assert_allclose(ours[both], mt_t[both], atol=1e-4)


def test_ray_ranges_and_nan_values_against_the_reference(scattered, rng):
    """tmin/tmax windows (also ones that start inside the active region and end before
    leaving it), and tetrahedra touching NaN values, which never produce hits."""
    u = rng.normal(size=(600, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o, d = 2 * u, rng.uniform(-0.3, 0.3, (600, 3)) - 2 * u
    tmin = rng.uniform(0, 1.5, 600)
    tmax = tmin + rng.uniform(0, 1.0, 600)
    surf = TetIsosurface(scattered, iso=0.5)
    want, _ = reference_first_hits(scattered, 0.5, o, d, tmin, tmax)
    assert _agree(surf.intersect(o, d, tmin, tmax).t, want, 1e-4) > 100
    values = scattered.values.copy()
    values[rng.choice(values.size, 200, replace=False)] = np.nan
    holes = tet_mesh(scattered.points, scattered.tets, values)
    want, _ = reference_first_hits(holes, 0.5, o, d)
    assert _agree(TetIsosurface(holes, iso=0.5).intersect(o, d).t, want, 1e-4) > 100


@pytest.mark.parametrize("offset", [1e3, 1e5])
def test_mesh_far_from_the_origin_keeps_its_precision(scattered, rng, offset):
    far = tet_mesh(scattered.points + offset, scattered.tets, scattered.values)
    o, d = _sphere_rays(rng, 300, np.full(3, offset), 3.0, 0.5)
    want, _ = reference_first_hits(far, 0.6, o, d)
    assert _agree(TetIsosurface(far, iso=0.6).intersect(o, d).t, want, 2e-6) > 150
