"""Hostile calls to the public numpy API: a right answer or a clear ValueError/TypeError,
and the object still usable (and unchanged) after a rejected call.

Hypothesis draws dtypes, shapes, strides, byte orders and contents (NaN, inf, constant),
iso values and rays (derandomized, as in ``test_fuzz_loaders``).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import mitsuba_trilinear as mt

import tests.test_fuzz_loaders  # noqa: F401  (registers and loads the hypothesis profiles)

DTYPES = st.sampled_from(["<f4", ">f4", "<f8", ">f8", "<f2", "u1", "i1", "<u2", ">i2", "<i4", "<u8", "?"])
SHAPES = st.one_of(hnp.array_shapes(min_dims=3, max_dims=3, min_side=0, max_side=7),
                   hnp.array_shapes(min_dims=0, max_dims=4, min_side=1, max_side=4))


def _rays(rng, n):
    o = rng.normal(size=(n, 3)) * 3
    return o, rng.uniform(-1, 1, (n, 3)) - o / 3


@st.composite
def arrays(draw):
    dtype = np.dtype(draw(DTYPES))
    shape = draw(SHAPES)
    elements = None
    if dtype.kind == "f":
        elements = st.floats(allow_nan=True, allow_infinity=True, width=min(8 * dtype.itemsize, 64))
    values = draw(hnp.arrays(dtype, shape, elements=elements))
    if draw(st.booleans()) and values.ndim == 3 and min(values.shape) > 1:
        values = values[::-1, :, ::2]  # strided, reversed views
    return values


def _safe_isosurface(values, iso):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # empty-surface warnings are part of the contract, not failures
        try:
            return mt.Isosurface(values, iso)
        except (ValueError, TypeError) as exc:
            assert str(exc) and "\n" not in str(exc).strip(), repr(exc)
            return None


@given(values=arrays(), iso=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-300, 300)))
def test_isosurface_of_any_array_is_right_or_refused(values, iso):
    surf = _safe_isosurface(values, iso)
    if surf is None:
        return
    rng = np.random.default_rng(0)
    o, d = _rays(rng, 64)
    hits = surf.intersect(o, d)
    assert hits.t.shape == (64,) and hits.normal.shape == (64, 3) and hits.cell.shape == (64,)
    hit = np.isfinite(hits.t)
    assert np.all(hits.t[hit] >= 0) and np.all(hits.cell[~hit] == -1)
    length = np.linalg.norm(hits.normal[hit], axis=1)
    assert np.all((np.abs(length - 1) < 1e-4) | (length == 0)), length  # unit, or zero where grad f = 0
    assert np.all(hits.normal[~hit] == 0)


def test_samples_beyond_float32_after_centring_do_not_break_the_store():
    """Found by the test above: float64 data spanning float32's range made brick bounds
    infinite in kernel units; those bricks were occupied but not stored (AssertionError)."""
    values = np.full((2, 2, 2), 6.80564714e38)
    values[0, 0, 0] = 0.0
    surf = mt.Isosurface(values, 0.0)
    assert surf.stored_bricks == 1
    o, d = _rays(np.random.default_rng(3), 100)
    hits = surf.intersect(o, d)
    assert hits.t.shape == (100,)


BAD_ISO = st.one_of(st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.just("iso"), st.just(None),
                    st.just([0.1, 0.2]), st.just(np.array([0.2, 0.3])))


@given(iso=BAD_ISO)
def test_bad_iso_changes_nothing(iso):
    vol = mt.data.blobs("cube", 16)
    surf = mt.Isosurface(vol.values, 0.25, spacing=vol.spacing, offset=vol.offset)
    o, d = _rays(np.random.default_rng(1), 200)
    before = surf.intersect(o, d)
    try:
        surf.set_iso(iso)
    except (ValueError, TypeError) as exc:
        assert str(exc) and "\n" not in str(exc).strip()
    else:
        pytest.fail(f"set_iso({iso!r}) was accepted")
    after = surf.intersect(o, d)
    np.testing.assert_array_equal(before.t, after.t)
    assert surf.iso == 0.25


RAY_ARRAYS = st.one_of(
    hnp.arrays(np.float64, st.tuples(st.integers(0, 5), st.just(3)),
               elements=st.floats(allow_nan=True, allow_infinity=True)),
    hnp.arrays(np.float32, st.tuples(st.integers(0, 5), st.integers(1, 4))),
    hnp.arrays(np.float64, st.integers(0, 6)),
    st.just("rays"), st.just(None), st.just([[0, 0, 1]]),
)
BOUNDS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none(),
                   hnp.arrays(np.float64, st.integers(0, 6), elements=st.floats(allow_nan=True)))


@given(origins=RAY_ARRAYS, directions=RAY_ARRAYS, tmin=BOUNDS, tmax=BOUNDS)
def test_intersect_with_any_rays_is_right_or_refused(origins, directions, tmin, tmax):
    vol = mt.data.blobs("cube", 16)
    surf = mt.Isosurface(vol.values, 0.25, spacing=vol.spacing, offset=vol.offset)
    try:
        hits = surf.intersect(origins, directions, tmin, tmax)
    except (ValueError, TypeError) as exc:
        assert str(exc) and "\n" not in str(exc).strip(), repr(exc)
    else:
        n = hits.t.shape[0]
        assert hits.normal.shape == (n, 3) and hits.cell.shape == (n,) and hits.local.shape == (n, 3)
    o, d = _rays(np.random.default_rng(2), 50)
    assert np.isfinite(surf.intersect(o, d).t).any()  # still usable


# -- tetrahedral meshes -------------------------------------------------------------------

CUBE_POINTS = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
CUBE_TETS = np.array([[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]])


@st.composite
def meshes(draw):
    """The cube's six tetrahedra, damaged: points, indices or values changed in type, shape
    or content."""
    points, tets, values = CUBE_POINTS.copy(), CUBE_TETS.copy(), CUBE_POINTS.sum(axis=1)
    which = draw(st.sampled_from(["points", "tets", "values", "none"]))
    if which == "points":
        points = draw(st.one_of(
            hnp.arrays(np.float64, (8, 3), elements=st.floats(-2, 2) | st.sampled_from([np.nan, np.inf])),
            hnp.arrays(np.float64, st.tuples(st.integers(0, 9), st.integers(1, 4))),
            st.just(points.astype(np.float32)), st.just(points[:, :2])))
    elif which == "tets":
        tets = draw(st.one_of(
            hnp.arrays(np.int64, (6, 4), elements=st.integers(-2, 9)),
            hnp.arrays(np.int32, st.tuples(st.integers(0, 7), st.integers(1, 5)), elements=st.integers(0, 7)),
            st.just(tets.astype(np.float64) + 0.5), st.just(tets[:, :3])))
    elif which == "values":
        values = draw(st.one_of(
            hnp.arrays(np.float64, st.integers(0, 10), elements=st.floats(allow_nan=True, allow_infinity=True)),
            hnp.arrays(np.float64, 8, elements=st.floats(allow_nan=True, allow_infinity=True)),
            st.just(values.astype(np.int16)), st.just(values[:, None])))
    return points, tets, values


@given(mesh=meshes(), iso=st.floats(allow_nan=True, allow_infinity=True))
def test_tetrahedral_surfaces_of_any_mesh_are_right_or_refused(mesh, iso):
    points, tets, values = mesh
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            surf = mt.TetIsosurface(mt.TetMesh(points, tets, values), iso)
        except (ValueError, TypeError) as exc:
            assert str(exc) and "\n" not in str(exc).strip(), repr(exc)
            return
    o, d = _rays(np.random.default_rng(4), 64)
    hits = surf.intersect(o + 0.5, d)
    hit = np.isfinite(hits.t)
    assert np.all(hits.cell[~hit] == -1) and np.all((hits.cell[hit] >= 0) & (hits.cell[hit] < len(tets)))


# -- scene parameters of the trilinear and tetrahedral shapes ------------------------------

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)
TET_MESH = mt.TetMesh(CUBE_POINTS, CUBE_TETS, CUBE_POINTS.sum(axis=1) / 3)


@st.composite
def updates(draw, kind: str):
    """One hostile ``params`` change of a ``kind`` shape ``blob``: key and value."""
    import mitsuba as mi

    samples = "data" if kind == "trilinear" else "values"
    key = draw(st.sampled_from(["iso", samples, "to_world", "clip_point", "clip_normal", "clip_min", "clip_max"]))
    if key == "iso":
        return key, mi.Float(draw(st.lists(FLOATS, min_size=0, max_size=3)))
    if key == "data":
        shape = draw(st.sampled_from([(16, 16, 16), (16, 16, 15), (3, 3), (16, 16, 16, 1), (0, 16, 16)]))
        return key, mi.TensorXf(draw(hnp.arrays(np.float32, shape, elements=FLOATS)))
    if key == "values":
        count = draw(st.sampled_from([len(CUBE_POINTS), len(CUBE_POINTS) - 1, 0, 1, 2 * len(CUBE_POINTS)]))
        return key, mi.Float(draw(hnp.arrays(np.float32, count, elements=FLOATS)))
    if key == "to_world":
        matrix = draw(hnp.arrays(np.float32, (4, 4), elements=st.floats(-3, 3, width=32) | st.just(np.nan)))
        return key, mi.Transform4f(matrix)
    point = draw(st.lists(FLOATS, min_size=3, max_size=3))
    return key, (mi.Vector3f if key == "clip_normal" else mi.Point3f)(*point)


def _shape_scene(kind: str):
    import mitsuba as mi

    from tests.helpers.scenes import blob_scene

    if kind == "trilinear":
        values = mt.data.blobs("cube", 16).values.astype(np.float32)
        shape = {"type": "trilinear", "data": mi.TensorXf(values), "iso": 0.4}
    else:
        shape = {"type": "tetrahedral", "mesh": TET_MESH, "iso": 0.5}
    return blob_scene({**shape, "bsdf": {"type": "diffuse"}})


def _check_update(kind: str, change) -> None:
    import mitsuba as mi

    scene = _shape_scene(kind)
    (shape,) = [s for s in scene.shapes() if s.id() == "blob"]
    rng = np.random.default_rng(5)
    o = rng.normal(size=(200, 3)) * 3
    d = rng.uniform(0.1, 0.9, (200, 3)) - o  # at points of the unit cube, which both shapes fill
    before, bbox = shape.isosurface.intersect(o, d).t, scene.bbox()
    key, value = change
    params = mi.traverse(scene)
    params[f"blob.{key}"] = value
    try:
        params.update()
    except ValueError as exc:
        assert str(exc).startswith(f"{kind} shape 'blob' parameter ") and "\n" not in str(exc), str(exc)
        np.testing.assert_array_equal(shape.isosurface.intersect(o, d).t, before)
        assert scene.bbox() == bbox
    else:
        hits = shape.isosurface.intersect(o, d)  # usable in its new state
        assert np.all(np.isinf(hits.t) == (hits.cell == -1))


@given(change=updates("trilinear"))
def test_hostile_parameter_updates_are_applied_or_refused_cleanly(change):
    _check_update("trilinear", change)


@given(change=updates("tetrahedral"))
def test_hostile_tetrahedral_parameter_updates_are_applied_or_refused_cleanly(change):
    _check_update("tetrahedral", change)


# -- the one-shot intersect_rays -------------------------------------------------------------

TRIPLES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2, 2),
                    st.lists(st.floats(-3, 3) | st.just(np.nan), min_size=0, max_size=4))


@given(spacing=TRIPLES, offset=TRIPLES,
       method=st.sampled_from(["interval", "march", "nope", 3]),
       extra=st.sampled_from([{}, {"depth": 8}, {"depth": -1}, {"bogus": 1}]))
def test_intersect_rays_with_any_placement_and_method_is_right_or_refused(spacing, offset, method, extra):
    values = mt.data.blobs("cube", 12).values
    o, d = _rays(np.random.default_rng(6), 64)
    try:
        hits = mt.intersect_rays(values, 0.4, o, d, spacing=spacing, offset=offset, method=method, **extra)
    except (ValueError, TypeError) as exc:
        assert str(exc) and "\n" not in str(exc).strip(), repr(exc)
        return
    hit = np.isfinite(hits.t)
    assert np.all(hits.t[hit] >= 0) and np.all(hits.cell[~hit] == -1)
    if method == "interval" and not extra:  # accepted placements are placed right: the float64 reference
        from mitsuba_trilinear.grid.reference import reference_crossings
        from tests.helpers.accuracy import compare

        ref = reference_crossings(values, 0.4, o, d, spacing=spacing, offset=offset)
        cmp = compare("intersect_rays", hits, ref, values, 0.4, o, d)
        assert not (cmp.fn.any() or cmp.fp.any() or cmp.wrong.any()), cmp.report()


@pytest.mark.parametrize("spacing", [2.764878000799215e37, 1e-13, (1, 1, 1e13)])
def test_cell_sizes_beyond_the_kernels_float32_range_are_refused(spacing):
    # found by the fuzz profile: at a spacing of 2.8e37 the grid-space directions fell
    # below float32's normal range and a hit of the float64 reference was missed
    with pytest.raises(ValueError, match=r"spacing: expected cell sizes within \[1e-12, 1e\+12\]"):
        mt.intersect_rays(mt.data.blobs("cube", 12).values, 0.4, [[0, 0, -5.0]], [[0, 0, 1.0]], spacing=spacing)


@pytest.fixture
def sparse_dir(tmp_path):
    """``tmp_path``, rid of its raw files after the test: they are sparse but gigabytes
    long, and pytest keeps the directories of its last runs."""
    yield tmp_path
    for path in tmp_path.glob("*.raw"):
        path.unlink()


def _sparse_raw(path, dims, blob=None):
    """A raw uint8 file of ``dims`` (x, y, z) samples, zero but for a cube of 255 from
    ``blob`` (x, y, z; 6 samples a side, cut at the grid's end): sparse on disk, written row by row."""
    nx, ny, nz = dims
    with open(path, "wb") as f:
        f.truncate(nx * ny * nz)
        if blob is not None:
            x, y, z = blob
            for k in range(z, min(z + 6, nz)):
                for j in range(y, min(y + 6, ny)):
                    f.seek((k * ny + j) * nx + x)
                    f.write(b"\xff" * min(6, nx - x))
    return path


def test_grids_beyond_the_kernels_indices_are_refused_before_reading(sparse_dir):
    dims = (2049, 1025, 1040)  # 2.2 GB, sparse: one brick word per cell exceeds the 31-bit word index
    vol = mt.load_volume(_sparse_raw(sparse_dir / "wide.raw", dims), dims=dims, dtype="uint8")
    with pytest.raises(ValueError, match=r"wide.raw: 2049x1025x1040 samples make 2178940928 brick words with "
                                         r"macrocell 1; expected at most 2147483647: use larger macrocells"):
        mt.Isosurface(vol, 128, macrocell=1)
    dims = (2**24 + 1, 2, 2)  # float32 grid coordinates no longer name every cell
    vol = mt.load_volume(_sparse_raw(sparse_dir / "long.raw", dims), dims=dims, dtype="uint8")
    with pytest.raises(ValueError, match=r"long.raw: 16777217x2x2 samples; expected at most 16777216 per axis"):
        mt.Isosurface(vol, 128)


def test_cell_indices_of_grids_past_2_32_cells_are_64_bit():
    """Hits of grids of more than 2^32 - 1 cells carry 64-bit flat cell indices, which map
    back to the cells exactly; smaller grids keep 32-bit ones."""
    import drjit as dr
    import mitsuba as mi

    from mitsuba_trilinear.grid import kernel

    for res, wide in (((2049, 2049, 1024), False), ((2049, 2049, 1025), True), ((40001, 30001, 9001), True)):
        assert (kernel.hit_type(res) is kernel.WideGridHit) == wide
        last = [n - 2 for n in res]
        cells = mi.Vector3i([0, last[0], 17, last[0]], [0, last[1], 3, 0], [0, last[2], 1, last[2]])
        flat = kernel.flat_cell(res, cells)
        assert dr.type_v(flat) == (dr.VarType.UInt64 if wide else dr.VarType.UInt32)
        expected = [(int(k) * (res[1] - 1) + int(j)) * (res[0] - 1) + int(i) for i, j, k in zip(*(np.array(c) for c in cells))]
        assert [int(v) for v in np.array(flat)] == expected
        assert np.array_equal(np.array(kernel.cell_coordinates(res, flat)), np.array(cells))


@pytest.mark.slow
def test_a_grid_of_more_than_2_32_cells_is_traced(sparse_dir):
    """A 4.3 GB scan (sparse on disk) of more cells than a 32-bit index names: a hit in
    its last layer of cells has the cell index, normal and coordinates of the crossing."""
    dims = (2049, 2049, 1026)
    vol = mt.load_volume(_sparse_raw(sparse_dir / "huge.raw", dims, blob=(2030, 2030, 1025)), dims=dims,
                         dtype="uint8")
    surf = mt.Isosurface(vol, 127.5)
    assert surf.stored_bricks < 100  # only the blob's bricks
    hits = surf.intersect([[2032.5, 2033.5, -5.0], [10.0, 10.0, -5.0]], [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    # the field rises from 0 (z = 1024) to 255 (z = 1025, the last layer): the crossing at z = 1024.5
    np.testing.assert_allclose(hits.t, [1029.5, np.inf], rtol=1e-6)
    expected = (1024 * (dims[1] - 1) + 2033) * (dims[0] - 1) + 2032
    assert expected > 2**32 and hits.cell.dtype == np.int64 and hits.cell.tolist() == [expected, -1]
    np.testing.assert_allclose(hits.normal[0], [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(hits.local[0], [0.5, 0.5, 0.5], atol=1e-5)
    # the same scan as a Mitsuba shape (placed at its grid coordinates): the interaction's
    # point, and Mitsuba's 32-bit primitive index holding the cell's low 32 bits
    import mitsuba as mi
    from mitsuba_trilinear.plugins.base import iso_shapes

    scene = mi.load_dict({"type": "scene", "blob": {
        "type": "trilinear", "filename": str(sparse_dir / "huge.raw"), "dims": "2049, 2049, 1026", "dtype": "uint8",
        "iso": 127.5, "placement": "volume"}})
    (shape,) = iso_shapes(scene)
    ray = mi.Ray3f(mi.Point3f([2032.5, 10.0], [2033.5, 10.0], [-5.0, -5.0]), mi.Vector3f(0.0, 0.0, 1.0))
    si = shape.compute_interaction(ray, shape.intersect_preliminary(ray))
    np.testing.assert_allclose(np.array(si.t), [1029.5, np.inf], rtol=1e-6)
    np.testing.assert_allclose(np.array(si.p)[:, 0], [2032.5, 2033.5, 1024.5], rtol=1e-6)
    assert np.array(si.prim_index).tolist() == [expected % 2**32, 0]


@pytest.mark.slow
def test_cells_past_2_31_are_named_by_their_index(sparse_dir):
    """A grid of more than 2^31 cells (2.2 GB, sparse on disk): the hit's cell index, its
    normal and its coordinates come out right where a signed 32-bit index would wrap."""
    dims = (2049, 1025, 1040)
    vol = mt.load_volume(_sparse_raw(sparse_dir / "big.raw", dims, blob=(2030, 1000, 1030)), dims=dims,
                         dtype="uint8")
    surf = mt.Isosurface(vol, 127.5)
    hits = surf.intersect([[2032.5, 1002.5, -5.0]], [[0.0, 0.0, 1.0]])
    # the field rises from 0 (z = 1029) to 255 (z = 1030): the crossing at z = 1029.5
    np.testing.assert_allclose(hits.t, [1034.5], rtol=1e-6)
    expected = (1029 * (dims[1] - 1) + 1002) * (dims[0] - 1) + 2032
    assert expected > 2**31 and hits.cell.dtype == np.int64 and int(hits.cell[0]) == expected
    np.testing.assert_allclose(hits.normal, [[0.0, 0.0, -1.0]], atol=1e-6)
    np.testing.assert_allclose(hits.local, [[0.5, 0.5, 0.5]], atol=1e-5)


@pytest.mark.parametrize("spacing", [1e-12, 1e12, (1e-12, 1, 1e12)])
def test_cell_sizes_at_the_kernels_limits_are_right(spacing):
    from mitsuba_trilinear.grid.reference import reference_crossings
    from tests.helpers.accuracy import compare

    values = mt.data.blobs("cube", 12).values
    size = np.broadcast_to(np.asarray(spacing, float), 3) * 11
    rng = np.random.default_rng(8)
    o = (rng.normal(size=(400, 3)) * 2 + 0.5) * size
    d = (rng.uniform(0.2, 0.8, (400, 3)) * size - o)
    hits = mt.intersect_rays(values, 0.4, o, d, spacing=spacing)
    ref = reference_crossings(values, 0.4, o, d, spacing=spacing)
    cmp = compare("limits", hits, ref, values, 0.4, o, d)
    assert np.isfinite(ref.t_first).sum() > 50
    assert not (cmp.fn.any() or cmp.fp.any() or cmp.wrong.any()), cmp.report()
