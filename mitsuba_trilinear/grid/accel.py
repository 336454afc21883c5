"""Acceleration data: which bricks and cells can hold the isosurface.

A cell can contain a crossing of the iso value only if ``min(corners) <= iso
<= max(corners)`` (the trilinear interpolant is a convex combination of its 8
corners); the same holds for a brick (macrocell) of ``size^3`` cells and the
samples it covers. So the structure has two parts:

* once per volume, :func:`brick_ranges`: the value range of every brick
  (8 bytes per brick, 1 bit per cell at the default brick of 4^3 cells), which
  also decides which bricks' samples are stored (:mod:`.layout`);
* once per set of stored bricks, :func:`cell_ranges`: each cell's range as two
  8-bit levels of its brick's range (2 bytes per cell);
* per iso value, :func:`brick_table` and :class:`CellBits`: one
  32-bit word per brick (empty bricks hold their clearance and, per octant of
  ray directions, how far ahead the bricks stay empty; occupied ones an index
  into the cell bits and which of their 8 half-size sub-bricks hold an
  occupied cell) and one bit per cell of the occupied bricks only, from the
  levels: every cell that brackets the value, and the few within a level of
  it, in which the walk's solver finds no crossing.

A new iso value only recomputes the last part, from the levels (a quarter of
the bytes of the samples, or less); nothing is kept for cells in empty bricks,
and brick words only for the bounding box of the occupied bricks
(:func:`crop`), to which rays are clipped. Cells touching a non-finite sample
never get their bit.
"""

from __future__ import annotations

import functools
import operator

import drjit as dr
import mitsuba as mi
import numpy as np

from ..frozen import frozen_kernel
from . import distances, layout
from .distances import CLEARANCE_SHIFT

#: Default brick (macrocell) side in cells.
DEFAULT_BRICK = 4
#: An occupied brick's word: this flag, its slot in bits 8..30, its sub-brick mask in bits 0..7.
OCCUPIED = 1 << 31
#: The sub-brick mask bits of an occupied brick's word (see :func:`brick_table`).
SUB_MASKS = 0xFF
MAX_OCCUPIED_BRICKS = 1 << 23
#: Samples the stored records may hold: the kernel indexes them in unsigned 32-bit arithmetic.
MAX_STORED_SAMPLES = 2**32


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


def crop(zyx: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """Bounding box of the occupied bricks at ``zyx`` (their ``[z, y, x]`` coordinates, in
    flat order, as :func:`numpy.unravel_index` gives them): ``(lo, shape)``, both ``[z, y, x]``
    in bricks (shape ``(0, 0, 0)`` when none is occupied)."""
    z, y, x = zyx
    if not z.size:
        return (0, 0, 0), (0, 0, 0)
    lo = (int(z[0]), int(y.min()), int(x.min()))  # flat order: z ascends
    hi = (int(z[-1]) + 1, int(y.max()) + 1, int(x.max()) + 1)
    return lo, tuple(h - l for l, h in zip(lo, hi))


def brick_table(occupied: np.ndarray, size: int, slot_of: np.ndarray, flat: np.ndarray | None = None,
                cells: "CellBits | None" = None, words: mi.UInt32 | None = None,
                region: tuple | None = None) -> tuple[mi.UInt32, np.ndarray, tuple, tuple]:
    """One uint32 word per brick of the crop region (``[z, y, x]`` order within it, rows
    of :func:`~.distances.row_stride` words: past a row's end, empty bricks), the
    occupied bricks' flat indices in the whole brick grid, and the crop region itself
    (``lo``, ``shape`` of :func:`crop`).

    Only the crop region gets words: rays are clipped to it, and everything
    outside is empty.

    An occupied brick's word is ``OCCUPIED | slot << 8 | mask``: ``slot`` is its
    record among the stored bricks (``slot_of``, per brick of the grid; see
    :mod:`.layout`), which also numbers its cell bits (word ``slot *
    words_per_brick`` of :class:`CellBits`); ``mask`` has bit ``sx | sy << 1 | sz << 2``
    for the sub-brick of side ``size / 2`` at ``(sx, sy, sz)`` that holds an occupied
    cell (from ``cells``; without, 0), all ones for odd sizes, which have no
    sub-bricks. An empty brick's word holds its
    clearance (1..127, see :func:`~.distances.brick_clearance`) from bit
    :data:`~.distances.CLEARANCE_SHIFT` and its :func:`~.distances.distance_ahead` per octant ``o`` in
    bits ``3 o`` to ``3 o + 2``. The words are a device array.

    ``flat``: the occupied bricks' flat indices, if already known. ``cells``: the cell
    bits to make for these bricks, launched while the host computes the clearance.
    ``words`` and ``region``: the words and crop region of an earlier table of the same
    occupied bricks, whose empty words stand (their occupied words are made again).
    """
    if flat is None:
        flat = np.flatnonzero(occupied.ravel())
    slots = slot_of[flat]  # occupied bricks are stored: their count is in the limit (check_stored_count)
    if np.any(slots < 0):
        raise AssertionError("an occupied brick is not stored")  # the pool covers every iso value asked for
    zyx = np.unravel_index(flat, occupied.shape)  # a pass over the occupied bricks, not over all
    lo, shape = crop(zyx) if region is None else region
    (z0, y0, x0), (cz, cy, cx) = lo, shape
    inside = occupied[z0:z0 + cz, y0:y0 + cy, x0:x0 + cx]
    # Every array to upload first, then the kernels: reaching device memory waits for
    # the kernels queued before (layout.Uploads).
    job = distances.EmptyWords(inside) if words is None and inside.size else None
    first = len(job.sizes) if job is not None else 0
    uploads = layout.Uploads((job.sizes if job is not None else []) + [flat.size, flat.size]
                             + (cells.sizes if cells is not None else []))
    uploads.host[first][:] = slots
    z, y, x = zyx  # the occupied words, in rows of row_stride words
    uploads.host[first + 1][:] = ((z - z0) * cy + (y - y0)) * distances.row_stride(cx) + (x - x0)
    if job is not None:
        job.erode(uploads, 0)
    if cells is not None:
        cells.launch(uploads, first + 2, uploads.device(first), flat.size)
    if not inside.size:  # nothing occupied: one empty word (drjit cannot gather from nothing)
        return mi.UInt32(1 << CLEARANCE_SHIFT), flat.astype(np.uint32, copy=False), lo, shape
    if job is not None:
        words = job.finish(uploads, 0)
    if size % 2:
        masks = SUB_MASKS
    else:
        masks = cells.masks if cells is not None else 0
    dr.scatter(words, OCCUPIED | (uploads.device(first) << 8) | masks, uploads.device(first + 1))
    dr.eval(words)
    return words, flat.astype(np.uint32, copy=False), lo, shape


def check_stored_count(count: int, size: int) -> None:
    """``ValueError`` if ``count`` stored bricks of ``size`` do not fit the brick word's slot
    field (every occupied brick is stored, so this bounds them too), or their records hold
    more samples than the kernel's 32-bit sample index reaches: checked before the
    samples are read for them."""
    if count >= MAX_OCCUPIED_BRICKS:
        raise ValueError(f"macrocell: {count} stored bricks exceed the limit of {MAX_OCCUPIED_BRICKS}; "
                         "use larger macrocells or a narrower iso_range")
    samples = count * layout.record_stride(size)
    if samples > MAX_STORED_SAMPLES:
        raise ValueError(f"macrocell: {count} stored bricks of {size}^3 cells hold {samples} samples, more than "
                         f"the limit of {MAX_STORED_SAMPLES}; use smaller macrocells or a narrower iso_range")


def words_per_brick(size: int) -> int:
    """32-bit words of cell bits per occupied brick (``size^3`` bits, rounded up)."""
    return -(-(size**3) // 32)


#: A cell's value range is kept per stored brick as two 8-bit levels of its brick's range
#: (:func:`cell_ranges`): a new iso value reads 2 bytes per cell, not the samples.
RANGE_LEVELS = 255
#: Range words of one lane of :class:`CellBits`: the 32 cells of one word of bits.
RANGES_PER_BITS = 16


def range_words(size: int) -> int:
    """32-bit words of cell ranges per stored brick: two cells (16 bits each) to a word."""
    return -(-(size**3) // 2)


def range_scales(brick_min: np.ndarray, brick_max: np.ndarray) -> np.ndarray:
    """Per brick ``(min, scale)``, float32, shape ``brick_min.shape + (2,)``: a value ``v``
    of the brick is at level ``(v - min) * scale`` of :data:`RANGE_LEVELS` (``scale =
    RANGE_LEVELS / (max - min)``; 0 where the range is empty or not finite: every cell
    of such a brick is a candidate)."""
    lo, hi = np.asarray(brick_min, np.float32), np.asarray(brick_max, np.float32)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        span = hi - lo
        scale = np.where(np.isfinite(span) & (span > 0), np.float32(RANGE_LEVELS) / span, np.float32(0))
    return np.stack([np.where(np.isfinite(lo), lo, 0), scale], axis=-1).astype(np.float32)


def cell_ranges(pool, dtype, res: tuple[int, int, int], size: int, bricks: np.ndarray, scales: np.ndarray):
    """Per stored brick, each cell's value range as two levels of its brick's range: the
    device words behind :class:`CellBits`, made once per set of stored bricks.

    ``pool``, ``dtype``: the stored samples (:mod:`.layout`); ``bricks``: the flat brick
    index of each record; ``scales``: their :func:`range_scales`. Cell ``l`` (bit order
    of :class:`CellBits`) of record ``s`` is the 16 bits ``(l & 1) * 16`` of word
    ``s * range_words(size) + (l >> 1)``: ``low | high << 8``, ``low = floor((min - m) * k)``
    and ``high = ceil((max - m) * k)`` of its 8 corners (``(m, k)`` the brick's scale),
    clamped to ``[0, RANGE_LEVELS]``; ``low = RANGE_LEVELS, high = 0`` (never a candidate)
    for a cell with a non-finite corner or beyond the grid. Rounding is monotonic, so a
    cell whose corners bracket a value has levels that bracket the value's level computed
    the same way: the test of :class:`CellBits` keeps every such cell.

    Returns ``(words, scales)`` as device arrays.
    """
    count = int(bricks.size)
    per = range_words(size)
    lane = dr.arange(mi.UInt32, max(count, 1) * per)
    slot = lane // per
    pair = lane - slot * per
    brick = dr.gather(mi.UInt32, layout.device_uint32(bricks), slot)
    scales = np.ascontiguousarray(scales if count else np.zeros((1, 2)), np.float32)  # drjit cannot gather from nothing
    scale_of = dr.reinterpret_array(mi.Float, layout.device_uint32(scales.view(np.uint32)))
    low_of, k = dr.gather(mi.Float, scale_of, 2 * slot), dr.gather(mi.Float, scale_of, 2 * slot + 1)
    nbx, nby, _ = brick_shape(res, size)
    origin = (brick % nbx * size, (brick // nbx) % nby * size, brick // (nbx * nby) * size)
    word = mi.UInt32(0)
    for half in (0, 1):
        cell = 2 * pair + half
        local = mi.Vector3i(mi.Int32(cell % size), mi.Int32((cell // size) % size), mi.Int32(cell // (size * size)))
        valid = cell < size**3
        for axis in range(3):
            valid &= origin[axis] + mi.UInt32(local[axis]) < res[axis] - 1
        corners = [layout.sample(pool, dtype, index, valid) for index in layout.corner_indices(size, slot, local)]
        lo = functools.reduce(dr.minimum, corners)
        hi = functools.reduce(dr.maximum, corners)
        valid &= functools.reduce(operator.and_, (dr.isfinite(c) for c in corners))
        level_lo = dr.clip(dr.floor((lo - low_of) * k), 0, RANGE_LEVELS)
        level_hi = dr.clip(dr.ceil((hi - low_of) * k), 0, RANGE_LEVELS)
        level_lo = dr.select(k == 0, 0, level_lo)
        level_hi = dr.select(k == 0, RANGE_LEVELS, level_hi)
        levels = dr.select(valid, mi.UInt32(level_lo) | (mi.UInt32(level_hi) << 8), mi.UInt32(RANGE_LEVELS))
        word |= levels << (16 * half)
    dr.make_opaque(word, scale_of)
    return word, scale_of


@functools.lru_cache(maxsize=8)
def _sub_brick_cells(size: int) -> np.ndarray:
    """Per word of a brick's cell bits and half-size sub-brick (``[part, sub]``, sub
    ``sx | sy << 1 | sz << 2``): the bits of the word's cells that lie in the sub-brick."""
    cell = np.arange(words_per_brick(size) * 32)
    lx, ly, lz = cell % size, cell // size % size, cell // (size * size)
    half = size // 2
    sub = np.where(cell < size**3, lx // half | (ly // half) << 1 | (lz // half) << 2, 8)
    bits = np.uint64(1) << (cell % 32).astype(np.uint64)
    table = np.zeros((words_per_brick(size), 8), np.uint64)
    for s in range(8):
        table[:, s] = np.where(sub == s, bits, 0).reshape(-1, 32).sum(axis=1)
    return table.astype(np.uint32)


#: Words of cell bits per brick up to which the cell-bit kernel holds the sub-brick table
#: (:func:`_sub_brick_cells`) as constants, a select per word, instead of gathering it.
TABLE_CONSTANTS = 4


class CellBits:
    """One bit per cell of the occupied bricks, computed on the device from the cell ranges
    (:func:`cell_ranges`; ``ranges``, ``scales``) of the ``stored`` records, for the
    kernel's iso value ``iso`` (a drjit array, so the kernel is reused for new values);
    launched by :func:`brick_table`, which gives the occupied bricks' records.

    Cell ``(lx, ly, lz)`` of the brick stored in record ``s`` is bit ``l & 31`` of
    word ``s * words_per_brick(size) + (l >> 5)``, ``l = (lz*size + ly)*size + lx``.
    A cell's bit is set when its range's levels bracket the level of ``iso``: every
    cell whose 8 finite corners bracket ``iso``, and the few others within a level of
    it, in which the walk's solver finds no crossing. A lane takes one word of a
    brick's bits and reads its cells' 16 range words (2 bytes per cell, where the
    samples take 4 per sample and more): this is what a new iso value costs, with
    the kernel replayed, not traced again.

    After :meth:`launch`: ``bits`` and, for even sizes, ``masks``, per occupied brick the
    sub-bricks that hold a set bit (see :func:`brick_table`).
    """

    def __init__(self, ranges, scales, size: int, stored: int, iso) -> None:
        self.ranges, self.scales, self.size, self.stored, self.iso = ranges, scales, size, stored, iso
        #: The uploads it fills (:class:`~.layout.Uploads`): the sub-brick table, for even sizes
        #: with more than :data:`TABLE_CONSTANTS` words of bits per brick.
        self._table = size % 2 == 0 and words_per_brick(size) > TABLE_CONSTANTS
        self.sizes = [_sub_brick_cells(size).size] if self._table else []
        self.bits = self.masks = None

    def launch(self, uploads: layout.Uploads, first: int, slots: mi.UInt32, count: int) -> None:
        """Launch the kernel for ``count`` occupied bricks in records ``slots`` (a device array)."""
        wpb = words_per_brick(self.size)
        bits = dr.zeros(mi.UInt32, max(self.stored * wpb, 1))  # not opaque: drjit would copy it before the scatter
        table = mi.UInt32(0)
        if self._table:
            uploads.host[first][:] = _sub_brick_cells(self.size).ravel()
            table = uploads.device(first)
        if count == 0:
            self.bits, self.masks = bits, mi.UInt32(0)
            return
        masks = dr.zeros(mi.UInt32, count)  # likewise
        self.bits, self.masks = _cell_bits(self.ranges, self.scales, dr.arange(mi.UInt32, count * wpb), slots,
                                           self.iso, bits, masks, table, self.size)


@frozen_kernel(limit=8)
def _cell_bits(ranges, scales, lane, slots, iso, bits, masks, table, size):
    """The kernel of :class:`CellBits` (``lane``: one per word of bits to make; ``table``:
    :func:`_sub_brick_cells` for even sizes above :data:`TABLE_CONSTANTS` words per brick;
    ``masks``: zeros, a word per occupied brick)."""
    wpb = words_per_brick(size)
    index = lane // wpb
    part = lane - index * wpb  # the word of the brick's bits
    slot = dr.gather(mi.UInt32, slots, index)
    low_of, k = dr.gather(mi.Float, scales, 2 * slot), dr.gather(mi.Float, scales, 2 * slot + 1)
    level = dr.select(k == 0, 0.0, dr.clip((iso - low_of) * k, 0, RANGE_LEVELS))
    per = range_words(size)
    if per % RANGES_PER_BITS == 0:  # the lane's 16 range words as one aligned packet (vector loads)
        packet = dr.gather(mi.ArrayXu, ranges, slot * (per // RANGES_PER_BITS) + part,
                           shape=(RANGES_PER_BITS, dr.width(lane)))
    word = mi.UInt32(0)
    for i in range(RANGES_PER_BITS):
        pair = part * RANGES_PER_BITS + i
        there = mi.Bool(True) if per % RANGES_PER_BITS == 0 else pair < per
        levels = packet[i] if per % RANGES_PER_BITS == 0 else dr.gather(mi.UInt32, ranges, slot * per + pair, there)
        for h in (0, 1):
            q = levels >> (16 * h)
            on = there & (mi.Float(q & 0xFF) <= level) & (level <= mi.Float((q >> 8) & 0xFF))
            word |= dr.select(on, mi.UInt32(1 << (2 * i + h)), 0)
    dr.scatter(bits, word, slot * wpb + part)
    if size % 2 == 0:  # the sub-bricks holding a set bit: the word against each one's cells
        sub_mask = mi.UInt32(0)
        cells = _sub_brick_cells(size)
        for sub in range(8):
            if wpb > TABLE_CONSTANTS:
                mask = dr.gather(mi.UInt32, table, part * 8 + sub)
            else:  # a few words per brick: the table's column as constants
                mask = mi.UInt32(int(cells[wpb - 1, sub]))
                for w in range(wpb - 2, -1, -1):
                    mask = dr.select(part == w, int(cells[w, sub]), mask)
            sub_mask |= dr.select((word & mask) != 0, mi.UInt32(1 << sub), 0)
        dr.scatter_reduce(dr.ReduceOp.Or, masks, sub_mask, index, sub_mask != 0, mode=dr.ReduceMode.Local)
    return bits, masks


def vertex_gradients(values: np.ndarray) -> np.ndarray:
    """Central-difference gradient per sample in grid units, shape ``(nz, ny, nx, 3)`` as (x, y, z).

    One-sided differences on the boundary. Samples next to non-finite data get
    NaN, which the normal computation replaces by the analytic gradient.
    """
    v = np.where(np.isfinite(values), values, np.nan).astype(np.float64)
    gz, gy, gx = np.gradient(v)
    return np.stack([gx, gy, gz], axis=-1).astype(np.float32)
