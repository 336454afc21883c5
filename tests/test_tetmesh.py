"""Tetrahedral meshes: validation, adjacency, gradients, marching tetrahedra,
the float64 first-hit reference, Delaunay of scattered points, meshio files."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from mitsuba_trilinear.io.volumes import VolumeFileError
from mitsuba_trilinear.tet.mesh import FACE_VERTICES, TetMeshError, tet_mesh
from mitsuba_trilinear.tet.build import cube_grid_tets, from_scattered, radius_ratio
from mitsuba_trilinear.io.meshes import load_tet_mesh
from mitsuba_trilinear.tet.marching import marching_tetrahedra
from mitsuba_trilinear.tet.reference import reference_first_hits

UNIT_TET = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
SPACING = (0.5, 0.75, 1.25)
OFFSET = (-1.0, 0.5, 2.0)


def _grid_points(shape_zyx, spacing=SPACING, offset=OFFSET):
    nz, ny, nx = shape_zyx
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    return np.asarray(offset) + np.stack([i, j, k], axis=-1) * np.asarray(spacing)  # [z, y, x, 3]


def _det(mesh):
    p = mesh.points[mesh.tets]
    return np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))


def _kuhn_value(values_zyx, pts, spacing=SPACING, offset=OFFSET):
    """The cube grid's piecewise-linear field at world points, written
    independently of the mesh: in a cube with local coordinates sorted
    u_a >= u_b >= u_c, f walks the corners v0, v0+e_a, v0+e_a+e_b, v7."""
    nz, ny, nx = values_zyx.shape
    g = (pts - np.asarray(offset)) / np.asarray(spacing)
    cell = np.clip(np.floor(g).astype(int), 0, np.array([nx, ny, nz]) - 2)
    u = g - cell
    order = np.argsort(-u, axis=1)
    us = np.take_along_axis(u, order, axis=1)
    corner = cell.copy()
    f = (1 - us[:, 0]) * values_zyx[corner[:, 2], corner[:, 1], corner[:, 0]]
    weights = [us[:, 0] - us[:, 1], us[:, 1] - us[:, 2], us[:, 2]]
    for step in range(3):
        np.add.at(corner, (np.arange(len(pts)), order[:, step]), 1)
        f = f + weights[step] * values_zyx[corner[:, 2], corner[:, 1], corner[:, 0]]
    return f


def _sphere_field(shape=(7, 8, 9), radius=1.6):
    pts = _grid_points(shape)
    centre = pts.reshape(-1, 3).mean(axis=0) + np.array([0.03, -0.02, 0.05])
    return radius - np.linalg.norm(pts - centre, axis=-1), centre


def _moller_trumbore(o, d, verts, tris):
    """First t > 0 of each ray on a triangle soup (inf on a miss)."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    e1, e2 = b - a, c - a
    best = np.full(len(o), np.inf)
    for r in range(0, len(o), 64):
        O, D = o[r:r + 64, None, :], d[r:r + 64, None, :]
        p = np.cross(D, e2[None])
        det = np.einsum("rfk,fk->rf", p, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = O - a[None]
            u = np.einsum("rfk,rfk->rf", s, p) * inv
            q = np.cross(s, e1[None])
            v = np.einsum("rfk,rfk->rf", D * np.ones_like(q), q) * inv
            t = np.einsum("rfk,fk->rf", q, e2) * inv
        ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        best[r:r + 64] = np.where(ok, t, np.inf).min(axis=1)
    return best


def _barycentric(mesh, tet, x):
    p = mesh.points[mesh.tets[tet]]
    m = np.transpose(p[:, 1:] - p[:, :1], (0, 2, 1))
    lam = np.linalg.solve(m, (x - p[:, 0])[:, :, None])[:, :, 0]
    return np.column_stack([1 - lam.sum(axis=1), lam])


# ---------------------------------------------------------------- construction


def test_inverted_tet_is_reordered_and_inputs_are_copied():
    pts = UNIT_TET.copy()
    tets = np.array([[0, 2, 1, 3]])  # negative orientation
    values = np.array([1.0, 2, 3, 4])
    mesh = tet_mesh(pts, tets, values)
    assert mesh.tets.dtype == np.int32 and mesh.points.dtype == np.float64 and mesh.values.dtype == np.float64
    assert mesh.tets.tolist() == [[0, 2, 3, 1]]  # locals 2 and 3 swapped
    assert _det(mesh)[0] > 0
    assert mesh.tet_volumes() == pytest.approx([1 / 6])
    pts[0] = 9.0
    values[0] = 9.0
    assert mesh.points[0].tolist() == [0, 0, 0] and mesh.values[0] == 1.0
    for arr in (mesh.points, mesh.tets, mesh.values, mesh.neighbors, mesh.neighbor_face, mesh.bbox[0]):
        assert not arr.flags.writeable
    assert mesh.neighbors.tolist() == [[-1] * 4] and mesh.neighbor_face.tolist() == [[-1] * 4]
    assert "1 tets" in repr(mesh)


def test_cube_grid_layout_orientation_and_volume():
    vals = np.random.default_rng(0).random((3, 4, 5))
    mesh = cube_grid_tets(vals, SPACING, OFFSET)
    nz, ny, nx = vals.shape
    assert mesh.num_points == vals.size and mesh.num_tets == 6 * (nz - 1) * (ny - 1) * (nx - 1)
    assert np.allclose(mesh.points, _grid_points(vals.shape).reshape(-1, 3))
    assert np.array_equal(mesh.values, vals.ravel())
    assert np.all(_det(mesh) > 0)
    assert mesh.tet_volumes().sum() == pytest.approx(np.prod(np.array(SPACING) * [nx - 1, ny - 1, nz - 1]))
    # tet 6c+m: locals 0 and 3 are the low and high corners of cube c = (k*(ny-1)+j)*(nx-1)+i
    c = 1 * (ny - 1) * (nx - 1) + 2 * (nx - 1) + 3  # (i, j, k) = (3, 2, 1)
    low, high = (1 * ny + 2) * nx + 3, (2 * ny + 3) * nx + 4
    assert np.all(mesh.tets[6 * c:6 * c + 6, 0] == low) and np.all(mesh.tets[6 * c:6 * c + 6, 3] == high)
    lo, hi = mesh.bbox
    assert np.allclose(lo, OFFSET) and np.allclose(hi, np.array(OFFSET) + np.array(SPACING) * [nx - 1, ny - 1, nz - 1])


@pytest.mark.parametrize("kind", ["grid", "scattered"])
def test_neighbours_are_symmetric_and_share_the_face(kind):
    if kind == "grid":
        mesh = cube_grid_tets(np.zeros((4, 3, 5)))
    else:
        pts = np.random.default_rng(1).random((150, 3))
        mesh = from_scattered(pts, pts[:, 0], min_quality=0.0)
    t, i = np.nonzero(mesh.neighbors >= 0)
    n, f = mesh.neighbors[t, i], mesh.neighbor_face[t, i]
    assert np.array_equal(mesh.neighbors[n, f], t)
    assert np.array_equal(mesh.neighbor_face[n, f], i)
    assert np.all(n != t)
    mine = np.sort(mesh.tets[t[:, None], FACE_VERTICES[i]], axis=1)
    theirs = np.sort(mesh.tets[n[:, None], FACE_VERTICES[f]], axis=1)
    assert np.array_equal(mine, theirs)
    assert np.all((mesh.neighbors < 0) == (mesh.neighbor_face < 0))
    assert mesh.neighbors.dtype == np.int32 and mesh.neighbor_face.dtype == np.int8


def test_face_matching_without_packed_keys(monkeypatch):
    import mitsuba_trilinear.tet.mesh as tm

    vals = np.random.default_rng(13).random((3, 4, 5))
    packed = cube_grid_tets(vals)
    monkeypatch.setattr(tm, "_PACKED_MAX_POINTS", 0)
    sorted3 = cube_grid_tets(vals)
    assert np.array_equal(packed.neighbors, sorted3.neighbors)
    assert np.array_equal(packed.neighbor_face, sorted3.neighbor_face)
    with pytest.raises(TetMeshError, match=r"non-manifold face \(0, 1, 2\)"):
        tet_mesh(np.vstack([UNIT_TET, [[0.2, 0.2, 1.0], [0.2, 0.2, -1.0]]]),
                 [[0, 1, 2, 3], [0, 1, 2, 4], [0, 2, 1, 5]], np.zeros(6))
    with pytest.raises(TetMeshError, match="overlap"):
        tet_mesh(UNIT_TET, [[0, 1, 2, 3], [3, 2, 1, 0]], np.zeros(4))


def test_cube_grid_boundary_is_two_outward_triangles_per_square():
    vals = np.zeros((3, 4, 5))
    mesh = cube_grid_tets(vals, SPACING, OFFSET)
    faces, tet, local = mesh.boundary_faces()
    nz, ny, nx = vals.shape
    squares = 2 * ((nx - 1) * (ny - 1) + (ny - 1) * (nz - 1) + (nx - 1) * (nz - 1))
    assert faces.shape == (2 * squares, 3) and faces.dtype == np.int32
    assert tet.dtype == np.int32 and local.dtype == np.int8
    # conforming: every other face is shared by exactly 2 tets
    assert int((mesh.neighbors >= 0).sum()) == 4 * mesh.num_tets - 2 * squares
    p = mesh.points
    a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    normal = np.cross(b - a, c - a)
    # each boundary face lies in a box side and its normal is that side's outward axis
    lo, hi = mesh.bbox
    centroid = (a + b + c) / 3
    axis = np.argmax(np.abs(normal), axis=1)
    side = np.where(np.isclose(centroid[np.arange(len(axis)), axis], hi[axis]), 1.0, -1.0)
    on_side = np.isclose(centroid[np.arange(len(axis)), axis], np.where(side > 0, hi[axis], lo[axis]))
    assert np.all(on_side)
    unit = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    assert np.allclose(np.abs(unit[np.arange(len(axis)), axis]), 1.0)
    assert np.all(np.sign(normal[np.arange(len(axis)), axis]) == side)
    # the face is (tet, local): the opposite vertex lies behind it
    opposite = p[mesh.tets[tet, local]]
    assert np.all(np.einsum("ij,ij->i", normal, opposite - a) < 0)
    assert len(np.unique(np.sort(faces, axis=1), axis=0)) == len(faces)  # no face listed twice


def test_face_vertices_point_out_of_every_local_face():
    mesh = tet_mesh(UNIT_TET, [[0, 1, 2, 3]], np.zeros(4))
    p = mesh.points
    for i in range(4):
        a, b, c = p[FACE_VERTICES[i]]
        assert np.dot(np.cross(b - a, c - a), p[i] - a) < 0


# ------------------------------------------------------------------ field data


def test_gradients_exact_for_a_linear_field():
    grad = np.array([0.3, -1.7, 2.2])
    pts = _grid_points((4, 5, 6))
    mesh = cube_grid_tets(5.0 + pts @ grad, SPACING, OFFSET)
    assert np.allclose(mesh.tet_gradients(), grad, atol=1e-12)
    assert np.allclose(mesh.vertex_gradients(), grad, atol=1e-12)
    rng = np.random.default_rng(2)
    scattered = rng.normal(size=(200, 3))
    mesh = from_scattered(scattered, scattered @ grad - 1.0)
    assert np.allclose(mesh.tet_gradients(), grad, atol=1e-9)
    used = np.unique(mesh.tets)
    assert np.allclose(mesh.vertex_gradients()[used], grad, atol=1e-9)


def test_vertex_gradient_is_the_volume_weighted_mean():
    # two tets sharing face (1, 2, 3), of different volumes and gradients
    pts = np.vstack([UNIT_TET, [[1.0, 1.0, 1.0]] ])
    values = np.array([0.0, 1.0, 2.0, 3.0, 10.0])
    mesh = tet_mesh(pts, [[0, 1, 2, 3], [4, 1, 3, 2]], values)
    g, vol = mesh.tet_gradients(), mesh.tet_volumes()
    assert np.allclose(g[0], [1, 2, 3])
    shared = (g[0] * vol[0] + g[1] * vol[1]) / vol.sum()
    vg = mesh.vertex_gradients()
    assert np.allclose(vg[1:4], shared) and np.allclose(vg[0], g[0]) and np.allclose(vg[4], g[1])


def test_non_finite_values_disable_their_tets():
    grad = np.array([1.0, 2.0, -0.5])
    vals = _grid_points((3, 3, 3)) @ grad
    vals[0, 0, 0] = np.nan
    vals[2, 2, 2] = np.inf
    mesh = cube_grid_tets(vals, SPACING, OFFSET)
    lo, hi = mesh.tet_ranges()
    bad = ~np.all(np.isfinite(mesh.values[mesh.tets]), axis=1)
    assert bad.sum() == 12  # the 6 tets of cube 0 touch (0,0,0), the 6 of the last cube touch (2,2,2)
    assert np.all(lo[bad] == np.inf) and np.all(hi[bad] == -np.inf)
    assert np.array_equal(lo[~bad], mesh.values[mesh.tets[~bad]].min(axis=1))
    assert np.array_equal(hi[~bad], mesh.values[mesh.tets[~bad]].max(axis=1))
    vg = mesh.vertex_gradients()
    assert np.all(vg[0] == 0) and np.all(vg[-1] == 0)
    assert np.allclose(vg[1:-1], grad, atol=1e-12)
    v, f = marching_tetrahedra(mesh, float(np.nanmean(vals[np.isfinite(vals)])))
    assert len(f) > 0 and np.all(np.isfinite(v))


# -------------------------------------------------------- marching tetrahedra


def test_marching_tetrahedra_of_a_linear_field_is_its_plane():
    grad = np.array([0.4, 1.0, -0.7])
    vals = _grid_points((5, 6, 7)) @ grad
    mesh = cube_grid_tets(vals, SPACING, OFFSET)
    iso = float(np.median(vals)) + 0.0123
    verts, tris = marching_tetrahedra(mesh, iso)
    assert verts.dtype == np.float64 and tris.dtype == np.int64 and len(tris) > 0
    assert np.allclose(verts @ grad, iso, atol=1e-12)
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    normal = np.cross(b - a, c - a)
    big = np.linalg.norm(normal, axis=1) > 1e-9
    assert np.all(normal[big] @ grad < 0)  # along -grad f
    # no cracks: the edges used by one triangle only lie on the box's sides
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    assert set(count.tolist()) == {1, 2}
    lo, hi = mesh.bbox
    ends = verts[uniq[count == 1]]  # (E, 2, 3)
    on_side = np.isclose(ends, lo, atol=1e-12) | np.isclose(ends, hi, atol=1e-12)  # per end, per axis
    assert np.all(np.any(on_side[:, 0] & on_side[:, 1], axis=1))  # both ends on one common side


def test_marching_tetrahedra_sphere_is_closed_and_on_the_interpolant():
    vals, centre = _sphere_field()
    mesh = cube_grid_tets(vals, SPACING, OFFSET)
    iso = 0.1
    verts, tris = marching_tetrahedra(mesh, iso)
    assert np.allclose(_kuhn_value(vals, verts), iso, atol=1e-12)
    # closed and consistently oriented: each directed edge once, its reverse once
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    keys = directed[:, 0] * len(verts) + directed[:, 1]
    assert len(np.unique(keys)) == len(keys)
    assert np.array_equal(np.sort(keys), np.sort(directed[:, 1] * len(verts) + directed[:, 0]))
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    normal = np.cross(b - a, c - a)
    big = np.linalg.norm(normal, axis=1) > 1e-9
    assert np.all(np.einsum("ij,ij->i", normal, (a + b + c) / 3 - centre)[big] > 0)  # outward, out of f >= iso
    # every edge vertex is shared: no two vertices coincide
    assert len(np.unique(np.round(verts, 12), axis=0)) == len(verts)


def test_marching_tetrahedra_misses_when_iso_is_out_of_range():
    mesh = cube_grid_tets(np.random.default_rng(3).random((3, 3, 3)))
    verts, tris = marching_tetrahedra(mesh, 2.0)
    assert verts.shape == (0, 3) and tris.shape == (0, 3)
    with pytest.raises(ValueError, match="iso"):
        marching_tetrahedra(mesh, np.nan)


# ------------------------------------------------------------ first-hit reference


def test_reference_single_tet_by_hand():
    mesh = tet_mesh(UNIT_TET, [[0, 1, 2, 3]], [0.0, 1.0, 0.0, 0.0])  # f = x
    o = np.array([[-1.0, 0.1, 0.1], [-1.0, 0.1, 0.1], [0.5, 0.1, 0.1], [0.5, 0.1, 0.1], [-1.0, 0.1, 0.1]])
    d = np.array([[1.0, 0, 0], [2.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]])
    t, tet = reference_first_hits(mesh, 0.25, o, d)
    # enters at x=0 (t=1), f=x reaches 0.25 at x=0.25; half as far with |d|=2; the ray
    # from inside going +x never drops below 0.25 (exits at x=0.8); going -x it crosses at 0.25
    assert t.tolist() == pytest.approx([1.25, 0.625, np.inf, 0.25, np.inf], abs=1e-15)
    assert tet.tolist() == [0, 0, -1, 0, -1] and tet.dtype == np.int64
    # beyond the field's range along the ray (max 0.8 at the exit face)
    assert reference_first_hits(mesh, 0.85, o[0], d[0])[0][0] == np.inf
    # tmax before the crossing; tmin after it (the ray then starts inside)
    assert reference_first_hits(mesh, 0.25, o[0], d[0], tmax=1.2)[0][0] == np.inf
    assert reference_first_hits(mesh, 0.25, o[0], d[0], tmin=1.3)[0][0] == np.inf
    assert reference_first_hits(mesh, 0.25, o[0], d[0], tmin=1.1, tmax=[1.3])[0][0] == pytest.approx(1.25)
    # f >= iso counts as inside: starting on the surface and leaving f >= iso is a crossing at tmin
    on = np.array([0.25, 0.1, 0.1])
    assert reference_first_hits(mesh, 0.25, on, [-1.0, 0, 0])[0][0] == 0.0
    assert reference_first_hits(mesh, 0.25, on, [1.0, 0, 0])[0][0] == np.inf
    # a non-finite vertex disables the tet
    assert reference_first_hits(tet_mesh(UNIT_TET, [[0, 1, 2, 3]], [0, 1, 0, np.nan]), 0.25, o[0], d[0])[1][0] == -1


def test_reference_matches_ray_triangle_hits_on_marching_tetrahedra():
    vals, centre = _sphere_field()
    mesh = cube_grid_tets(vals, SPACING, OFFSET)
    iso = 0.1
    verts, tris = marching_tetrahedra(mesh, iso)
    rng = np.random.default_rng(4)
    n = 400
    target = centre + rng.normal(scale=1.0, size=(n, 3))
    o = centre + 8.0 * rng.normal(size=(n, 3))
    d = (target - o) * rng.uniform(0.5, 2.0, size=(n, 1))
    t, tet = reference_first_hits(mesh, iso, o, d)
    expected = _moller_trumbore(o, d, verts, tris)
    hit = np.isfinite(expected)
    assert 100 < hit.sum() < n  # both hits and misses
    assert np.array_equal(np.isfinite(t), hit)
    assert np.allclose(t[hit], expected[hit], rtol=1e-10, atol=1e-12)
    assert np.all(tet[~hit] == -1)
    x = o[hit] + t[hit, None] * d[hit]
    assert np.all(_barycentric(mesh, tet[hit], x) > -1e-9)
    assert np.allclose(_kuhn_value(vals, x), iso, atol=1e-10)


def test_reference_surface_on_tet_faces():
    # f = x - y vanishes on the plane x = y, which is made of tet faces of the cube grid
    pts = _grid_points((4, 4, 4), spacing=1.0, offset=0.0)
    mesh = cube_grid_tets(pts[..., 0] - pts[..., 1])
    rng = np.random.default_rng(5)
    n = 200
    o = np.column_stack([rng.uniform(0.2, 1.0, n), rng.uniform(2.0, 2.8, n), rng.uniform(0.2, 2.8, n)])
    d = np.column_stack([rng.uniform(0.5, 1.0, n), rng.uniform(-1.0, -0.5, n), rng.uniform(-0.1, 0.1, n)])
    t, tet = reference_first_hits(mesh, 0.0, o, d)
    analytic = (o[:, 1] - o[:, 0]) / (d[:, 0] - d[:, 1])
    inside_box = np.all((o + analytic[:, None] * d >= 0) & (o + analytic[:, None] * d <= 3), axis=1)
    assert inside_box.sum() > 150
    assert np.allclose(t[inside_box], analytic[inside_box], rtol=1e-12)
    assert np.all(tet[inside_box] >= 0)


def test_reference_surface_on_faces_of_a_rotated_grid():
    # the same plane of faces, rotated to non-representable coordinates: the two tets on either
    # side of the surface must agree about the sign of f - iso there, or rays slip through
    q, _ = np.linalg.qr(np.random.default_rng(11).normal(size=(3, 3)))
    grid = _grid_points((4, 4, 4), spacing=1.0, offset=0.0).reshape(-1, 3)
    base = cube_grid_tets(np.zeros((4, 4, 4)))
    mesh = tet_mesh(grid @ q.T + 0.1, base.tets, grid[:, 0] - grid[:, 1])
    rng = np.random.default_rng(12)
    n = 300
    lo = np.column_stack([rng.uniform(0.2, 1.0, n), rng.uniform(2.0, 2.8, n), rng.uniform(0.2, 2.8, n)])
    step = np.column_stack([rng.uniform(0.5, 1.0, n), rng.uniform(-1.0, -0.5, n), rng.uniform(-0.1, 0.1, n)])
    analytic = (lo[:, 1] - lo[:, 0]) / (step[:, 0] - step[:, 1])
    through = np.all((lo + analytic[:, None] * step > 0) & (lo + analytic[:, None] * step < 3), axis=1)
    t, tet = reference_first_hits(mesh, 0.0, lo @ q.T + 0.1, step @ q.T)
    assert through.sum() > 200
    assert np.all(np.isfinite(t[through]))
    assert np.allclose(t[through], analytic[through], rtol=1e-9)


def test_reference_chunks_agree():
    vals, _ = _sphere_field((5, 5, 5), radius=1.0)
    mesh = cube_grid_tets(vals, SPACING, OFFSET)
    rng = np.random.default_rng(6)
    o = rng.uniform(-3, 6, size=(40, 3))
    d = rng.normal(size=(40, 3))
    t_a, k_a = reference_first_hits(mesh, 0.05, o, d)
    t_b, k_b = reference_first_hits(mesh, 0.05, o, d, chunk=100)
    assert np.array_equal(t_a, t_b) and np.array_equal(k_a, k_b)
    assert np.isfinite(t_a).any()


def test_reference_bad_rays():
    mesh = tet_mesh(UNIT_TET, [[0, 1, 2, 3]], [0.0, 1.0, 0.0, 0.0])
    # the rays are checked by hits.validated_rays, as for every intersect
    with pytest.raises(ValueError, match="directions: expected non-zero"):
        reference_first_hits(mesh, 0.5, [0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match=r"origins: expected an array of shape \(N, 3\)"):
        reference_first_hits(mesh, 0.5, np.zeros((2, 2)), [1, 0, 0])
    with pytest.raises(ValueError, match=r"origins and directions: shapes differ, \(2, 3\) vs \(3, 3\)"):
        reference_first_hits(mesh, 0.5, np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match=r"tmax: expected a number or an array of shape \(2,\), got shape \(3,\)"):
        reference_first_hits(mesh, 0.5, np.zeros((2, 3)), np.ones((2, 3)), tmax=[1, 2, 3])
    with pytest.raises(ValueError, match="directions: contains non-finite values"):
        reference_first_hits(mesh, 0.5, [0, 0, 0], [np.nan, 0, 1])


# ----------------------------------------------------------- scattered points


def test_radius_ratio():
    regular = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    assert radius_ratio(regular, [[0, 1, 2, 3]]) == pytest.approx([1.0])
    assert radius_ratio(UNIT_TET, [[0, 1, 2, 3]])[0] == pytest.approx(3 * (3 - np.sqrt(3)) / 6 / (np.sqrt(3) / 2))
    flat = regular.copy()
    flat[:, 2] = [0, 0, 0, 0]
    assert radius_ratio(flat, [[0, 1, 2, 3]]).tolist() == [0.0]
    squashed = regular * [1, 1, 1e-4]
    assert 0 < radius_ratio(squashed, [[0, 1, 2, 3]])[0] < 1e-3


def test_from_scattered_analytic_function():
    rng = np.random.default_rng(7)
    pts = rng.uniform(-1, 1, size=(300, 3))
    f = np.sin(pts[:, 0]) + pts[:, 1] ** 2 - pts[:, 2]
    mesh = from_scattered(pts, f, min_quality=0.0)
    assert mesh.dropped == 0 and mesh.source == "scattered points"
    assert np.array_equal(mesh.points, pts) and np.array_equal(mesh.values, f)
    assert np.all(_det(mesh) > 0)
    # the Delaunay hull is convex: volumes add up to the hull's volume
    from scipy.spatial import ConvexHull

    assert mesh.tet_volumes().sum() == pytest.approx(ConvexHull(pts).volume)
    kept = from_scattered(pts, f)
    assert kept.dropped == mesh.num_tets - kept.num_tets
    assert np.all(radius_ratio(kept.points, kept.tets) >= 1e-3)
    # samples of a linear field: hits at iso lie on its plane
    grad = np.array([0.5, -1.0, 2.0])
    plane = from_scattered(pts, pts @ grad)
    o = rng.uniform(-1, 1, size=(50, 3)) * [1, 1, 0] + [0, 0, -3]
    t, tet = reference_first_hits(plane, 0.3, o, np.tile([0.1, 0.05, 1.0], (50, 1)))
    x = o + t[:, None] * [0.1, 0.05, 1.0]
    hit = np.isfinite(t)
    assert hit.sum() > 20 and np.allclose(x[hit] @ grad, 0.3, atol=1e-12)
    assert np.all(_barycentric(plane, tet[hit], x[hit]) > -1e-9)


def test_from_scattered_drops_slivers_of_nearly_cospherical_points():
    # a jittered grid: its cubes' 8 nearly cospherical corners give flat Delaunay tets
    rng = np.random.default_rng(8)
    g = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = g + rng.uniform(-1e-6, 1e-6, size=g.shape)
    vals = pts.sum(axis=1)
    # min_quality=0 still drops the (few) tets of the box sides' nearly coplanar points that are
    # degenerate by TetMesh's rule; the sliver rule drops many more
    everything = from_scattered(pts, vals, min_quality=0.0)
    assert everything.dropped <= 3
    q = radius_ratio(everything.points, everything.tets)
    assert (q < 1e-3).sum() > 50
    mesh = from_scattered(pts, vals)
    assert mesh.dropped == everything.dropped + (q < 1e-3).sum()
    assert mesh.num_tets + mesh.dropped == everything.num_tets + everything.dropped
    assert np.all(radius_ratio(mesh.points, mesh.tets) >= 1e-3)
    assert "dropped=" in repr(mesh)


def test_from_scattered_errors():
    with pytest.raises(TetMeshError, match="at least 4 points, got 3"):
        from_scattered(UNIT_TET[:3], np.zeros(3))
    plane = np.random.default_rng(9).random((10, 3)) * [1, 1, 0]
    with pytest.raises(TetMeshError, match="points: Delaunay"):
        from_scattered(plane, np.zeros(10))
    with pytest.raises(TetMeshError, match=r"min_quality: expected a number in \[0, 1\], got 2"):
        from_scattered(UNIT_TET, np.zeros(4), min_quality=2)
    with pytest.raises(TetMeshError, match=r"values: expected shape \(4,\)"):
        from_scattered(UNIT_TET, np.zeros(5))
    with pytest.raises(TetMeshError, match="min_quality: all 1 Delaunay tets"):
        from_scattered(UNIT_TET * [1, 1, 1e-5], np.zeros(4), min_quality=0.5)


# ------------------------------------------------------------------- files


def _write_vtu(path, point_data, cells=None):
    import meshio

    pts = _grid_points((2, 3, 3), spacing=1.0, offset=0.0).reshape(-1, 3)
    grid = cube_grid_tets(np.zeros((2, 3, 3)))
    if cells is None:
        cells = [("tetra", np.asarray(grid.tets)), ("triangle", np.asarray(grid.boundary_faces()[0]))]
    meshio.Mesh(pts, cells, point_data=point_data).write(path)
    return pts, grid


def test_load_tet_mesh_round_trip(tmp_path):
    rng = np.random.default_rng(10)
    f = rng.random(18)
    path = tmp_path / "mesh.vtu"
    pts, grid = _write_vtu(path, {"f": f})
    mesh = load_tet_mesh(path)
    assert mesh.source == str(path)
    assert np.allclose(mesh.points, pts) and np.array_equal(mesh.tets, grid.tets)
    assert np.array_equal(mesh.values, f)
    assert np.array_equal(mesh.neighbors, grid.neighbors)
    # values given directly, or picked by name among several
    assert np.array_equal(load_tet_mesh(path, values=2 * f).values, 2 * f)
    path2 = tmp_path / "two.vtu"
    _write_vtu(path2, {"f": f, "g": f[:, None] + 1})
    assert np.array_equal(load_tet_mesh(path2, values="g").values, f + 1)
    with pytest.raises(TetMeshError, match=r"values: expected the file's only point-data array .* 2 arrays: \['f', 'g'\]"):
        load_tet_mesh(path2)
    with pytest.raises(TetMeshError, match=r"no point-data array 'h'; the file has \['f', 'g'\]"):
        load_tet_mesh(path2, values="h")


def test_load_tet_mesh_errors(tmp_path, monkeypatch):
    with pytest.raises(VolumeFileError, match="no such file"):
        load_tet_mesh(tmp_path / "missing.vtu")
    bad = tmp_path / "bad.vtu"
    bad.write_text("not a mesh")
    with pytest.raises(TetMeshError, match="bad.vtu: not a mesh file meshio can read"):
        load_tet_mesh(bad)
    tri = tmp_path / "tri.vtu"
    _write_vtu(tri, {"f": np.zeros(18)}, cells=[("triangle", np.array([[0, 1, 2]]))])
    with pytest.raises(TetMeshError, match=r"tri.vtu: expected tetra cells, found \['triangle'\]"):
        load_tet_mesh(tri)
    none = tmp_path / "none.vtu"
    _write_vtu(none, {})
    with pytest.raises(TetMeshError, match="got 0 arrays"):
        load_tet_mesh(none)
    vec = tmp_path / "vec.vtu"
    _write_vtu(vec, {"v": np.zeros((18, 3))})
    with pytest.raises(TetMeshError, match=r"'v' expected scalar \(P,\), got shape \(18, 3\)"):
        load_tet_mesh(vec)
    # content errors name the file
    with pytest.raises(TetMeshError, match=r"none.vtu: values: expected shape \(18,\)"):
        load_tet_mesh(none, values=np.zeros(3))
    monkeypatch.setitem(sys.modules, "meshio", None)
    with pytest.raises(VolumeFileError, match=r'pip install "mitsuba-trilinear\[tet\]"'):
        load_tet_mesh(bad)


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    "points, tets, values, message",
    [
        (UNIT_TET[:, :2], [[0, 1, 2, 3]], np.zeros(4), r"points: expected shape \(P, 3\), got \(4, 2\)"),
        (np.array([["a"] * 3] * 4), [[0, 1, 2, 3]], np.zeros(4), "points: expected real numbers, got dtype <U1"),
        (np.vstack([UNIT_TET, [[np.nan, 0, 0]]]), [[0, 1, 2, 3]], np.zeros(5),
         r"points: expected finite coordinates, got 1 non-finite point\(s\), the first is point 4"),
        (UNIT_TET, [[0.0, 1, 2, 3]], np.zeros(4), "tets: expected integer vertex indices, got dtype float64"),
        (UNIT_TET, [[0, 1, 2]], np.zeros(4), r"tets: expected shape \(T, 4\) with T >= 1, got \(1, 3\)"),
        (UNIT_TET, np.zeros((0, 4), dtype=int), np.zeros(4), r"got \(0, 4\)"),
        (UNIT_TET, [[0, 1, 2, 3], [0, 1, 2, 4]], np.zeros(4),
         r"tets: expected vertex indices in \[0, 3\] \(4 points\), got tet 1 = \(0, 1, 2, 4\)"),
        (UNIT_TET, [[0, 1, -1, 3]], np.zeros(4), r"got tet 0 = \(0, 1, -1, 3\)"),
        (UNIT_TET, [[0, 1, 2, 1]], np.zeros(4), r"tets: expected 4 distinct vertices per tet, got tet 0 = \(0, 1, 2, 1\)"),
        (UNIT_TET, [[0, 1, 2, 3]], np.zeros(5), r"values: expected shape \(4,\) \(one value per point\), got \(5,\)"),
        (UNIT_TET, [[0, 1, 2, 3]], ["x"] * 4, "values: expected real numbers"),
        (np.vstack([UNIT_TET, [[0.5, 0.5, 0]]]), [[0, 1, 2, 3], [0, 1, 2, 4]], np.zeros(5),
         r"tets: 1 degenerate tet\(s\) .* the first is tet 1 = \(0, 1, 2, 4\)"),
        (np.vstack([UNIT_TET, [[0.2, 0.2, 1.0], [0.2, 0.2, -1.0]]]), [[0, 1, 2, 3], [0, 1, 2, 4], [0, 2, 1, 5]],
         np.zeros(6), r"tets: non-manifold face \(0, 1, 2\): shared by 3 tets \(0, 1, 2\)"),
        (np.vstack([UNIT_TET, [[0.2, 0.2, 1.0]]]), [[0, 1, 2, 3], [0, 1, 2, 4]], np.zeros(5),
         r"tets: tets 0 and 1 lie on the same side of their shared face \(0, 1, 2\), so they overlap"),
        (UNIT_TET, [[0, 1, 2, 3], [3, 2, 1, 0]], np.zeros(4), "overlap"),
    ],
)
def test_validation_errors(points, tets, values, message):
    with pytest.raises(TetMeshError, match=message):
        tet_mesh(points, tets, values)


def test_errors_name_the_source_and_are_value_errors():
    with pytest.raises(ValueError, match=r"^scan.vtu: values: expected shape \(4,\)"):
        tet_mesh(UNIT_TET, [[0, 1, 2, 3]], np.zeros(3), source="scan.vtu")


def test_valid_meshes_on_both_sides_of_a_face_are_accepted():
    pts = np.vstack([UNIT_TET, [[0.2, 0.2, -1.0]]])
    mesh = tet_mesh(pts, [[0, 1, 2, 3], [0, 1, 2, 4]], np.zeros(5))  # the second one is inverted: reordered
    assert np.all(_det(mesh) > 0)
    assert mesh.tets[1].tolist() == [0, 1, 4, 2]
    assert mesh.neighbors[0, 3] == 1 and mesh.neighbors[1, 2] == 0
    assert mesh.neighbor_face[0, 3] == 2 and mesh.neighbor_face[1, 2] == 3
    assert int((mesh.neighbors >= 0).sum()) == 2


def test_cube_grid_errors():
    with pytest.raises(ValueError, match="values_zyx: expected a 3-D array"):
        cube_grid_tets(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="values_zyx: every axis needs at least 2 samples"):
        cube_grid_tets(np.zeros((1, 3, 3)))
    with pytest.raises(ValueError, match="spacing: expected positive numbers"):
        cube_grid_tets(np.zeros((2, 2, 2)), spacing=(1, -1, 1))
