"""How far a ray may skip through empty bricks: per brick, its clearance and its
distances ahead, made for a new iso value on bits packed along x.

* :func:`brick_clearance`: the Chebyshev distance to the nearest occupied brick
  (the centre of a cube of empty bricks);
* :func:`distance_ahead`: per octant of ray directions, the largest cube of empty
  bricks that starts at the brick and extends towards the octant: right past a
  surface, where the clearance is 1, the way ahead is often long.

:func:`empty_words` packs both into the brick words of
:func:`~mitsuba_trilinear.grid.accel.brick_table`, which the walk of
:mod:`~mitsuba_trilinear.grid.kernel` reads.
"""

from __future__ import annotations

import functools
import operator

import drjit as dr
import mitsuba as mi
import numpy as np

from ..frozen import frozen_kernel
from .layout import Uploads

#: Bits per octant of ray directions of an empty brick's :func:`distance_ahead` (its
#: word's bits 0..23, see :func:`brick_table`), and the largest distance they hold.
AHEAD_BITS = 3
MAX_AHEAD = (1 << AHEAD_BITS) - 1
#: Where an empty brick's word keeps its clearance (bits 24..30), and the largest one kept.
CLEARANCE_SHIFT = 8 * AHEAD_BITS
MAX_CLEARANCE = (1 << (31 - CLEARANCE_SHIFT)) - 1
#: Bit planes of a clearance up to :data:`MAX_CLEARANCE`.
CLEARANCE_BITS = MAX_CLEARANCE.bit_length()


def brick_clearance(occupied: np.ndarray, cap: int = MAX_CLEARANCE) -> np.ndarray:
    """Chebyshev distance (in bricks) from every brick to the nearest occupied one, capped.

    0 for occupied bricks. An empty brick at distance ``k`` is the centre of a
    cube of ``(2k - 1)^3`` empty bricks, which a ray crosses in one step.
    Computed by repeated 3x3x3 dilation, stopping once everything is reached, on
    bits: rows along x are packed 64 bricks to a word (a dilation is a few shifts
    and ORs per word, not per brick), and the distance ``sum over k of [not yet
    reached after k dilations]`` is counted in bit planes, unpacked once at the end.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.size == 0 or not occupied.any() or cap == 0:
        dist = np.full(occupied.shape, cap, dtype=np.uint8)
        dist[occupied] = 0
        return dist
    nz, ny, nx = occupied.shape
    # at most ``cap`` additions: the count is the capped distance (shifts and minima of uint8
    # arrays are slow in numpy, products and ORs are not)
    count = np.zeros((nz, ny, _row_words(nx) * 64), np.uint8)
    for j, plane in enumerate(_clearance_planes(occupied, cap)):
        rows = np.ascontiguousarray(np.moveaxis(plane, 0, 2)).view(np.uint8)
        count |= np.unpackbits(rows, axis=2, bitorder="little") * np.uint8(1 << j)
    return np.ascontiguousarray(count[:, :, :nx])


def _row_words(nx: int) -> int:
    """uint64 words per row of ``nx`` bricks packed a bit each."""
    return -(-nx // 64)


def _pack_rows(bits: np.ndarray, spare: int = 0) -> np.ndarray:
    """Bools ``[z, y, x]`` packed along x into uint64 words, words first: ``[w, z, y]``,
    bit ``i`` of word ``w`` is x = ``64 w + i``; ``spare`` zero words end each row. Words
    first, so that every operation on them runs over whole (z, y) planes, not over rows
    of a few words."""
    nz, ny, nx = bits.shape
    packed = np.zeros((nz, ny, (_row_words(nx) + spare) * 8), np.uint8)
    packed[:, :, :-(-nx // 8)] = np.packbits(bits, axis=2, bitorder="little")
    return np.ascontiguousarray(np.moveaxis(packed.view(np.uint64), 2, 0))


def _clearance_planes(occupied: np.ndarray, cap: int) -> list:
    """Bit planes (least significant first) of :func:`brick_clearance`, packed as
    :func:`_pack_rows`; bits past a row's end are undefined."""
    nz, ny, nx = occupied.shape
    words = _row_words(nx)
    reach = _pack_rows(occupied)
    row = np.zeros(words * 64, bool)
    row[:nx] = True
    inside = np.packbits(row, bitorder="little").view(np.uint64)[:, None, None]  # the bits that are bricks
    one, top = np.uint64(1), np.uint64(63)
    planes: list = []  # bit planes of the distance, least significant first
    for k in range(cap):
        missing = ~reach & inside
        if not missing.any():
            break
        carry = missing  # add one where not reached yet (ripple carry through the planes)
        for plane in planes:
            carry, plane[...] = plane & carry, plane ^ carry
        if carry.any():
            planes.append(carry)
        if k + 1 == cap:
            break
        grown = reach | (reach << one) | (reach >> one)  # along x, then across words
        grown[1:] |= reach[:-1] >> top
        grown[:-1] |= reach[1:] << top
        for axis in (1, 2):  # z, y
            lead, tail = [slice(None)] * 3, [slice(None)] * 3
            lead[axis], tail[axis] = slice(1, None), slice(None, -1)
            src = grown.copy()
            grown[tuple(lead)] |= src[tuple(tail)]
            grown[tuple(tail)] |= src[tuple(lead)]
        reach = grown & inside
    return planes


#: Words that the last kernel of :func:`empty_words` writes as one packet (a vector store):
#: 32 scatters of a word each took over 20 times as long as 4 packets of 8.
WORDS_PACKET = 8


def row_stride(nx: int) -> int:
    """Words per row of :func:`empty_words` for rows of ``nx`` bricks: ``nx`` rounded up to
    a multiple of :data:`WORDS_PACKET`."""
    return WORDS_PACKET * -(-nx // WORDS_PACKET)


def _fill_rows(dst: np.ndarray, packed: np.ndarray) -> None:
    """Packed rows (:func:`_pack_rows`, ``[w, z, y]`` uint64) into the uint32 words
    ``dst`` (flat ``[z, y, q]``, 8-byte aligned): bit ``i`` of word ``q`` is x = ``32 q + i``."""
    words, nz, ny = packed.shape
    dst.view(np.uint64).reshape(nz, ny, words)[...] = np.moveaxis(packed, 0, 2)


class _Rows:
    """Device bit rows ``[z, y, q]`` of a ``(nz, ny, words)`` array, sizes opaque (the
    arrays change with the iso value, the kernels do not). A PyTree (drjit's loops and
    frozen functions take it apart): ``lane`` numbers the words, made outside the
    frozen kernel that reads it (a size made inside one would be replayed as recorded)."""

    DRJIT_STRUCT = {"nz": mi.UInt32, "ny": mi.UInt32, "words": mi.UInt32, "inverse_ny": mi.Float64,
                    "inverse_words": mi.Float64, "lane": mi.UInt32}

    def __init__(self, nz: int = 1, ny: int = 1, words: int = 1, lanes: bool = False):
        self.nz, self.ny, self.words = (dr.opaque(mi.UInt32, v, 1) for v in (nz, ny, words))
        self.inverse_ny, self.inverse_words = (dr.opaque(mi.Float64, 1.0 / v, 1) for v in (ny, words))
        self.lane = dr.arange(mi.UInt32, nz * ny * words) if lanes else mi.UInt32(0)

    @staticmethod
    def _divmod(n: mi.UInt32, d: mi.UInt32, inverse: mi.Float64):
        """``(n // d, n % d)`` by a float64 product, corrected by one: CPUs divide
        integer vectors a lane at a time."""
        quotient = mi.UInt32(mi.Float64(n) * inverse)
        rest = mi.Int32(n) - mi.Int32(quotient * d)
        quotient = dr.select(rest < 0, quotient - 1, dr.select(rest >= mi.Int32(d), quotient + 1, quotient))
        return quotient, n - quotient * d

    def lanes(self):
        """A lane per word: ``(z, y, q)`` (made with ``lanes=True``)."""
        row, q = self._divmod(self.lane, self.words, self.inverse_words)
        z, y = self._divmod(row, self.ny, self.inverse_ny)
        return z, y, q

    def at(self, rows: mi.UInt32, z, y, q, outside: int | None = None) -> mi.UInt32:
        """Word ``(z, y, q)`` of ``rows``; ``outside`` past the array's ends (None: never past)."""
        index = (z * self.ny + y) * self.words + q
        if outside is None:
            return dr.gather(mi.UInt32, rows, index)
        inside = (z < self.nz) & (y < self.ny) & (q < self.words)
        return dr.select(inside, dr.gather(mi.UInt32, rows, index, inside), outside)


def transpose32(rows: list) -> list:
    """The 32 x 32 bit matrix ``rows`` (bit ``c`` of ``rows[r]``, 32 ``mi.UInt32``)
    transposed, lane by lane: bit ``r`` of ``out[c]``. Blocks of half the bits are
    swapped, then of a quarter, and so on."""
    a = list(rows)
    width, mask = 16, 0x0000FFFF
    while width:
        for k in range(32):
            if not k & width:
                t = ((a[k] >> width) ^ a[k + width]) & mask
                a[k] = a[k] ^ (t << width)
                a[k + width] = a[k + width] ^ t
        width >>= 1
        mask ^= mask << width
    return a


def empty_words(occupied: np.ndarray) -> mi.UInt32:
    """Device words (``[z, y, x]`` flat, rows of :func:`row_stride` words: the bricks past a
    row's end are empty ones) of the bricks of ``occupied`` as if all were empty:
    :func:`distance_ahead` in bits 0..23 (octant ``o``'s in bits ``3 o`` to ``3 o + 2``)
    and :func:`brick_clearance` from bit :data:`CLEARANCE_SHIFT` on.

    Bits packed along x, 32 bricks to a word, a lane per word. ``E_k``, the bricks at
    the low corner of an empty cube of side ``k``, is ``E_(k-1)`` eroded by a cube of
    side 2 (a kernel per ``k``); octant ``o``'s cube of side ``k`` at ``b`` has its low
    corner ``k - 1`` bricks back along the octant's negative axes, so the array is
    padded by ``MAX_AHEAD - 1`` empty bricks before it on each axis. Cubes nest: the
    ``k`` whose cube is empty run from 1 up, and the distance is read off where that
    run ends. The clearance's bit planes come from the host (:func:`_clearance_planes`),
    made while the device erodes (:class:`EmptyWords`). A last kernel transposes each
    word's 32 bit planes into its 32 bricks' words.
    """
    job = EmptyWords(occupied)
    uploads = Uploads(job.sizes)
    job.erode(uploads, 0)
    return job.finish(uploads, 0)


class EmptyWords:
    """:func:`empty_words` in two steps, for callers that launch other kernels between
    them: :meth:`erode` launches the device's erosions, :meth:`finish` computes the
    clearance on the host meanwhile, then launches the kernel that makes the words.
    ``sizes``: the :class:`~mitsuba_trilinear.grid.layout.Uploads` they fill, from index
    ``first`` on."""

    def __init__(self, occupied: np.ndarray) -> None:
        self.occupied = occupied
        nz, ny, nx = occupied.shape
        back = MAX_AHEAD - 1
        # a spare word ends each row: the words a row's last brick needs stay in the row
        padded, host = 2 * (_row_words(nx + back) + 1), 2 * _row_words(nx)  # uint32 words per row
        self._rows = _Rows(nz + back, ny + back, padded, lanes=True)
        self._host_rows = _Rows(nz, ny, host)  # the host's rows: 64 bricks to a word
        # as many clearance planes as it has bits, whatever the data: the same kernels for all
        self.sizes = [(nz + back) * (ny + back) * padded] + [nz * ny * host] * CLEARANCE_BITS
        self._levels = None

    def erode(self, uploads: Uploads, first: int) -> None:
        """Fill the empty bricks' bits and launch the erosions."""
        nz, ny, nx = self.occupied.shape
        back = MAX_AHEAD - 1
        padded = np.zeros((nz + back, ny + back, nx + back), bool)
        padded[back:, back:, back:] = self.occupied
        _fill_rows(uploads.host[first], ~_pack_rows(padded, spare=1))  # past a row's end: empty
        self._levels = _erosions(uploads.device(first), self._rows)

    def finish(self, uploads: Uploads, first: int) -> mi.UInt32:
        """The clearance (host), then the words' kernel (launched): the device words."""
        nz, ny, nx = self.occupied.shape
        clearance = _clearance_planes(self.occupied, MAX_CLEARANCE)
        planes = []
        for k in range(CLEARANCE_BITS):
            dst = uploads.host[first + 1 + k]
            if k < len(clearance):
                _fill_rows(dst, clearance[k])
            else:
                dst[:] = 0
            planes.append(uploads.device(first + 1 + k))
        row = row_stride(nx)
        words = dr.zeros(mi.UInt32, nz * ny * row)  # not opaque: drjit would copy it before the scatters
        return _distance_words(self._levels, planes, _Rows(nz, ny, -(-nx // 32), lanes=True), self._host_rows,
                               self._rows, dr.opaque(mi.UInt32, row // WORDS_PACKET, 1), words)


@frozen_kernel(limit=4)
def _erosions(empty: mi.UInt32, rows: _Rows) -> list:
    """``E_k`` for ``k = 1 .. MAX_AHEAD`` (see :func:`empty_words`) from the padded array's
    empty bits: a kernel each."""
    z, y, q = rows.lanes()
    levels = [empty]
    for _ in range(1, MAX_AHEAD):  # E_k: E_(k-1) at b and its 7 neighbours towards +x, +y, +z
        prev = levels[-1]
        ends = [functools.reduce(operator.and_, (rows.at(prev, z + dz, y + dy, q + dq, 0xFFFFFFFF)
                                                 for dz in (0, 1) for dy in (0, 1)))
                for dq in (0, 1)]
        level = ends[0] & ((ends[0] >> 1) | (ends[1] << 31))
        dr.eval(level)
        levels.append(level)
    return levels


@frozen_kernel(limit=4)
def _distance_words(levels: list, clearance: list, out_rows: _Rows, host_rows: _Rows, rows: _Rows,
                    packets: mi.UInt32, words: mi.UInt32) -> mi.UInt32:
    """The last kernel of :func:`empty_words` (``levels``: :func:`_erosions`, ``clearance``:
    the clearance's bit planes from the host), replayed: tracing its kernels cost more
    than running them for all but the largest arrays. ``words``: rows of ``packets``
    packets of :data:`WORDS_PACKET` (:func:`row_stride`), written a packet at a time."""
    back = MAX_AHEAD - 1
    z, y, q = out_rows.lanes()
    planes = []  # bit p of the words, as 32-brick plane words
    for octant in range(8):
        neg_x, neg_y, neg_z = octant & 1, (octant >> 1) & 1, (octant >> 2) & 1
        cube_empty = [None]  # cube_empty[k]: is the octant's cube of side k empty (k = 1..MAX_AHEAD)?
        for k, level in enumerate(levels):
            zp, yp = z + (back - k * neg_z), y + (back - k * neg_y)
            shift = back - k * neg_x  # padded x of the word's first brick, past 32 q
            word = rows.at(level, zp, yp, q)
            if shift:
                word = (word >> shift) | (rows.at(level, zp, yp, q + 1) << (32 - shift))
            cube_empty.append(word)
        for bit in range(AHEAD_BITS):
            plane = mi.UInt32(0)
            k = 1
            while k <= MAX_AHEAD:  # each run [a, k] of distances with this bit set: cube a empty, k + 1 not
                if (k >> bit) & 1:
                    a = k
                    while k < MAX_AHEAD and ((k + 1) >> bit) & 1:
                        k += 1
                    plane |= cube_empty[a] & ~cube_empty[k + 1] if k < MAX_AHEAD else cube_empty[a]
                k += 1
            planes.append(plane)
    planes += [host_rows.at(c, z, y, q) for c in clearance]
    planes.append(mi.UInt32(0))  # bit 31: not occupied
    out = transpose32(planes)  # bricks 32 q .. 32 q + 31 of the row
    per = 32 // WORDS_PACKET
    for j in range(per):
        packet = q * per + j
        # added to zeros, each word once: plain scatters into one array would start a kernel each
        dr.scatter_add(words, mi.ArrayXu(*out[j * WORDS_PACKET:(j + 1) * WORDS_PACKET]),
                       (z * out_rows.ny + y) * packets + packet, packet < packets, mode=dr.ReduceMode.NoConflicts)
    return words


def distance_ahead(occupied: np.ndarray) -> np.ndarray:
    """Per brick and octant of ray directions: the side of the largest cube of empty bricks
    that has the brick at a corner and extends towards the octant, capped at
    :data:`MAX_AHEAD`; ``uint8 [z, y, x, octant]``, 0 for occupied bricks.

    Octant ``o`` holds the directions whose x component is negative or zero if bit 0 of
    ``o`` is set (y: bit 1, z: bit 2). A ray in an empty brick heading into octant ``o``
    stays in empty bricks until it leaves that cube, which only the cube's far faces
    allow, so the walk crosses it in one step. Right past a surface, where the
    :func:`brick_clearance` is 1, the way ahead is often long. Bricks outside the array
    count as empty. Read back from the brick words (:func:`brick_table`), which hold them.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.size == 0:
        return np.zeros(occupied.shape + (8,), np.uint8)
    nz, ny, nx = occupied.shape
    words = np.array(empty_words(occupied)).reshape(nz, ny, row_stride(nx))[:, :, :nx]
    ahead = np.stack([(words >> (AHEAD_BITS * o)) & MAX_AHEAD for o in range(8)], axis=-1).astype(np.uint8)
    ahead[occupied] = 0
    return ahead
