"""Acceleration data: which bricks and cells can hold the isosurface.

A cell can contain a crossing of the iso value only if ``min(corners) <= iso
<= max(corners)`` (the trilinear interpolant is a convex combination of its 8
corners); the same holds for a brick (macrocell) of ``size^3`` cells and the
samples it covers. So the structure has two parts:

* once per volume, :func:`brick_ranges`: the value range of every brick
  (8 bytes per brick, 1 bit per cell at the default brick of 4^3 cells), which
  also decides which bricks' samples are stored (:mod:`.layout`);
* per iso value, :func:`brick_table` and :func:`occupied_cell_bits`: one
  32-bit word per brick (empty bricks hold their clearance and, per octant of
  ray directions, how far ahead the bricks stay empty; occupied ones an index
  into the cell bits and which of their 8 half-size sub-bricks hold an
  occupied cell) and one bit per cell of the occupied bricks only.

A new iso value only recomputes the second part; nothing is kept for cells in
empty bricks, and brick words only for the bounding box of the occupied bricks
(:func:`crop`), to which rays are clipped. Cells touching a non-finite sample
never get their bit.
"""

from __future__ import annotations

import functools
import operator

import drjit as dr
import mitsuba as mi
import numpy as np

from . import layout
from .distances import CLEARANCE_SHIFT, empty_words

#: Default brick (macrocell) side in cells.
DEFAULT_BRICK = 4
#: An occupied brick's word: this flag, its slot in bits 8..30, its sub-brick mask in bits 0..7.
OCCUPIED = 1 << 31
#: The sub-brick mask bits of an occupied brick's word (see :func:`brick_table`).
SUB_MASKS = 0xFF
MAX_OCCUPIED_BRICKS = 1 << 23


def brick_shape(res: tuple[int, int, int], size: int) -> tuple[int, int, int]:
    """Bricks per axis ``(nbx, nby, nbz)`` for a grid of ``res = (nx, ny, nz)`` samples."""
    return tuple(-(-(n - 1) // size) for n in res)


def _windows(a: np.ndarray, axis: int, size: int, count: int, ufunc) -> np.ndarray:
    """``ufunc`` over the windows ``[b*size, b*size + size]`` (``size + 1`` samples, the
    last one shared with the next window) along ``axis``, ``b < count``; the last window
    may be cut short by the end of the axis."""
    n = a.shape[axis]
    full = min(count, (n - 1) // size)  # windows with all their samples

    def along(start, stop, step=1):
        index = [slice(None)] * a.ndim
        index[axis] = slice(start, stop, step)
        return a[tuple(index)]

    # the window's k-th samples, for every window at once: strided views, no copies
    out = along(0, full * size, size)
    for k in range(1, size + 1):
        out = ufunc(out, along(k, k + full * size, size))
    if full < count:  # the last window, short
        out = np.concatenate([out, ufunc.reduce(along(full * size, n), axis=axis, keepdims=True)], axis=axis)
    return out


def range_dtype(dtype: np.dtype) -> np.dtype:
    """The type of the brick ranges of samples of ``dtype``: float data keep theirs (NaN
    marks a brick without finite samples), 8- and 16-bit integers take float32 (exact)."""
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.floating):
        return dtype
    return np.dtype(np.float32) if dtype.itemsize <= 2 else np.dtype(np.float64)


def brick_ranges(values: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-brick ``(min, max)`` of the samples it covers, shape ``brick_shape`` as ``[z, y, x]``.

    Brick ``b`` holds cells ``b*size .. b*size + size - 1`` on each axis and so
    the samples ``b*size .. (b+1)*size`` (the last one shared with the next
    brick). Computed on the host a slab of bricks at a time, a thread per core
    (:func:`mitsuba_trilinear.io.mapped.for_each_slab`: a memory-mapped scan is
    never read whole), in the samples' own type and then :func:`range_dtype`.
    Non-finite samples are ignored: cells touching them are excluded per cell
    instead. A brick with no finite sample gets NaN bounds.
    """
    from ..io.mapped import for_each_slab

    nz, ny, nx = values.shape
    nbx, nby, nbz = brick_shape((nx, ny, nz), size)
    floating = np.issubdtype(values.dtype, np.floating)
    lo = np.empty((nbz, nby, nbx), range_dtype(values.dtype))
    hi = np.empty_like(lo)
    # fmin/fmax skip NaN; integers have none, and min/max are faster
    ops = ((lo, np.fmin), (hi, np.fmax)) if floating else ((lo, np.minimum), (hi, np.maximum))

    def slab_ranges(z0: int, slab: np.ndarray) -> None:
        if floating:
            infinite = np.isinf(slab)
            if infinite.any():
                slab = np.where(infinite, np.nan, slab)
        for result, ufunc in ops:
            plane = ufunc.reduce(slab, axis=0)
            rows = _windows(plane, 0, size, nby, ufunc)
            result[z0 // size] = _windows(rows, 1, size, nbx, ufunc)

    for_each_slab(values, size + 1, size, slab_ranges)
    return lo, hi


def brick_occupancy(brick_min: np.ndarray, brick_max: np.ndarray, iso: float) -> np.ndarray:
    """Bool per brick: its samples bracket ``iso`` (false for NaN bounds)."""
    iso32 = np.float32(iso)
    return (brick_min <= iso32) & (iso32 <= brick_max)


def _aligned_uint32(a: np.ndarray) -> mi.UInt32:
    """``a`` as a device array that kernels may load: drjit imports numpy arrays in place,
    and compiles a kernel that loads one for its address's alignment, which numpy's
    allocations leave to chance (a new kernel each time it changes); a copy on 64 bytes keeps it."""
    buffer = np.empty(a.size * 4 + 64, np.uint8)
    start = -buffer.ctypes.data % 64
    out = buffer[start:start + a.size * 4].view(np.uint32)
    out[...] = np.asarray(a).ravel()
    return mi.UInt32(out)


def crop(occupied: np.ndarray) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """Bounding box of the occupied bricks: ``(lo, shape)``, both ``[z, y, x]`` in bricks
    (shape ``(0, 0, 0)`` when none is occupied)."""
    if not occupied.any():
        return (0, 0, 0), (0, 0, 0)
    lo, hi = [], []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        used = np.flatnonzero(occupied.any(axis=other))
        lo.append(int(used[0]))
        hi.append(int(used[-1]) + 1)
    return tuple(lo), tuple(h - l for l, h in zip(lo, hi))


def brick_table(occupied: np.ndarray, size: int, slot_of: np.ndarray,
                flat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, tuple, tuple]:
    """One uint32 word per brick of the crop region (flat ``[z, y, x]`` order within
    it), the occupied bricks' flat indices in the whole brick grid, and the crop
    region itself (``lo``, ``shape`` of :func:`crop`).

    Only the crop region gets words: rays are clipped to it, and everything
    outside is empty.

    An occupied brick's word is ``OCCUPIED | slot << 8 | mask``: ``slot`` is its
    record among the stored bricks (``slot_of``, per brick of the grid; see
    :mod:`.layout`), which also numbers its cell bits (word ``slot *
    words_per_brick`` of :func:`occupied_cell_bits`, which fills ``mask``: bit
    ``sx | sy << 1 | sz << 2`` for the sub-brick of side ``size / 2`` at ``(sx,
    sy, sz)`` that holds an occupied cell; for odd sizes there are no
    sub-bricks and the mask is all ones). An empty brick's word holds its
    clearance (1..127, see :func:`~.distances.brick_clearance`) from bit
    :data:`~.distances.CLEARANCE_SHIFT` and its :func:`~.distances.distance_ahead` per octant ``o`` in
    bits ``3 o`` to ``3 o + 2``. The words are a device array.
    ``flat``: the occupied bricks' flat indices, if already known.
    """
    if flat is None:
        flat = np.flatnonzero(occupied.ravel())
    slots = slot_of[flat]  # occupied bricks are stored: their count is in the limit (check_stored_count)
    if np.any(slots < 0):
        raise AssertionError("an occupied brick is not stored")  # the pool covers every iso value asked for
    lo, shape = crop(occupied)
    (z0, y0, x0), (cz, cy, cx) = lo, shape
    region = occupied[z0:z0 + cz, y0:y0 + cy, x0:x0 + cx]
    if region.size == 0:  # nothing occupied: one empty word (drjit cannot gather from nothing)
        return mi.UInt32(1 << CLEARANCE_SHIFT), flat.astype(np.uint32, copy=False), lo, shape
    words = empty_words(region)
    values = OCCUPIED | (slots.astype(np.uint32) << 8) | (0 if size % 2 == 0 else SUB_MASKS)
    dr.scatter(words, _aligned_uint32(values), _aligned_uint32(np.flatnonzero(region.ravel())))
    dr.eval(words)  # the scatters run now, before others (the sub-brick masks) are queued on the words
    return words, flat.astype(np.uint32, copy=False), lo, shape


def check_stored_count(count: int) -> None:
    """``ValueError`` if ``count`` stored bricks do not fit the brick word's slot field
    (every occupied brick is stored, so this bounds them too): checked before the
    samples are read for them."""
    if count >= MAX_OCCUPIED_BRICKS:
        raise ValueError(f"macrocell: {count} stored bricks exceed the limit of {MAX_OCCUPIED_BRICKS}; "
                         "use larger macrocells or a narrower iso_range")


def words_per_brick(size: int) -> int:
    """32-bit words of cell bits per occupied brick (``size^3`` bits, rounded up)."""
    return -(-(size**3) // 32)


#: Cells of a brick row that one lane of :func:`occupied_cell_bits` tests: a run of at most
#: 8, so that their bits straddle at most one word boundary.
ROW_CHUNK = 8

#: Largest brick side whose bits a lane computes a word at a time, reading each of the
#: word's samples once (75 per word at side 4, where the lanes per row read 160), so
#: that the kernel, unrolled over them, stays small.
BRICK_LANE_MAX = 4

#: drjit's LLVM backend hands a kernel's lanes to its threads in blocks of this many:
#: the lanes per word pay (30 % at 512^3) only with a block for every thread, and
#: with fewer (the CT stent, 64^3 blobs) the more numerous row lanes are quicker.
LLVM_BLOCK = 16384


def occupied_cell_bits(pool, dtype, res: tuple[int, int, int], size: int, occupied_flat: np.ndarray,
                       slots: np.ndarray, stored: int, iso, bricks: mi.UInt32,
                       crop_lo: tuple[int, int, int], crop_shape: tuple[int, int, int]) -> mi.UInt32:
    """One bit per cell of the occupied bricks, computed on the device; sets the
    sub-brick masks of ``bricks`` (the words of :func:`brick_table`, over the crop
    region ``crop_lo``, ``crop_shape``, ``[z, y, x]``) on the way.

    Cell ``(lx, ly, lz)`` of the brick stored in record ``s`` is bit ``l & 31`` of
    word ``s * words_per_brick(size) + (l >> 5)``, ``l = (lz*size + ly)*size + lx``;
    there are ``stored`` records, ``slots`` those of ``occupied_flat``. A cell's bit
    is set when its 8 corners are finite and bracket ``iso``. ``pool``, ``dtype``:
    the stored samples (:mod:`.layout`); ``iso`` the kernel's iso value (a drjit
    array, so the kernel is reused for new values).

    With many occupied bricks of up to :data:`BRICK_LANE_MAX` cells a side, a lane
    tests the cells of one word of a brick (reading each of their samples once and
    writing the word); otherwise a lane takes a run of up to :data:`ROW_CHUNK`
    cells along x: it reads the four rows of samples around them once (each sample
    serves two cells) and writes their bits with one or two ORs.
    """
    n_occ = int(occupied_flat.size)
    bits = dr.zeros(mi.UInt32, max(stored * words_per_brick(size), 1))
    if n_occ == 0:
        return bits
    dr.make_opaque(bits)  # a buffer of its own first: a literal's size would end up in the kernel
    slots = mi.UInt32(slots.astype(np.uint32))
    occupied_flat = mi.UInt32(occupied_flat)
    if size <= BRICK_LANE_MAX and n_occ * words_per_brick(size) >= LLVM_BLOCK * dr.thread_count():
        sub_mask, brick = _brick_lane_bits(pool, dtype, res, size, occupied_flat, slots, iso, bits)
    else:
        sub_mask, brick = _row_lane_bits(pool, dtype, res, size, occupied_flat, slots, iso, bits)
    if size % 2 == 0:
        nbx, nby, _ = brick_shape(res, size)
        bx, by, bz = brick % nbx, (brick // nbx) % nby, brick // (nbx * nby)
        # opaque: the crop region changes with the iso value and the samples, the kernel does not
        (z0, y0, x0), (_, cy, cx) = ((dr.opaque(mi.UInt32, v, 1) for v in t) for t in (crop_lo, crop_shape))
        in_crop = ((bz - z0) * cy + (by - y0)) * cx + (bx - x0)
        dr.scatter_reduce(dr.ReduceOp.Or, bricks, sub_mask, in_crop, sub_mask != 0, mode=dr.ReduceMode.Local)
    # A pending scatter belongs to this thread's drjit state: another thread reading
    # ``bits`` or ``bricks`` before it runs fails ("remains dirty"). Run it now.
    dr.eval(bits, bricks)
    return bits


def _brick_lane_bits(pool, dtype, res, size: int, occupied: mi.UInt32, slots: mi.UInt32, iso, bits: mi.UInt32):
    """:func:`occupied_cell_bits` with a lane per word of an occupied brick's bits (its
    z layers of cells, or the whole brick where one word holds it); returns its sub-brick
    masks and bricks. The corner tests are reduced along x, then y, then z, so that each
    sample's test is made once per lane. One word per lane: a second scatter into the
    same array would start a second kernel, which reads the samples again."""
    nbx, nby, _ = brick_shape(res, size)
    side = layout.record_side(size)
    wpb = words_per_brick(size)
    layers = size if wpb == 1 else 32 // (size * size)  # z layers of cells per word
    assert wpb == 1 or layers * size * size == 32, size  # a word holds whole layers
    lane = dr.arange(mi.UInt32, dr.width(occupied) * wpb)
    index = lane // wpb if wpb > 1 else lane
    part = lane - index * wpb  # the word of the brick
    brick = dr.gather(mi.UInt32, occupied, index)
    slot = dr.gather(mi.UInt32, slots, index)
    z0 = part * layers  # the lane's first layer of cells
    origin = (brick % nbx * size, (brick // nbx) % nby * size, brick // (nbx * nby) * size + z0)
    # the planes of samples around the lane's layers: one run in the record's order (x fastest)
    count = (layers + 1) * side * side
    samples = layout.sample_run(pool, dtype, slot * layout.record_stride(size) + z0 * side * side, count, count,
                                True)
    tests = [(v <= iso, v >= iso, dr.isfinite(v)) for v in samples]

    def pairs(a, b):  # any below, any above, all finite over two sets of corners
        return a[0] | b[0], a[1] | b[1], a[2] & b[2]

    at = lambda x, y, z: tests[(z * side + y) * side + x]  # noqa: E731
    along_x = {(x, y, z): pairs(at(x, y, z), at(x + 1, y, z))
               for z in range(layers + 1) for y in range(side) for x in range(size)}
    along_y = {(x, y, z): pairs(along_x[x, y, z], along_x[x, y + 1, z])
               for z in range(layers + 1) for y in range(size) for x in range(size)}
    inside = [[origin[axis] + k < n - 1 for k in range(size)] for axis, n in enumerate(res)]
    word = mi.UInt32(0)
    sub_mask = mi.UInt32(0)
    half = size // 2
    for z in range(layers):
        subs: dict = {}
        for y in range(size):
            for x in range(size):
                below, above, finite = pairs(along_y[x, y, z], along_y[x, y, z + 1])
                on = below & above & finite & inside[0][x] & inside[1][y] & inside[2][z]
                word |= dr.select(on, mi.UInt32(1 << ((z * size + y) * size + x)), 0)
                if size % 2 == 0:
                    sub = x // half | (y // half) << 1
                    subs[sub] = subs[sub] | on if sub in subs else on
        for sub, on in subs.items():  # the layer's half-size sub-bricks
            sub_mask |= dr.select(on, mi.UInt32(1) << (sub | ((z0 + z) // half) << 2), 0)
    dr.scatter(bits, word, slot * wpb + part)
    return sub_mask, brick


def _row_lane_bits(pool, dtype, res, size: int, occupied: mi.UInt32, slots: mi.UInt32, iso, bits: mi.UInt32):
    """:func:`occupied_cell_bits` with a lane per run of cells along x; returns the
    runs' sub-brick masks and bricks."""
    nx, ny, nz = res
    nbx, nby, _ = brick_shape(res, size)
    chunk = min(size, ROW_CHUNK)
    chunks = -(-size // chunk)
    per = size * size * chunks  # lanes per brick: rows of the brick, times chunks per row
    wpb = words_per_brick(size)
    lane = dr.arange(mi.UInt32, dr.width(occupied) * per)
    index = lane // per
    local = lane - index * per
    brick = dr.gather(mi.UInt32, occupied, index)
    slot = dr.gather(mi.UInt32, slots, index)
    bx = brick % nbx
    by = (brick // nbx) % nby
    bz = brick // (nbx * nby)
    run = (local % chunks) * chunk  # local x of the run's first cell
    ly = (local // chunks) % size
    lz = local // (chunks * size)
    row_ok = (by * size + ly < ny - 1) & (bz * size + lz < nz - 1)
    # the four sample rows around the cells (y, z) .. (y + 1, z + 1), from the run on; a
    # brick's last run ends at its row's last sample where runs do not divide the side
    side = layout.record_side(size)
    base = slot * layout.record_stride(size) + (lz * side + ly) * side + run
    starts = [base + dy * side + dz * side * side for dz in (0, 1) for dy in (0, 1)]
    rows = [layout.sample_run(pool, dtype, start, chunk + 1, mi.UInt32(size + 1) - run, row_ok) for start in starts]
    below, above, finite = [], [], []
    for k in range(chunk + 1):  # sample column k: the tests of its 4 samples
        column = [r[k] for r in rows]
        below.append(functools.reduce(operator.or_, (c <= iso for c in column)))
        above.append(functools.reduce(operator.or_, (c >= iso for c in column)))
        finite.append(functools.reduce(operator.and_, (dr.isfinite(c) for c in column)))
    mask = mi.UInt32(0)
    half = size // 2
    sub_mask = mi.UInt32(0)
    for k in range(chunk):
        lx = run + k
        on = (row_ok & (lx < size) & (bx * size + lx < nx - 1) & (below[k] | below[k + 1]) & (above[k] | above[k + 1])
              & finite[k] & finite[k + 1])
        mask |= dr.select(on, mi.UInt32(1 << k), 0)
        if size % 2 == 0:
            sub = (lx // half) | ((ly // half) << 1) | ((lz // half) << 2)
            sub_mask |= dr.select(on, mi.UInt32(1) << sub, 0)
    first = (lz * size + ly) * size + run  # the run's first cell, in the brick's bit order
    word = slot * wpb + (first >> 5)
    shift = first & 31
    dr.scatter_reduce(dr.ReduceOp.Or, bits, mask << shift, word, mask != 0, mode=dr.ReduceMode.Local)
    spill = shift + chunk > 32  # bits past the word boundary (then shift > 0: no shift by 32 is used)
    dr.scatter_reduce(dr.ReduceOp.Or, bits, mask >> (32 - shift), word + 1, (mask != 0) & spill,
                      mode=dr.ReduceMode.Local)
    return sub_mask, brick


def vertex_gradients(values: np.ndarray) -> np.ndarray:
    """Central-difference gradient per sample in grid units, shape ``(nz, ny, nx, 3)`` as (x, y, z).

    One-sided differences on the boundary. Samples next to non-finite data get
    NaN, which the normal computation replaces by the analytic gradient.
    """
    v = np.where(np.isfinite(values), values, np.nan).astype(np.float64)
    gz, gy, gx = np.gradient(v)
    return np.stack([gx, gy, gz], axis=-1).astype(np.float32)
