"""Volume data, loaders and their error messages."""

from __future__ import annotations

import struct

import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear.hits import PACKET
from mitsuba_trilinear.io.formats import write_vol
from mitsuba_trilinear.io.volumes import VolumeFileError
from tests.helpers.dicom import ct_slice, dicom_dataset


def _vol_bytes(nx, ny, nz, channels=1, version=3, encoding=1, magic=b"VOL", data=None):
    header = struct.pack("<3sBi3ii6f", magic, version, encoding, nx, ny, nz, channels, 0, 0, 0, 1, 2, 3)
    if data is None:
        data = np.arange(nx * ny * nz * channels, dtype="<f4")
    return header + np.asarray(data, "<f4").tobytes()


def test_volume_placement_and_conversion():
    values = np.arange(24, dtype=np.int16).reshape(2, 3, 4)
    vol = mt.Volume(values, spacing=(0.5, 1.0, 2.0), offset=(1, 2, 3))
    assert vol.values.dtype == np.int16 and vol.values.flags.c_contiguous  # exact in float32: kept
    assert vol.shape == (2, 3, 4) and vol.resolution == (4, 3, 2)
    assert vol.extent == (1.5, 2.0, 2.0)
    assert mt.Volume(values, spacing=2).spacing == (2.0, 2.0, 2.0)


@pytest.mark.parametrize(
    "values, message",
    [
        (np.zeros((4, 4)), "expected a 3-D array indexed \\[z, y, x\\], got 2-D"),
        (np.zeros((2, 2, 2, 2)), "got 4-D"),
        (np.zeros((4, 1, 4)), "at least 2 samples"),
        (np.array([["a"]] * 2), "numeric array"),
        (np.zeros((2, 2, 2), complex), "real values"),
    ],
)
def test_bad_values(values, message):
    with pytest.raises(ValueError, match=message):
        mt.Volume(values)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"spacing": (1, 0, 1)}, "spacing: expected positive"),
        ({"spacing": (1, 1)}, "spacing: expected 3 numbers"),
        ({"offset": (0, np.nan, 0)}, "offset: expected finite"),
    ],
)
def test_bad_placement(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mt.Volume(np.zeros((2, 2, 2)), **kwargs)


@pytest.mark.parametrize("iso", [np.nan, np.inf, -np.inf, "abc", None])
def test_bad_iso(iso):
    with pytest.raises(ValueError, match="iso: expected a"):
        mt.Isosurface(np.zeros((2, 2, 2)), iso)
    surf = mt.Isosurface(np.zeros((2, 2, 2)), 0.5)
    with pytest.raises(ValueError, match="iso: expected a"):
        surf.set_iso(iso)


def test_bad_options():
    values = np.zeros((3, 3, 3))
    with pytest.raises(ValueError, match="method: expected one of interval, marmitt, neubauer, analytic, march, got 'newton'"):
        mt.Isosurface(values, 0, method="newton")
    with pytest.raises(TypeError, match="unknown option\\(s\\) stepsize for method 'interval'; expected: depth, tol"):
        mt.Isosurface(values, 0, stepsize=1)
    with pytest.raises(TypeError, match="unknown option\\(s\\) depth for method 'analytic'; expected: none"):
        mt.Isosurface(values, 0, method="analytic", depth=3)
    with pytest.raises(ValueError, match="depth: expected an integer in \\[1, 22\\], got 0"):
        mt.Isosurface(values, 0, depth=0)
    with pytest.raises(ValueError, match="tol: expected a finite number of cells >= 0"):
        mt.Isosurface(values, 0, tol=-1)
    with pytest.raises(ValueError, match="step: expected a finite number of cells > 0, got 0"):
        mt.Isosurface(values, 0, method="march", step=0)
    with pytest.raises(ValueError, match="iterations: expected an integer in \\[0, 64\\], got 1.5"):
        mt.Isosurface(values, 0, method="neubauer", iterations=1.5)
    with pytest.raises(ValueError, match="normals: expected one of analytic, smooth"):
        mt.Isosurface(values, 0, normals="flat")
    for bad in (-1, 0, 2.5, True):
        with pytest.raises(ValueError, match="macrocell: expected an integer >= 1"):
            mt.Isosurface(values, 0, macrocell=bad)
    surf = mt.Isosurface(values, 0, method="march", step=0.25)
    assert surf.options == {"step": 0.25, "refine": 10, "normals": "analytic", "macrocell": 4, "iso_range": None}


def test_bad_rays():
    surf = mt.Isosurface(np.zeros((3, 3, 3)), 0.5)
    with pytest.raises(ValueError, match="origins: expected an array of shape \\(N, 3\\), got shape \\(2, 2\\)"):
        surf.intersect(np.zeros((2, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="directions: contains non-finite"):
        surf.intersect(np.zeros((1, 3)), [[np.nan, 0, 1]])
    with pytest.raises(ValueError, match="shapes differ"):
        surf.intersect(np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="tmax: expected a number or an array of shape \\(2,\\)"):
        surf.intersect(np.zeros((2, 3)), np.ones((2, 3)), tmax=np.ones(3))
    empty = surf.intersect(np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty.t.shape == (0,) and empty.normal.shape == (0, 3)


@pytest.mark.parametrize("kind", ["grid", "tetrahedral"])
def test_hits_have_the_documented_fields(kind):
    from mitsuba_trilinear.tet.build import cube_grid_tets

    z, y, x = np.meshgrid(*(np.arange(9.0),) * 3, indexing="ij")
    values = np.sqrt((x - 4) ** 2 + (y - 4) ** 2 + (z - 4) ** 2)  # grid units, [z, y, x]
    surf = mt.Isosurface(values, 2.4) if kind == "grid" else mt.TetIsosurface(cube_grid_tets(values), 2.4)
    o = np.array([[-3.0, 4.1, 4.05], [-3.0, 12.0, 4.0], [4.0, 4.0, 4.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    hits = surf.intersect(o, d)
    assert hits.t.dtype == np.float32 and hits.t.shape == (3,)
    assert hits.cell.dtype == np.int64 and hits.cell[1] == -1 and np.all(hits.cell[[0, 2]] >= 0)
    assert hits.hit.tolist() == [True, False, True]
    for field in (hits.normal, hits.local):
        # rows of one buffer, as documented: a row's components adjacent, rows PACKET floats apart
        assert field.dtype == np.float32 and field.shape == (3, 3)
        assert field.strides == (4 * PACKET, 4)
        assert np.all(field[1] == 0)
    address = lambda a: a.__array_interface__["data"][0]  # noqa: E731
    assert address(hits.local) == address(hits.normal) + 12  # columns 3..5 of the normals' rows
    np.testing.assert_allclose(np.linalg.norm(hits.normal[[0, 2]], axis=1), 1.0, rtol=1e-5)
    # the sphere's normal points inward, toward lower values
    assert hits.normal[0, 0] > 0.9 and hits.normal[2, 2] < -0.9



def test_hit_rows_of_calls_with_other_ray_counts(monkeypatch):
    """Every call writes its own rows (the frozen kernel is replayed for each ray count),
    and only small calls leave their lane index behind."""
    from mitsuba_trilinear import hits as mt_hits

    monkeypatch.setattr(mt_hits, "KEPT_LANES", 100)
    vol = mt.data.blobs("cube", 17)
    surf = mt.Isosurface(vol, 0.25)
    rng = np.random.default_rng(3)
    o, d = rng.uniform(-2, 2, (300, 3)), rng.normal(size=(300, 3))
    whole = surf.intersect(o, d)
    for n in (300, 37, 100, 101, 300, 5):
        part = surf.intersect(o[:n], d[:n])
        for field in ("t", "normal", "cell", "local"):
            np.testing.assert_array_equal(getattr(part, field), getattr(whole, field)[:n])
        assert list(mt_hits._LANES) == ([n] if n <= 100 else [])


@pytest.mark.parametrize("kind", ["grid", "tetrahedral"])
def test_a_number_for_a_bound_is_that_value_for_every_ray(kind):
    """Scalar bounds reach the kernel as one value (no array of copies); the hits are
    those of the same bounds given per ray, in calls of either kind in any order."""
    from mitsuba_trilinear.tet.build import cube_grid_tets

    vol = mt.data.blobs("cube", 13)
    surf = mt.Isosurface(vol, 0.3) if kind == "grid" else mt.TetIsosurface(cube_grid_tets(vol.values, vol.spacing,
                                                                                          vol.offset), 0.3)
    rng = np.random.default_rng(4)
    o, d = rng.uniform(-2, 2, (500, 3)), rng.normal(size=(500, 3))
    for tmin, tmax in ((0.0, np.inf), (0.5, 2.5), (0.0, np.inf), (1.0, 1.5)):
        scalar = surf.intersect(o, d, tmin=tmin, tmax=tmax)
        per_ray = surf.intersect(o, d, tmin=np.full(500, tmin), tmax=np.full(500, tmax))
        for field in ("t", "normal", "cell", "local"):
            np.testing.assert_array_equal(getattr(scalar, field), getattr(per_ray, field))
        hit = np.isfinite(scalar.t)
        assert hit.any() and np.all((scalar.t[hit] >= tmin) & (scalar.t[hit] <= tmax))

def test_shared_cache_makes_outside_its_lock_and_keeps_the_first_value():
    """The one cache of loaded volumes, data sets and device copies: a thread making a value
    holds no lock (another thread is served meanwhile), the first value stored wins, and an
    entry lasts only while its value is used."""
    import gc
    import threading

    from mitsuba_trilinear.cache import SharedCache

    class Value:
        pass

    cache: SharedCache = SharedCache()
    making, served = threading.Event(), threading.Event()

    def slow() -> Value:
        making.set()
        assert served.wait(10)  # would time out if making held the lock
        return Value()

    got = {}
    thread = threading.Thread(target=lambda: got.setdefault("slow", cache.get_or_make("k", slow)))
    thread.start()
    assert making.wait(10)
    other = cache.get_or_make("other", Value)
    first = cache.get_or_make("k", Value)  # stored while slow() still runs
    served.set()
    thread.join(10)
    assert got["slow"] is first and cache.get("k") is first and cache.get("other") is other
    got.clear()
    del first, other
    gc.collect()
    assert cache.get("k") is None and cache.get("other") is None
    kept = SharedCache(weak=False)
    assert kept.get_or_make("k", lambda: (1, 2)) == (1, 2) and kept.get("k") == (1, 2)  # tuples: not weakly referable


def test_npy_roundtrip_and_errors(tmp_path):
    values = np.random.default_rng(0).random((3, 4, 5)).astype(np.float32)
    np.save(tmp_path / "v.npy", values)
    vol = mt.load_volume(tmp_path / "v.npy", spacing=(1, 2, 3))
    np.testing.assert_array_equal(vol.values, values)
    assert vol.spacing == (1.0, 2.0, 3.0)

    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(VolumeFileError, match="obj.npy: holds Python objects"):
        mt.load_volume(tmp_path / "obj.npy")

    raw = (tmp_path / "v.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(VolumeFileError, match="cut.npy"):
        mt.load_volume(tmp_path / "cut.npy")

    (tmp_path / "junk.npy").write_bytes(b"not numpy at all")
    with pytest.raises(VolumeFileError, match="junk.npy"):
        mt.load_volume(tmp_path / "junk.npy")

    np.save(tmp_path / "flat.npy", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="flat.npy: expected a 3-D array"):
        mt.load_volume(tmp_path / "flat.npy")

    with pytest.raises(VolumeFileError, match="missing.npy: no such file"):
        mt.load_volume(tmp_path / "missing.npy")
    with pytest.raises(VolumeFileError, match="unsupported volume format"):
        mt.load_volume(tmp_path / "v.xyz")


def test_vol_roundtrip(tmp_path):
    values = np.random.default_rng(1).random((3, 4, 5)).astype(np.float32)
    vol = mt.Volume(values, spacing=(0.5, 0.25, 2.0), offset=(-1, 0, 3))
    write_vol(tmp_path / "v.vol", vol)
    back = mt.load_volume(tmp_path / "v.vol")
    np.testing.assert_array_equal(back.values, values)
    np.testing.assert_allclose(back.spacing, vol.spacing, rtol=1e-6)
    np.testing.assert_allclose(back.offset, vol.offset, rtol=1e-6)


def test_vol_layout_matches_mitsuba(tmp_path):
    """Mitsuba's own gridvolume reads our .vol with the same [z, y, x] indexing."""
    import drjit as dr
    import mitsuba as mi

    values = np.random.default_rng(2).random((3, 4, 5)).astype(np.float32)
    path = tmp_path / "m.vol"
    write_vol(path, mt.Volume(values))
    grid = mi.VolumeGrid(str(path))
    np.testing.assert_array_equal(np.array(grid).reshape(3, 4, 5), values)
    assert tuple(grid.size()) == (5, 4, 3)
    del dr


@pytest.mark.parametrize(
    "blob, message",
    [
        (_vol_bytes(2, 2, 2, channels=3), "3 channels, expected 1"),
        (_vol_bytes(2, 2, 2)[:-4], "truncated data"),
        (_vol_bytes(2, 2, 2)[:20], "truncated header"),
        (_vol_bytes(2, 2, 2, magic=b"XYZ"), "not a Mitsuba .vol file"),
        (_vol_bytes(2, 2, 2, version=2), "version 2"),
        (_vol_bytes(2, 2, 2, encoding=2), "encoding 2"),
        (_vol_bytes(1, 2, 2), "at least 2 samples"),
    ],
)
def test_bad_vol(tmp_path, blob, message):
    path = tmp_path / "bad.vol"
    path.write_bytes(blob)
    with pytest.raises(VolumeFileError, match=f"bad.vol: .*{message}"):
        mt.load_volume(path)




def test_npz_archives(tmp_path):
    values = np.random.default_rng(1).random((3, 4, 5)).astype(np.float32)
    one = tmp_path / "one.npz"
    np.savez_compressed(one, density=values)
    vol = mt.load_volume(one, spacing=(0.5, 1, 2))
    np.testing.assert_array_equal(vol.values, values)
    assert vol.spacing == (0.5, 1.0, 2.0) and vol.source.endswith("one.npz[density]")
    two = tmp_path / "two.npz"
    np.savez(two, a=values, b=2 * values)
    np.testing.assert_array_equal(mt.load_volume(two, key="b").values, 2 * values)
    with pytest.raises(VolumeFileError, match=r"two.npz: holds 2 arrays \(a, b\); choose one with key="):
        mt.load_volume(two)
    with pytest.raises(VolumeFileError, match=r"two.npz: no array 'c'; it holds a, b"):
        mt.load_volume(two, key="c")
    pickled = tmp_path / "objects.npz"
    np.savez(pickled, v=np.array([{"x": 1}], dtype=object))
    with pytest.raises(VolumeFileError, match="objects.npz: array 'v': holds Python objects"):
        mt.load_volume(pickled)
    single = tmp_path / "single.npz"
    np.save(tmp_path / "single.npy", values)
    (tmp_path / "single.npy").rename(single)
    with pytest.raises(VolumeFileError, match="single.npz: is a single .npy array"):
        mt.load_volume(single)


@pytest.mark.parametrize("dtype, order", [("uint16", "little"), ("uint16", "big"), ("int16", "big"),
                                          ("float32", "little"), ("float64", "big"), ("uint8", "little")])
def test_raw_samples(tmp_path, dtype, order):
    values = (np.random.default_rng(2).random((3, 4, 5)) * 100).astype(dtype)
    path = tmp_path / "scan.raw"
    header = b"HDR!" * 4
    path.write_bytes(header + values.astype(np.dtype(dtype).newbyteorder("<" if order == "little" else ">")).tobytes())
    vol = mt.load_volume(path, dims=(5, 4, 3), dtype=dtype, byte_order=order, header_bytes=16, spacing=(1, 1, 2.5))
    np.testing.assert_array_equal(vol.values, values.astype(vol.values.dtype))
    assert vol.shape == (3, 4, 5) and vol.spacing == (1.0, 1.0, 2.5)


@pytest.mark.parametrize("options, message", [
    ({}, "raw data needs dims=\\(nx, ny, nz\\) and dtype="),
    ({"dims": (5, 4, 6), "dtype": "uint16"}, "120 bytes, expected 240 for 5x4x6 uint16 samples after 0 header bytes"),
    ({"dims": (5, 4), "dtype": "uint8"}, "dims: expected three integers"),
    ({"dims": (5, 4, 1), "dtype": "uint8"}, "dims 5x4x1, expected at least 2 samples per axis"),
    ({"dims": (5, 4, 3), "dtype": "complex64"}, "dtype: expected an integer or float type"),
    ({"dims": (5, 4, 3), "dtype": "nonsense"}, "dtype: not a NumPy type name"),
    ({"dims": (5, 4, 3), "dtype": "uint8", "byte_order": "middle"}, "byte_order: expected 'little' or 'big'"),
    ({"dims": (5, 4, 3), "dtype": "uint8", "header_bytes": -1}, "header_bytes: expected an integer >= 0"),
])
def test_raw_errors_name_the_file_and_parameter(tmp_path, options, message):
    path = tmp_path / "bad.raw"
    path.write_bytes(bytes(120))
    with pytest.raises(VolumeFileError, match=f"bad.raw: {message}"):
        mt.load_volume(path, **options)


def _nifti(tmp_path, name, data, affine, slope=None, inter=None):
    nib = pytest.importorskip("nibabel")
    img = nib.Nifti1Image(data, affine)
    if slope is not None:
        img.header.set_slope_inter(slope, inter)
    path = tmp_path / name
    nib.save(img, str(path))
    return path


def test_nifti_axis_aligned_with_scaling(tmp_path):
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)  # [i, j, k]
    affine = np.diag([0.5, 0.75, 2.0, 1.0])
    affine[:3, 3] = (-10, 20, 5)
    vol = mt.load_volume(_nifti(tmp_path, "ct.nii.gz", data, affine, slope=2.0, inter=-1024.0))
    assert vol.shape == (6, 5, 4) and vol.spacing == (0.5, 0.75, 2.0) and vol.offset == (-10.0, 20.0, 5.0)
    np.testing.assert_array_equal(vol.values, 2.0 * data.transpose(2, 1, 0) - 1024.0)


def test_nifti_flips_and_axis_swaps_keep_world_positions(tmp_path, rng):
    data = rng.random((5, 6, 7)).astype(np.float32)
    affine = np.array([[0, 0, -1.5, 40.0], [0.8, 0, 0, -3.0], [0, -1.1, 0, 12.0], [0, 0, 0, 1]])
    vol = mt.load_volume(_nifti(tmp_path, "rot90.nii", data, affine))
    ijk = np.stack([rng.integers(0, n, 200) for n in data.shape], axis=1)
    world = (affine @ np.c_[ijk, np.ones(200)].T).T[:, :3]
    g = np.rint((world - np.array(vol.offset)) / np.array(vol.spacing)).astype(int)
    np.testing.assert_array_equal(vol.values[g[:, 2], g[:, 1], g[:, 0]], data[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
    assert all(s > 0 for s in vol.spacing)


def test_nifti_placement_reaches_the_isosurface(tmp_path):
    """A sphere of radius 3 around world (1, 2, 3), sampled through a flipped affine:
    the isosurface of the loaded volume is hit where the world sphere is."""
    n = 24
    affine = np.array([[-0.5, 0, 0, 7.0], [0, 0.5, 0, -4.0], [0, 0, -0.5, 9.0], [0, 0, 0, 1]])
    i, j, k = np.meshgrid(*(np.arange(n),) * 3, indexing="ij")
    world = np.einsum("ab,bijk->aijk", affine[:3, :3], np.stack([i, j, k])) + affine[:3, 3, None, None, None]
    r = np.sqrt(((world - np.array([1.0, 2.0, 3.0])[:, None, None, None]) ** 2).sum(axis=0))
    vol = mt.load_volume(_nifti(tmp_path, "sphere.nii", r.astype(np.float32), affine))
    hits = mt.Isosurface(vol, 3.0).intersect([[1.0, 2.0, -20.0], [1.0, 20.0, 3.0]], [[0, 0, 1.0], [0, -1.0, 0]])
    np.testing.assert_allclose(hits.t, [20.0, 15.0], atol=0.05)


def _sphere_through(affine, n, centre, dtype=np.float32):
    """Distances to ``centre`` at the world positions of voxels (i, j, k) under ``affine``."""
    i, j, k = np.meshgrid(*(np.arange(n),) * 3, indexing="ij")
    world = np.einsum("ab,bijk->aijk", affine[:3, :3], np.stack([i, j, k])) + affine[:3, 3, None, None, None]
    return np.sqrt(((world - np.asarray(centre, float)[:, None, None, None]) ** 2).sum(axis=0)).astype(dtype)


@pytest.mark.parametrize("shear", [0.0, 0.15])
def test_nifti_oblique_affine_places_the_isosurface(tmp_path, rng, shear):
    """Rotated (and sheared) voxel axes: the volume keeps its orientation, and the isosurface
    of a sampled world sphere is hit where the sphere is, with the sphere's normals."""
    a, b = 0.4, -0.3
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    affine = np.eye(4)
    affine[:3, :3] = rz @ rx @ np.array([[0.5, shear, 0], [0, 0.6, 0], [0, 0, 0.7]])
    affine[:3, 3] = (-5.0, 3.0, -6.0)
    centre = affine[:3, :3] @ np.full(3, 13.0) + affine[:3, 3]
    vol = mt.load_volume(_nifti(tmp_path, "tilted.nii", _sphere_through(affine, 28, centre), affine))
    assert vol.placed and not vol.axis_aligned
    np.testing.assert_allclose(vol.grid_to_world, affine, atol=1e-6)
    dirs = rng.normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = mt.Isosurface(vol, 4.0).intersect(centre + 30.0 * dirs, -dirs)
    assert hits.hit.all()
    np.testing.assert_allclose(hits.t, 26.0, atol=0.03)
    np.testing.assert_allclose(np.sum(hits.normal * dirs, axis=1), -1.0, atol=0.01)  # -grad: toward lower values
    # A linear world field stays linear in grid coordinates: the plane's normal is exact.
    grad = np.array([0.3, -0.5, 0.8])
    i, j, k = np.meshgrid(*(np.arange(28),) * 3, indexing="ij")
    world = np.einsum("ab,bijk->aijk", affine[:3, :3], np.stack([i, j, k])) + affine[:3, 3, None, None, None]
    field = np.einsum("a,aijk->ijk", grad, world - centre[:, None, None, None]).astype(np.float32)
    plane = mt.Isosurface(mt.load_volume(_nifti(tmp_path, "plane.nii", field, affine)), 0.0)
    hits = plane.intersect(centre + 3.0 * dirs, -dirs)
    hit = hits.hit
    assert hit.sum() > 50
    np.testing.assert_allclose(hits.normal[hit], np.tile(-grad / np.linalg.norm(grad), (hit.sum(), 1)), atol=1e-5)
    points = centre + 3.0 * dirs[hit] - hits.t[hit, None] * dirs[hit]
    np.testing.assert_allclose((points - centre) @ grad / np.linalg.norm(grad), 0.0, atol=1e-4)


def test_nifti_4d_and_errors(tmp_path, monkeypatch):
    data = np.random.default_rng(3).random((4, 4, 4, 3)).astype(np.float32)
    path = _nifti(tmp_path, "fmri.nii.gz", data, np.eye(4))
    np.testing.assert_array_equal(mt.load_volume(path, volume=2).values, data[..., 2].transpose(2, 1, 0))
    with pytest.raises(VolumeFileError, match=r"fmri.nii.gz: 4-D file with 3 volumes; choose one with volume= \(0..2\)"):
        mt.load_volume(path)
    with pytest.raises(VolumeFileError, match=r"fmri.nii.gz: volume: expected an integer in \[0, 2\], got 3"):
        mt.load_volume(path, volume=3)
    single = _nifti(tmp_path, "one.nii", data[..., 0], np.eye(4))
    with pytest.raises(VolumeFileError, match="one.nii: volume=0 given, but the file holds a single 3-D volume"):
        mt.load_volume(single, volume=0)
    from pathlib import Path

    from mitsuba_trilinear.io.formats import from_affine  # nibabel refuses to write such a file

    with pytest.raises(VolumeFileError, match="flat.nii: degenerate voxel-to-world affine"):
        from_affine(Path("flat.nii"), data[..., 0], np.diag([1.0, 1.0, 0.0, 1.0]))
    cut = tmp_path / "cut.nii"
    cut.write_bytes(single.read_bytes()[:400])
    with pytest.raises(VolumeFileError, match="cut.nii: "):
        mt.load_volume(cut)
    monkeypatch.setitem(__import__("sys").modules, "nibabel", None)
    with pytest.raises(VolumeFileError, match=r'one.nii: reading NIfTI needs nibabel: pip install "mitsuba-trilinear\[nifti\]"'):
        mt.load_volume(single)


def test_nifti_files_shipped_with_nibabel():
    """Real files: an axis-aligned anatomical scan loads and renders; a scanner file with an
    oblique affine loads with its orientation."""
    nib = pytest.importorskip("nibabel")
    from pathlib import Path

    data = Path(nib.__file__).parent / "tests" / "data"
    if not (data / "anatomical.nii").is_file():
        pytest.skip("this nibabel wheel ships no test data")
    vol = mt.load_volume(data / "anatomical.nii")
    assert vol.shape == (25, 41, 33) and vol.spacing == (2.0, 2.0, 2.0) and np.all(np.isfinite(vol.values))
    iso = float(np.percentile(vol.values, 70))
    lo = np.array(vol.offset)
    centre = lo + 0.5 * np.array(vol.extent)
    hits = mt.Isosurface(vol, iso).intersect(np.tile(centre + [0, 0, 200.0], (1, 1)), [[0, 0, -1.0]])
    assert hits.hit.all()
    img = nib.load(str(data / "example4d.nii.gz"))
    tilted = mt.load_volume(data / "example4d.nii.gz", volume=0)
    assert not tilted.axis_aligned
    np.testing.assert_allclose(tilted.grid_to_world, img.affine, atol=1e-4)
    np.testing.assert_allclose(tilted.values, np.asarray(img.dataobj[..., 0]).transpose(2, 1, 0))


def test_dicom_series_in_hounsfield_units_placed_by_position(tmp_path, rng):
    stored = rng.integers(0, 2000, size=(5, 6, 7)).astype(np.int16)  # [slice, row, column]
    z_positions = [12.5 + 2.5 * k for k in range(5)]
    for k in rng.permutation(5):  # file order is not slice order
        ct_slice(tmp_path / f"im{k:03d}.dcm", z_positions[k], stored[k])
    (tmp_path / "README.txt").write_text("not DICOM")
    vol = mt.load_volume(tmp_path)
    assert vol.shape == (5, 6, 7) and vol.spacing == pytest.approx((0.8, 0.6, 2.5))
    assert vol.offset == pytest.approx((-50.0, -40.0, 12.5))
    np.testing.assert_array_equal(vol.values, stored.astype(np.float64) - 1024.0)


def test_dicom_series_errors(tmp_path, rng):
    px = rng.integers(0, 100, size=(4, 4)).astype(np.int16)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for k in range(3):
        ct_slice(mixed / f"a{k}.dcm", float(k), px)
    ct_slice(mixed / "b0.dcm", 0.0, px, series="9.9.9")
    with pytest.raises(VolumeFileError, match="mixed: holds 2 DICOM series"):
        mt.load_volume(mixed)
    gap = tmp_path / "gap"
    gap.mkdir()
    for k in (0, 1, 2, 4):
        ct_slice(gap / f"s{k}.dcm", 2.0 * k, px)
    with pytest.raises(VolumeFileError, match=r"gap: uneven slice spacing \(2 to 4 mm\): missing slices\?"):
        mt.load_volume(gap)
    tilted = tmp_path / "tilted"
    tilted.mkdir()
    c, s = np.cos(0.2), np.sin(0.2)
    for k in range(3):
        ct_slice(tilted / f"t{k}.dcm", 0.0, px, orientation=(c, s, 0, -s, c, 0), position=(0.0, 0.0, 1.0 * k))
    vol = mt.load_volume(tilted)  # oblique slices keep their orientation
    np.testing.assert_allclose(np.asarray(vol.orientation)[:, :2], [[c, -s], [s, c], [0, 0]], atol=1e-12)
    assert vol.spacing == pytest.approx((0.8, 0.6, 1.0)) and vol.placed
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "x.txt").write_text("x")
    with pytest.raises(VolumeFileError, match="empty: no DICOM images in this folder"):
        mt.load_volume(empty)
    with pytest.raises(VolumeFileError, match="s0.dcm: not a multi-frame DICOM volume; for a series, give its folder"):
        mt.load_volume(gap / "s0.dcm")
    with pytest.raises(VolumeFileError, match="this format takes no option 'key'"):
        mt.load_volume(gap, key="a")


def test_dicom_multiframe_rt_dose_from_pydicom():
    pydicom = pytest.importorskip("pydicom")
    from pydicom.data import get_testdata_file

    ds = pydicom.dcmread(get_testdata_file("rtdose.dcm"))
    vol = mt.load_volume(get_testdata_file("rtdose.dcm"))
    assert vol.shape == (15, 10, 10) and vol.spacing == (10.0, 10.0, 5.0)
    assert vol.offset == pytest.approx([float(x) for x in ds.ImagePositionPatient])
    expected = ds.pixel_array.astype(np.float64) * float(ds.DoseGridScaling)
    np.testing.assert_allclose(vol.values, expected)


def _enhanced_ct(path, stored, positions, slopes, intercepts, orientation=(1, 0, 0, 0, 1, 0), frame_orientations=None,
                 drop_position=None, stacks=None, temporal=None, echoes=None):
    """An Enhanced CT file: frames ``stored[f]`` at ``positions[f]``, rescaled per frame, with
    orientation and pixel measures shared (or orientation per frame)."""
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    from pydicom.uid import EnhancedCTImageStorage

    def item(**attrs):
        ds = Dataset()
        for name, value in attrs.items():
            setattr(ds, name, value)
        return Sequence([ds])

    ds = dicom_dataset(EnhancedCTImageStorage, "1.2.3.5")
    ds.NumberOfFrames, (ds.Rows, ds.Columns) = len(stored), stored.shape[1:]
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    shared = Dataset()
    shared.PixelMeasuresSequence = item(PixelSpacing=[0.6, 0.8], SliceThickness=2.0)
    if frame_orientations is None:
        shared.PlaneOrientationSequence = item(ImageOrientationPatient=list(orientation))
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    pointers = [pydicom.tag.Tag("StackID"), pydicom.tag.Tag("InStackPositionNumber")]
    if temporal is not None:
        pointers.append(pydicom.tag.Tag("TemporalPositionIndex"))
    if echoes is not None:
        pointers.append(pydicom.tag.Tag("EffectiveEchoTime"))
    ds.DimensionIndexSequence = Sequence([item(DimensionIndexPointer=p)[0] for p in pointers])
    frames = []
    for f in range(len(stored)):
        groups = Dataset()
        if f != drop_position:
            groups.PlanePositionSequence = item(ImagePositionPatient=list(positions[f]))
        if frame_orientations is not None:
            groups.PlaneOrientationSequence = item(ImageOrientationPatient=list(frame_orientations[f]))
        groups.PixelValueTransformationSequence = item(RescaleSlope=slopes[f], RescaleIntercept=intercepts[f],
                                                       RescaleType="HU")
        index = [1 if stacks is None else stacks[f], f + 1] + ([] if temporal is None else [temporal[f]])
        index += [] if echoes is None else [echoes[f]]
        groups.FrameContentSequence = item(DimensionIndexValues=index)
        frames.append(groups)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = stored.astype("<i2").tobytes()
    ds.save_as(str(path), enforce_file_format=True)
    return path


def test_dicom_enhanced_ct_frames_out_of_order_rescaled_per_frame(tmp_path, rng):
    n = 6
    stored = rng.integers(0, 2000, size=(n, 5, 7)).astype(np.int16)  # [frame, row, column] in slice order
    slopes, intercepts = 1.0 + 0.5 * np.arange(n), -1024.0 + 10.0 * np.arange(n)
    order = rng.permutation(n)  # frame f of the file is slice order[f]
    path = _enhanced_ct(tmp_path / "enhanced.dcm", stored[order], [(-50.0, -40.0, 7.5 + 1.25 * k) for k in order],
                        slopes[order], intercepts[order])
    vol = mt.load_volume(path)
    assert vol.shape == (n, 5, 7) and vol.axis_aligned and vol.placed
    assert vol.spacing == pytest.approx((0.8, 0.6, 1.25)) and vol.offset == pytest.approx((-50.0, -40.0, 7.5))
    np.testing.assert_array_equal(vol.values, stored * slopes[:, None, None] + intercepts[:, None, None])
    # a folder holding just this file loads it too
    assert mt.load_volume(tmp_path).values.tolist() == vol.values.tolist()


def test_dicom_enhanced_ct_oblique_frames_keep_their_orientation(tmp_path, rng):
    c, s = np.cos(0.3), np.sin(0.3)
    orientation = (1.0, 0.0, 0.0, 0.0, c, s)  # tilted about x: normal (0, -s, c)
    normal = np.array([0.0, -s, c])
    stored = rng.integers(0, 100, size=(5, 4, 6)).astype(np.int16)
    order = [3, 0, 4, 1, 2]
    positions = [tuple(np.array([1.0, 2.0, 3.0]) + 2.0 * k * normal) for k in order]
    vol = mt.load_volume(_enhanced_ct(tmp_path / "tilted.dcm", stored[order], positions, [1.0] * 5, [0.0] * 5,
                                      orientation=orientation))
    assert not vol.axis_aligned and vol.spacing == pytest.approx((0.8, 0.6, 2.0))
    np.testing.assert_allclose(vol.orientation, np.column_stack([[1, 0, 0], [0, c, s], normal]), atol=1e-9)
    np.testing.assert_allclose(vol.offset, [1.0, 2.0, 3.0], atol=1e-9)
    np.testing.assert_array_equal(vol.values, stored.astype(np.float64))


def test_dicom_enhanced_ct_errors(tmp_path, rng):
    stored = rng.integers(0, 100, size=(5, 4, 4)).astype(np.int16)
    ones, zeros = [1.0] * 5, [0.0] * 5
    z = [(0.0, 0.0, 2.0 * k) for k in range(5)]
    gap = _enhanced_ct(tmp_path / "gap.dcm", stored, [(0.0, 0.0, 2.0 * k) for k in (0, 1, 2, 4, 5)], ones, zeros)
    with pytest.raises(VolumeFileError, match=r"gap.dcm: uneven frame spacing \(2 to 4 mm\): missing frames\?"):
        mt.load_volume(gap)
    c, s = np.cos(0.2), np.sin(0.2)
    two = _enhanced_ct(tmp_path / "two.dcm", stored, z, ones, zeros,
                       frame_orientations=[(1, 0, 0, 0, 1, 0)] * 3 + [(c, s, 0, -s, c, 0)] * 2)
    with pytest.raises(VolumeFileError, match=r"two.dcm: frames in 2 orientations \(ImageOrientationPatient\): "
                                              "more than one stack"):
        mt.load_volume(two)
    lost = _enhanced_ct(tmp_path / "lost.dcm", stored, z, ones, zeros, drop_position=2)
    with pytest.raises(VolumeFileError, match=r"lost.dcm: frame 3 of 5: no ImagePositionPatient "
                                              r"\(PlanePositionSequence\)"):
        mt.load_volume(lost)
    stacks = _enhanced_ct(tmp_path / "stacks.dcm", stored, z, ones, zeros, stacks=[1, 1, 1, 2, 2])
    with pytest.raises(VolumeFileError, match=r"stacks.dcm: holds 2 stacks of frames \(StackID\); .* one file "
                                              "per stack"):
        mt.load_volume(stacks)
    times = _enhanced_ct(tmp_path / "times.dcm", stored, z[:3] + z[:2], ones, zeros, temporal=[1, 1, 1, 2, 2])
    with pytest.raises(VolumeFileError, match="times.dcm: holds 2 temporal positions .* choose one with volume="):
        mt.load_volume(times)
    same = _enhanced_ct(tmp_path / "same.dcm", stored, z[:4] + z[1:2], ones, zeros)
    with pytest.raises(VolumeFileError, match=r"same.dcm: frame 2 and frame 5 at the same position \(2 mm along "
                                              r"the frame normal\)$"):
        mt.load_volume(same)
    echoes = _enhanced_ct(tmp_path / "echoes.dcm", stored, z[:3] + z[:2], ones, zeros, echoes=[1, 1, 1, 2, 2])
    with pytest.raises(VolumeFileError, match="at the same position .*; its frames also vary along EffectiveEchoTime: "
                                              "several volumes in one file"):
        mt.load_volume(echoes)
    pydicom = pytest.importorskip("pydicom")
    ds = pydicom.dcmread(str(gap))
    ds.SharedFunctionalGroupsSequence[0].PixelMeasuresSequence[0].PixelSpacing = [0.6]
    ds.save_as(str(tmp_path / "spacing.dcm"))
    with pytest.raises(VolumeFileError, match=r"spacing.dcm: frame 1 of 5: PixelSpacing \(PixelMeasuresSequence\): "
                                              "expected 2 numbers, got"):
        mt.load_volume(tmp_path / "spacing.dcm")
    folder = tmp_path / "two_files"
    folder.mkdir()
    for name in ("a.dcm", "b.dcm"):
        (folder / name).write_bytes(two.read_bytes())
    with pytest.raises(VolumeFileError, match=r"two_files: holds 2 multi-frame file\(s\) among 2 images; give a "
                                              "multi-frame file itself"):
        mt.load_volume(folder)
    (tmp_path / "junk.dcm").write_bytes(b"not DICOM")
    with pytest.raises(VolumeFileError, match="junk.dcm: not a readable DICOM file"):
        mt.load_volume(tmp_path / "junk.dcm")


def test_dicom_series_with_gantry_tilt_is_sheared(tmp_path, rng):
    """Slices that shift sideways along the stack (CT gantry tilt) give a sheared grid whose
    voxels sit where the slices put them."""
    stored = rng.integers(0, 100, size=(4, 5, 6)).astype(np.int16)
    for k in range(4):
        ct_slice(tmp_path / f"t{k}.dcm", 0.0, stored[k], position=(-50.0, -40.0 + 0.5 * k, 3.0 * k))
    vol = mt.load_volume(tmp_path)
    expected = np.array([[0.8, 0, 0, -50.0], [0, 0.6, 0.5, -40.0], [0, 0, 3.0, 0.0], [0, 0, 0, 1]])
    assert not vol.axis_aligned
    np.testing.assert_allclose(vol.grid_to_world, expected, atol=1e-12)
    np.testing.assert_array_equal(vol.values, stored - 1024.0)
    (tmp_path / "t3.dcm").unlink()
    ct_slice(tmp_path / "t3.dcm", 0.0, stored[3], position=(-50.0, -40.0, 9.0))
    with pytest.raises(VolumeFileError, match=r"slice positions do not lie on one line \(off by up to 1 mm\)"):
        mt.load_volume(tmp_path)
    # sideways jitter within rounding is no tilt: the grid stays axis-aligned
    level = tmp_path / "level"
    level.mkdir()
    for k in range(4):
        ct_slice(level / f"l{k}.dcm", 0.0, stored[k], position=(-50.0 + 2e-5 * (k % 2), -40.0, 3.0 * k))
    vol = mt.load_volume(level)
    assert vol.axis_aligned and vol.spacing == pytest.approx((0.8, 0.6, 3.0)) and vol.offset == (-50.0, -40.0, 0.0)
