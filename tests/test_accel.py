"""Acceleration data (mitsuba_trilinear.grid.accel) against brute-force definitions."""

from __future__ import annotations

import itertools

import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear.grid import accel, distances, layout


def _random_volume(rng, shape=(7, 9, 11), nan_fraction=0.02):
    v = rng.random(shape).astype(np.float32)
    v[rng.random(shape) < nan_fraction] = np.nan
    return v


def _brute_brick_ranges(v, size):
    nz, ny, nx = v.shape
    shape = accel.brick_shape((nx, ny, nz), size)[::-1]
    lo, hi = np.full(shape, np.nan, np.float32), np.full(shape, np.nan, np.float32)
    for bz, by, bx in itertools.product(*(range(n) for n in shape)):
        block = v[bz * size: min((bz + 1) * size, nz - 1) + 1,
                  by * size: min((by + 1) * size, ny - 1) + 1,
                  bx * size: min((bx + 1) * size, nx - 1) + 1]
        finite = block[np.isfinite(block)]
        if finite.size:
            lo[bz, by, bx], hi[bz, by, bx] = finite.min(), finite.max()
    return lo, hi


def _brute_cell_brackets(v, iso):
    """Cells whose 8 corners are finite and bracket iso, [z, y, x]."""
    c = [v[dz: v.shape[0] - 1 + dz, dy: v.shape[1] - 1 + dy, dx: v.shape[2] - 1 + dx]
         for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]
    stack = np.stack(c)
    finite = np.all(np.isfinite(stack), axis=0)
    with np.errstate(invalid="ignore"):
        return finite & (np.nanmin(stack, axis=0) <= iso) & (iso <= np.nanmax(stack, axis=0))


def _decode_cell_bits(surf):
    """Per-cell occupancy [z, y, x] as the kernel reads it (brick word, then cell bit)."""
    grid = surf.grid
    nx, ny, nz = grid.res
    size = grid.brick
    bits = np.array(grid.bits)
    k, j, i = np.meshgrid(np.arange(nz - 1), np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    w = _word_of_brick(surf, k // size, j // size, i // size)
    local = ((k % size) * size + j % size) * size + i % size
    occupied = w >= accel.OCCUPIED
    index = np.where(occupied, ((w >> 8) & 0x7FFFFF) * accel.words_per_brick(size) + (local >> 5), 0)
    return occupied & (((bits[index] >> (local & 31)) & 1) == 1)


def _crop(surf):
    lo = [int(np.array(v)[0]) for v in (surf.grid.crop_lo.z, surf.grid.crop_lo.y, surf.grid.crop_lo.x)]
    res = [int(np.array(v)[0]) for v in (surf.grid.crop_res.z, surf.grid.crop_res.y, surf.grid.crop_res.x)]
    return lo, res


def _word_of_brick(surf, bz, by, bx):
    """The kernel's word for bricks [z, y, x] of the whole grid (clearance 1 outside the crop)."""
    (z0, y0, x0), (cz, cy, cx) = _crop(surf)
    words = np.array(surf.grid.bricks)
    lz, ly, lx = np.asarray(bz) - z0, np.asarray(by) - y0, np.asarray(bx) - x0
    inside = (lz >= 0) & (lz < cz) & (ly >= 0) & (ly < cy) & (lx >= 0) & (lx < cx)
    index = np.where(inside, (lz * cy + ly) * distances.row_stride(cx) + lx, 0)
    return np.where(inside, words[index], 1 << distances.CLEARANCE_SHIFT)


def _sub_brick_masks(surf, cell_bits):
    """Expected mask per occupied brick: sub-bricks (half the brick side) with an occupied cell."""
    size = surf.grid.brick
    nbx, nby, nbz = surf.grid.brick_res
    expected = {}
    for bz, by, bx in np.argwhere(np.ones((nbz, nby, nbx), bool)):
        block = cell_bits[bz * size:(bz + 1) * size, by * size:(by + 1) * size, bx * size:(bx + 1) * size]
        mask = 0
        for sub in range(8):
            sx, sy, sz = sub & 1, (sub >> 1) & 1, sub >> 2
            h = size // 2
            if block[sz * h:(sz + 1) * h, sy * h:(sy + 1) * h, sx * h:(sx + 1) * h].any():
                mask |= 1 << sub
        expected[(bz, by, bx)] = mask
    return expected


@pytest.mark.parametrize("size", [1, 2, 3, 4, 5, 16])
def test_brick_ranges_match_brute_force(rng, size):
    v = _random_volume(rng)
    v[:3, :3, :3] = np.nan  # a brick with no finite sample at size 1 and 2
    nz, ny, nx = v.shape
    lo, hi = accel.brick_ranges(v, size)
    b_lo, b_hi = _brute_brick_ranges(v, size)
    np.testing.assert_array_equal(lo, b_lo)
    np.testing.assert_array_equal(hi, b_hi)


def test_brick_clearance_is_chebyshev_distance(rng):
    occupied = rng.random((9, 10, 11)) < 0.01
    occupied[4, 5, 6] = True
    dist = distances.brick_clearance(occupied)
    occ = np.argwhere(occupied)
    for idx in itertools.product(*(range(n) for n in occupied.shape)):
        expected = np.min(np.max(np.abs(occ - np.array(idx)), axis=1))
        assert dist[idx] == expected, idx
    assert np.all(distances.brick_clearance(np.zeros((3, 4, 5), bool)) == distances.MAX_CLEARANCE)
    capped = distances.brick_clearance(occupied, cap=2)
    assert set(np.unique(capped)) <= {0, 1, 2} and np.all(capped[dist >= 2] == 2)


def _brute_distance_ahead(occupied):
    """Per brick and octant, the largest empty cube (side <= MAX_AHEAD) with the brick at
    its corner towards the octant; bricks outside the array are empty."""
    nz, ny, nx = occupied.shape
    out = np.zeros(occupied.shape + (8,), np.uint8)
    for z, y, x in itertools.product(range(nz), range(ny), range(nx)):
        for o in range(8):
            side = 0
            for k in range(1, distances.MAX_AHEAD + 1):
                lo = [c - (k - 1) if (o >> a) & 1 else c for a, c in enumerate((x, y, z))]
                cube = occupied[max(lo[2], 0):lo[2] + k, max(lo[1], 0):lo[1] + k, max(lo[0], 0):lo[0] + k]
                if cube.any():
                    break
                side = k
            out[z, y, x, o] = side
    return out


@pytest.mark.parametrize("shape, density", [((6, 7, 9), 0.03), ((3, 4, 70), 0.01), ((2, 3, 130), 0.004), ((3, 5, 64), 0.01),
                                            ((1, 1, 1), 1.0), ((4, 5, 3), 0.0)])
def test_distance_ahead_is_the_largest_empty_cube(rng, shape, density):  # rows of more than 64 bricks
    occupied = rng.random(shape) < density
    np.testing.assert_array_equal(distances.distance_ahead(occupied), _brute_distance_ahead(occupied))


def test_brick_words_hold_clearance_and_distance_ahead(rng):
    occupied = rng.random((7, 9, 75)) < 0.01
    occupied[0, 0, 0] = occupied[-1, -1, -1] = True  # the crop region is the whole array
    slot_of = np.full(occupied.size, -1, np.int64)
    slot_of[np.flatnonzero(occupied)] = np.arange(int(occupied.sum()))
    words, flat, lo, shape = accel.brick_table(occupied, 4, slot_of)
    assert lo == (0, 0, 0) and shape == occupied.shape
    words = np.array(words).reshape(shape[0], shape[1], -1)[:, :, :shape[2]]
    np.testing.assert_array_equal(words[occupied], accel.OCCUPIED | (np.arange(occupied.sum()) << 8))
    empty = ~occupied
    np.testing.assert_array_equal(words[empty] >> distances.CLEARANCE_SHIFT, distances.brick_clearance(occupied)[empty])
    ahead = distances.distance_ahead(occupied)
    for o in range(8):  # octant o's distance is in bits 3 o .. 3 o + 2
        decoded = (words >> (3 * o)) & 7
        np.testing.assert_array_equal(decoded[empty], ahead[..., o][empty])


def test_uploads_filled_while_a_kernel_runs_hold_what_the_host_wrote():
    import drjit as dr

    uploads = layout.Uploads([5, 0, 3])
    busy = dr.arange(mi.Float, 1 << 20)
    for _ in range(20):
        busy = dr.sin(busy) * 1.0001
    dr.eval(busy)  # queued, not waited for
    uploads.host[0][:] = np.arange(5) * 3
    uploads.host[2][:] = [7, 8, 2**32 - 1]
    read = dr.gather(mi.UInt32, uploads.device(0), mi.UInt32([4, 0, 2]))
    np.testing.assert_array_equal(np.array(read), [12, 0, 6])
    np.testing.assert_array_equal(np.array(uploads.device(2)), [7, 8, 2**32 - 1])
    assert dr.width(uploads.device(1)) == 1 and uploads.host[1].size == 0  # drjit cannot gather from nothing
    np.testing.assert_array_equal(np.array(layout.device_uint32(np.array([[1, 2], [3, 4]]))), [1, 2, 3, 4])
    assert np.isfinite(np.array(busy)).all()


def test_brick_words_of_one_isosurface_after_another(rng):
    """The brick words' device part replays one recorded kernel for every array (set_iso,
    new isosurfaces): each replay holds the words of its own occupancy, whatever came
    before (a replay once read host arrays that numpy had freed meanwhile)."""
    v = _random_volume(rng, shape=(9, 12, 14))
    for size in (5, 3, 4, 5, 3):
        for iso in (0.5, 0.97, float(v[3, 4, 5])):
            surf = mt.Isosurface(mt.Volume(v), iso, macrocell=size, iso_range="iso")
            (z0, y0, x0), (cz, cy, cx) = _crop(surf)
            nbx, nby, nbz = surf.grid.brick_res
            bz, by, bx = np.meshgrid(np.arange(nbz), np.arange(nby), np.arange(nbx), indexing="ij")
            words = _word_of_brick(surf, bz, by, bx)[z0:z0 + cz, y0:y0 + cy, x0:x0 + cx]
            occupied = words >= accel.OCCUPIED
            empty = ~occupied
            np.testing.assert_array_equal(words[empty] >> distances.CLEARANCE_SHIFT,
                                          distances.brick_clearance(occupied)[empty])
            ahead = _brute_distance_ahead(occupied)
            for o in range(8):
                np.testing.assert_array_equal((words[empty] >> (3 * o)) & 7, ahead[..., o][empty])


def _brute_level_brackets(surf, iso):
    """Cells [z, y, x] whose range's levels in their brick's range bracket the level of
    ``iso`` (accel.cell_ranges and CellBits in numpy float32): the cell bits."""
    v = surf._shared.kernel_value(surf.volume.values)
    kiso = np.float32(surf._kernel_iso(iso))
    size = surf.grid.brick
    c = np.stack([v[dz: v.shape[0] - 1 + dz, dy: v.shape[1] - 1 + dy, dx: v.shape[2] - 1 + dx]
                  for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
    finite = np.all(np.isfinite(c), axis=0)
    k, j, i = np.meshgrid(*(np.arange(n) for n in finite.shape), indexing="ij")
    brick = (k // size, j // size, i // size)
    scales = accel.range_scales(surf._brick_min, surf._brick_max)  # [z, y, x, 2]
    low, scale = scales[..., 0][brick], scales[..., 1][brick]
    top = np.float32(accel.RANGE_LEVELS)
    with np.errstate(invalid="ignore", over="ignore"):
        lo = np.clip(np.floor((c.min(axis=0) - low) * scale), 0, top)
        hi = np.clip(np.ceil((c.max(axis=0) - low) * scale), 0, top)
        level = np.clip((kiso - low) * scale, 0, top)
    wide = scale == 0
    lo, hi, level = np.where(wide, 0, lo), np.where(wide, top, hi), np.where(wide, 0, level)
    occupied = accel.brick_occupancy(surf._brick_min, surf._brick_max, kiso)[brick]
    return finite & occupied & (lo <= level) & (level <= hi)


def _check_cell_bits(surf, iso):
    """The cell bits are the level test, hold every cell whose corners bracket ``iso``, and
    few others (those within a level of it)."""
    exact = _brute_cell_brackets(surf._shared.kernel_value(surf.volume.values), np.float32(surf._kernel_iso(iso)))
    expected = _brute_level_brackets(surf, iso)
    assert exact.any() and not np.any(exact & ~expected)
    assert expected.sum() <= 1.5 * exact.sum() + 8
    got = _decode_cell_bits(surf)
    np.testing.assert_array_equal(got, expected)
    return got


@pytest.mark.parametrize("size", [1, 3, 4, 5, 9, 12, 40])  # 9 and up: a brick's bits in more than one word
def test_cell_bits_are_the_level_test(rng, size):
    v = _random_volume(rng, shape=(9, 12, 14))
    for iso in (0.5, 0.97, float(v[3, 4, 5])):  # the last: a sample value exactly
        surf = mt.Isosurface(mt.Volume(v), iso, macrocell=size, iso_range="iso")
        expected = _check_cell_bits(surf, iso)
        # every bracketing cell lies in an occupied brick, and only those bricks are stored
        assert surf.occupied_bricks == surf.stored_bricks
        assert surf.stored_bricks * accel.words_per_brick(size) == len(np.array(surf.grid.bits))
        assert len(np.array(surf._pool.ranges)) == surf.stored_bricks * accel.range_words(size)
        nbx, nby, nbz = surf.grid.brick_res
        bz, by, bx = np.meshgrid(np.arange(nbz), np.arange(nby), np.arange(nbx), indexing="ij")
        words = _word_of_brick(surf, bz, by, bx)
        occupied = words >= accel.OCCUPIED
        assert occupied.sum() == surf.occupied_bricks
        clearance = words[~occupied] >> distances.CLEARANCE_SHIFT
        assert np.all((clearance >= 1) & (clearance <= distances.MAX_CLEARANCE))
        # the crop region is the bounding box of the occupied bricks, and only it has words
        (z0, y0, x0), (cz, cy, cx) = _crop(surf)
        where = np.argwhere(occupied)
        assert (z0, y0, x0) == tuple(where.min(axis=0)) and (cz, cy, cx) == tuple(where.max(axis=0) + 1 - [z0, y0, x0])
        assert len(np.array(surf.grid.bricks)) == cz * cy * distances.row_stride(cx)
        if size % 2 == 0:  # sub-brick masks: exactly the halves holding an occupied cell
            masks = _sub_brick_masks(surf, expected)
            for idx in where:
                assert words[tuple(idx)] & 0xFF == masks[tuple(idx)], (size, idx)
        else:
            assert np.all(words[occupied] & 0xFF == 0xFF)


def test_cell_levels_of_a_flat_or_unbounded_brick_take_every_finite_cell():
    """A brick whose samples all equal the iso value (an empty range) or whose range is
    infinite (finite data beyond float32 after centring) has no levels: every cell with
    finite corners is a candidate, and the walk's exact test decides."""
    v = np.full((9, 9, 9), 2.0, np.float32)
    v[6:, :, :] = 3.0
    surf = mt.Isosurface(v, 2.0, iso_range="iso")
    assert accel.range_scales(surf._brick_min, surf._brick_max)[0, 0, 0, 1] == 0  # the flat brick
    _check_cell_bits(surf, 2.0)
    big = np.full((5, 5, 5), 1.0)
    big[0, 0, 0], big[4, 4, 4] = -1e300, 1e300
    surf = mt.Isosurface(big, 1.0, iso_range="iso")
    assert np.all(accel.range_scales(surf._brick_min, surf._brick_max)[..., 1] == 0)
    assert np.array_equal(_decode_cell_bits(surf), _brute_level_brackets(surf, 1.0))


def test_set_iso_rebuilds_what_a_fresh_build_has(rng):
    vol = mt.data.blobs("cube", 33)
    o = rng.uniform(-2, 2, (4000, 3))
    d = rng.normal(size=(4000, 3))
    surf = mt.Isosurface(vol, 0.6)
    for iso in (0.25, 0.15, 5.0, 0.25):
        surf.set_iso(iso)
        fresh = mt.Isosurface(vol, iso)
        np.testing.assert_array_equal(np.array(surf.grid.bricks), np.array(fresh.grid.bricks))
        np.testing.assert_array_equal(np.array(surf.grid.bits), np.array(fresh.grid.bits))
        np.testing.assert_array_equal(surf.intersect(o, d).t, fresh.intersect(o, d).t)
    assert np.isfinite(surf.intersect(o, d).t).sum() > 500


@pytest.mark.parametrize("size", [3, 4])  # odd: no sub-brick masks; even: masks set anew
def test_a_new_value_with_the_same_occupied_bricks_reuses_their_words(size, monkeypatch):
    """Where the same bricks bracket the new value, ``set_iso`` keeps the brick words (the
    table is not built again) but for the sub-brick masks, and the result is what a fresh
    build at that value has."""
    vol = mt.data.blobs("cube", 33)
    surf = mt.Isosurface(vol, 0.25, macrocell=size, iso_range=(0.2, 0.3))
    occupancy = lambda iso: accel.brick_occupancy(surf._brick_min, surf._brick_max, surf._kernel_iso(iso))  # noqa: E731
    # a second value with the same occupied bricks but other cells (and, with sub-bricks,
    # other sub-brick masks, so that stale masks would show)
    changed = "bricks" if size % 2 == 0 else "bits"
    later = next(float(iso) for iso in np.linspace(0.2401, 0.2599, 199)
                 if np.array_equal(occupancy(iso), occupancy(0.25))
                 and not np.array_equal(np.array(getattr(mt.Isosurface(vol, iso, macrocell=size).grid, changed)),
                                        np.array(getattr(surf.grid, changed))))
    built = []
    job = distances.EmptyWords  # made for new empty bricks' words only
    monkeypatch.setattr(distances, "EmptyWords", lambda *a, **k: built.append(1) or job(*a, **k))
    rng = np.random.default_rng(5)
    o, d = rng.uniform(-2, 2, (3000, 3)), rng.normal(size=(3000, 3))
    for iso in (later, 0.25, later):
        surf.set_iso(iso)
        fresh = mt.Isosurface(vol, iso, macrocell=size, iso_range=(0.2, 0.3))
        np.testing.assert_array_equal(np.array(surf.grid.bricks), np.array(fresh.grid.bricks))
        np.testing.assert_array_equal(np.array(surf.grid.bits), np.array(fresh.grid.bits))
        np.testing.assert_array_equal(surf.intersect(o, d).t, fresh.intersect(o, d).t)
    assert len(built) == 3  # the fresh builds only: every set_iso reused the words
    surf.set_iso(0.2)  # other bricks: the table is built again
    assert len(built) == 4


def test_memory_is_a_few_bits_per_cell():
    vol = mt.data.blobs("cube", 64)
    surf = mt.Isosurface(vol, 0.25)
    cells = 63**3
    # the stored bricks' cell ranges: 2 bytes per cell, and a scale per brick
    ranges = surf.stored_bricks * (4 * accel.range_words(4) + 8)
    assert surf._pool.range_bytes == ranges
    # brick ranges (1 bit per cell at 4^3), brick words (0.5), cell bits of the stored bricks (1)
    assert (surf.memory_bytes - ranges) * 8 / cells < 2.7
    # every brick's record: (4 + 1)^3 samples padded to 128, float32
    assert surf.stored_bricks == 16**3 and surf.sample_bytes == 4 * 128 * 16**3
    surf.set_iso(5.0)  # nothing occupied: no cell bit is set (the stored bricks keep theirs)
    assert surf.occupied_bricks == 0


@pytest.mark.parametrize("dtype", ["float16", "uint8", "int8", "uint16", "int16"])
@pytest.mark.parametrize("size", [2, 3, 4, 9])
def test_cell_bits_of_packed_samples_are_the_level_test(rng, size, dtype):
    """The cell ranges read packed samples (several to a word): every place of a sample in
    its word, and bricks cut short at the grid's end."""
    info = np.iinfo(dtype) if np.issubdtype(np.dtype(dtype), np.integer) else None
    raw = rng.random((11, 10, 13))
    values = (info.min + raw * (int(info.max) - int(info.min))).astype(dtype) if info else raw.astype(dtype)
    for iso in (float(np.median(values)), float(values[3, 4, 5])):
        surf = mt.Isosurface(values, iso, macrocell=size, iso_range="iso")
        assert not _check_cell_bits(surf, iso).all()


@pytest.mark.parametrize("dtype", ["float32", "float64", "float16", "uint8", "int8", "uint16", "int16"])
@pytest.mark.parametrize("shape, size", [((5, 9, 6), 4), ((13, 7, 17), 3), ((2, 3, 5), 2), ((9, 9, 9), 1)])
def test_stored_corners_are_the_cell_corners(rng, shape, size, dtype):
    """Every cell's 8 corners, read from its brick's record as the kernel reads them,
    are the samples, for every stored type (centred float32 for float data)."""
    from mitsuba_trilinear.grid import kernel

    info = np.iinfo(dtype) if np.issubdtype(np.dtype(dtype), np.integer) else None
    raw = rng.random(shape)
    values = (info.min + raw * (int(info.max) - int(info.min))).astype(dtype) if info else raw.astype(dtype)
    surf = mt.Isosurface(values, float(np.median(values)), macrocell=size, iso_range="all")
    grid = surf.grid
    nz, ny, nx = shape
    k, j, i = np.meshgrid(np.arange(nz - 1), np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    cell = mi.Vector3i(*(mi.Int32(a.ravel().astype(np.int32)) for a in (i, j, k)))
    b = np.stack([a.ravel() // size for a in (k, j, i)])
    nbx, nby, _ = grid.brick_res
    slot = mi.UInt32(surf._pool.slot_of[(b[0] * nby + b[1]) * nbx + b[2]].astype(np.uint32))
    corners = kernel._corners_in(grid, slot, cell, True)
    iso = np.array(grid.iso)[0]
    for corner, got in enumerate(corners):
        dx, dy, dz = corner & 1, (corner >> 1) & 1, corner >> 2
        expected = surf._shared.kernel_value(values[k + dz, j + dy, i + dx].ravel()) - iso  # float32
        np.testing.assert_array_equal(np.array(got), expected)
    assert grid.dtype == ("float32" if dtype == "float64" else dtype)


def test_too_many_bricks_is_refused_before_the_samples_are_read(monkeypatch):
    from mitsuba_trilinear.grid import samples

    monkeypatch.setattr(accel, "MAX_OCCUPIED_BRICKS", 4)
    read = []
    monkeypatch.setattr(samples.SharedSamples, "_records", lambda self, *a: read.append(a))
    with pytest.raises(ValueError, match="macrocell: .* stored bricks exceed the limit of 4; "
                                         "use larger macrocells or a narrower iso_range"):
        mt.Isosurface(mt.data.blobs("cube", 17), 0.25, macrocell=1)
    assert read == []
    # large bricks reach the 32-bit sample index first: 8^3-cell records of 732 samples
    monkeypatch.setattr(accel, "MAX_OCCUPIED_BRICKS", 1 << 23)
    monkeypatch.setattr(accel, "MAX_STORED_SAMPLES", 732 * 3)
    with pytest.raises(ValueError, match=r"macrocell: 8 stored bricks of 8\^3 cells hold 5856 samples, more than "
                                         r"the limit of 2196; use smaller macrocells or a narrower iso_range"):
        mt.Isosurface(mt.data.blobs("cube", 17), 0.25, macrocell=8)
    assert read == []


def test_too_many_gradient_values_for_smooth_normals_are_refused(monkeypatch):
    from mitsuba_trilinear.grid import samples

    vol = mt.data.blobs("cube", 17)
    surf = mt.Isosurface(vol, 0.25, normals="smooth")  # every brick: 64 records of 128 samples
    assert surf.stored_bricks == 64
    made = []
    monkeypatch.setattr(samples.SharedSamples, "_gradient_records", lambda self, *a: made.append(a))
    monkeypatch.setattr(samples, "MAX_GRADIENT_VALUES", 3 * 128 * 64 - 1)
    with pytest.raises(ValueError, match=r"normals='smooth': 64 stored bricks of 4\^3 cells need 24576 gradient "
                                         r"values, more than the limit of 24575 \(32-bit indices\); use "
                                         r"normals='analytic' or a narrower iso_range"):
        mt.Isosurface(mt.Volume(vol.values), 0.25, normals="smooth")
    assert made == []  # refused before the host array is made
    mt.Isosurface(mt.Volume(vol.values), 0.25, normals="analytic")


@pytest.mark.parametrize("size", [1, 3, 4, 5])
def test_gradient_records_are_the_whole_grids_central_differences(rng, size):
    """Smooth normals read gradients per stored brick: each record sample holds the
    whole grid's central-difference gradient at that sample (one-sided on the grid's
    boundary, NaN next to NaN data), made a layer of bricks at a time."""
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float32) for n in (16, 19, 23)), indexing="ij")
    v = np.sqrt((x - 3) ** 2 + (y - 4) ** 2 + (z - 5) ** 2) + 0.5 * rng.random(x.shape, dtype=np.float32)
    v[rng.random(v.shape) < 0.01] = np.nan
    surf = mt.Isosurface(mt.Volume(v), 7.0, macrocell=size, iso_range="iso", normals="smooth")
    pool = surf._pool
    assert 0 < pool.count < pool.slot_of.size  # some bricks stored, not all
    dense = accel.vertex_gradients(v)
    side, stride = layout.record_side(size), layout.record_stride(size)
    records = np.array(surf.grid.gradients).reshape(pool.count, stride, 3)
    assert records.shape[0] * stride * 3 == len(np.array(surf.grid.gradients))  # stored bricks only
    nbx, nby, nbz = surf.grid.brick_res
    nz, ny, nx = v.shape
    for flat in np.flatnonzero(pool.slot_of >= 0):
        bz, by, bx = flat // (nbx * nby), (flat // nbx) % nby, flat % nbx
        record = records[pool.slot_of[flat], :side**3].reshape(side, side, side, 3)
        z, y, x = bz * size, by * size, bx * size
        inside = dense[z:z + side, y:y + side, x:x + side]  # the samples of the grid
        np.testing.assert_array_equal(record[:inside.shape[0], :inside.shape[1], :inside.shape[2]], inside)


def test_smooth_normals_follow_a_new_set_of_stored_bricks(rng):
    """A value whose bricks were not stored makes a new pool: the gradient records follow
    it, and the normals equal those of an isosurface built at that value."""
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in (30, 26, 34)), indexing="ij")
    v = np.sqrt((x - 16) ** 2 + (y - 12) ** 2 + (z - 14) ** 2) + 0.3 * rng.random((30, 26, 34))
    surf = mt.Isosurface(v, 5.0, iso_range="iso", normals="smooth")
    before = surf.stored_bricks
    o = rng.normal(size=(3000, 3)) * 30 + (16, 12, 14)
    d = (16, 12, 14) - o + rng.normal(size=(3000, 3))
    surf.intersect(o, d)
    surf.set_iso(11.0)  # other bricks
    assert surf.stored_bricks != before
    assert len(np.array(surf.grid.gradients)) == surf.stored_bricks * layout.record_stride(surf.grid.brick) * 3
    got = surf.intersect(o, d)
    want = mt.Isosurface(v, 11.0, iso_range="iso", normals="smooth").intersect(o, d)
    assert np.isfinite(got.t).sum() > 1000
    np.testing.assert_array_equal(got.t, want.t)
    np.testing.assert_array_equal(got.normal, want.normal)
