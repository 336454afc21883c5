"""Acceleration data: which bricks and cells can hold the isosurface.

A cell can contain a crossing of the iso value only if ``min(corners) <= iso
<= max(corners)`` (the trilinear interpolant is a convex combination of its 8
corners); the same holds for a brick (macrocell) of ``size^3`` cells and the
samples it covers. So the structure has two parts:

* once per volume, :func:`brick_ranges`: the value range of every brick
  (8 bytes per brick, 1 bit per cell at the default brick of 4^3 cells), which
  also decides which bricks' samples are stored (:mod:`.layout`);
* per iso value, :func:`brick_table` and :func:`occupied_cell_bits`: one
  32-bit word per brick (empty bricks hold their clearance, occupied ones an
  index into the cell bits and which of their 8 half-size sub-bricks hold an
  occupied cell) and one bit per cell of the occupied bricks only.

A new iso value only recomputes the second part; nothing is kept for cells in
empty bricks, and brick words only for the bounding box of the occupied bricks
(:func:`crop`), to which rays are clipped. Cells touching a non-finite sample
never get their bit.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from . import layout

#: Default brick (macrocell) side in cells.
DEFAULT_BRICK = 4
#: Largest clearance stored per empty brick (in bricks; it fits the word's low byte).
MAX_CLEARANCE = 255
#: An occupied brick's word: this flag, its slot in bits 8..30, its sub-brick mask in bits 0..7.
OCCUPIED = 1 << 31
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


def brick_clearance(occupied: np.ndarray, cap: int = MAX_CLEARANCE) -> np.ndarray:
    """Chebyshev distance (in bricks) from every brick to the nearest occupied one, capped.

    0 for occupied bricks. An empty brick at distance ``k`` is the centre of a
    cube of ``(2k - 1)^3`` empty bricks, which a ray crosses in one step.
    Computed by repeated 3x3x3 dilation (three 1-D passes each), stopping
    once nothing new is reached.
    """
    dist = np.full(occupied.shape, cap, dtype=np.uint8)
    reach = np.ascontiguousarray(occupied, dtype=bool)
    dist[reach] = 0
    for k in range(1, cap):
        grown = reach.copy()
        for axis in range(3):
            src = grown.copy()
            lead = [slice(None)] * 3
            tail = [slice(None)] * 3
            lead[axis], tail[axis] = slice(1, None), slice(None, -1)
            grown[tuple(lead)] |= src[tuple(tail)]
            grown[tuple(tail)] |= src[tuple(lead)]
        new = grown & ~reach
        if not new.any():
            break
        dist[new] = k
        reach = grown
    return dist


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


def brick_table(occupied: np.ndarray, size: int, slot_of: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple, tuple]:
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
    sub-bricks and the mask is all ones). An empty brick's word is its
    clearance (1..255, see :func:`brick_clearance`).
    """
    flat = np.flatnonzero(occupied.ravel())
    slots = slot_of[flat]
    for what, count in (("occupied", flat.size), ("stored", int(slot_of.max()) + 1)):
        if count >= MAX_OCCUPIED_BRICKS:
            raise ValueError(f"macrocell: {count} {what} bricks exceed the limit of {MAX_OCCUPIED_BRICKS}; "
                             "use larger macrocells" + (" or a narrower iso_range" if what == "stored" else ""))
    if np.any(slots < 0):
        raise AssertionError("an occupied brick is not stored")  # the pool covers every iso value asked for
    lo, shape = crop(occupied)
    (z0, y0, x0), (cz, cy, cx) = lo, shape
    region = occupied[z0:z0 + cz, y0:y0 + cy, x0:x0 + cx]
    words = brick_clearance(region).astype(np.uint32).ravel()
    words[np.flatnonzero(region.ravel())] = (OCCUPIED | (slots.astype(np.uint32) << 8)
                                            | (0 if size % 2 == 0 else 0xFF))
    if words.size == 0:
        words = np.ones(1, np.uint32)  # nothing occupied: one empty word (drjit cannot gather from nothing)
    return words, flat.astype(np.uint32), lo, shape


def words_per_brick(size: int) -> int:
    """32-bit words of cell bits per occupied brick (``size^3`` bits, rounded up)."""
    return -(-(size**3) // 32)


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
    """
    nx, ny, nz = res
    nbx, nby, _ = brick_shape(res, size)
    per = size**3
    wpb = words_per_brick(size)
    n_occ = int(occupied_flat.size)
    bits = dr.zeros(mi.UInt32, max(stored * wpb, 1))
    if n_occ == 0:
        return bits
    dr.make_opaque(bits)  # a buffer of its own first: a literal's size would end up in the kernel
    lane = dr.arange(mi.UInt32, n_occ * per)
    index = lane // per
    local = lane - index * per
    brick = dr.gather(mi.UInt32, mi.UInt32(occupied_flat), index)
    slot = dr.gather(mi.UInt32, mi.UInt32(slots.astype(np.uint32)), index)
    bx = brick % nbx
    by = (brick // nbx) % nby
    bz = brick // (nbx * nby)
    lx = local % size
    ly = (local // size) % size
    lz = local // (size * size)
    cx, cy, cz = bx * size + lx, by * size + ly, bz * size + lz
    valid = (cx < nx - 1) & (cy < ny - 1) & (cz < nz - 1)
    below, above, finite = mi.Bool(False), mi.Bool(False), mi.Bool(True)
    for corner in layout.corner_indices(size, slot, mi.Vector3i(mi.Int32(lx), mi.Int32(ly), mi.Int32(lz))):
        c = layout.sample(pool, dtype, corner, valid)
        below |= c <= iso
        above |= c >= iso
        finite &= dr.isfinite(c)
    on = valid & below & above & finite
    dr.scatter_reduce(dr.ReduceOp.Or, bits, mi.UInt32(1) << (local & 31), slot * wpb + (local >> 5), on,
                      mode=dr.ReduceMode.Local)
    if size % 2 == 0:
        half = size // 2
        sub = (lx // half) | ((ly // half) << 1) | ((lz // half) << 2)
        # opaque: the crop region changes with the iso value and the samples, the kernel does not
        (z0, y0, x0), (_, cy, cx) = ((dr.opaque(mi.UInt32, v, 1) for v in t) for t in (crop_lo, crop_shape))
        in_crop = ((bz - z0) * cy + (by - y0)) * cx + (bx - x0)
        dr.scatter_reduce(dr.ReduceOp.Or, bricks, mi.UInt32(1) << sub, in_crop, on, mode=dr.ReduceMode.Local)
    # A pending scatter belongs to this thread's drjit state: another thread reading
    # ``bits`` or ``bricks`` before it runs fails ("remains dirty"). Run it now.
    dr.eval(bits, bricks)
    return bits


def vertex_gradients(values: np.ndarray) -> np.ndarray:
    """Central-difference gradient per sample in grid units, shape ``(nz, ny, nx, 3)`` as (x, y, z).

    One-sided differences on the boundary. Samples next to non-finite data get
    NaN, which the normal computation replaces by the analytic gradient.
    """
    v = np.where(np.isfinite(values), values, np.nan).astype(np.float64)
    gz, gy, gx = np.gradient(v)
    return np.stack([gx, gy, gz], axis=-1).astype(np.float32)
