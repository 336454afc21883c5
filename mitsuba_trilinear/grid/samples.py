"""The device copy of a volume's samples that all its isosurfaces share: only the bricks they need.

Which bricks are stored (sparse residency): those whose value range meets
one of the value intervals the volume's isosurfaces asked for (each its iso
value, or an ``iso_range`` declared for later ``set_iso`` calls, or all
bricks), and, for an isosurface that evaluates its field near the surface
(silhouette derivatives), their neighbours within a ``halo`` of bricks. An
isosurface asking for values not covered yet makes a new set of stored bricks
for everybody: the isosurfaces of the volume are told and rebuild their
acceleration words (nothing is recompiled).
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np

from ..cache import SharedCache
from ..io.mapped import for_each_slab
from ..volume import Volume
from . import accel, layout
from .distances import brick_clearance

#: Volumes of at most this many samples store every brick by default (a new iso value
#: never reads the samples again); larger ones only the bricks their iso values need.
ALL_BRICKS_SAMPLES = 1 << 24

#: Gradient values (three per record sample) that smooth normals may keep: drjit arrays and
#: the kernel's index into them are 32-bit.
MAX_GRADIENT_VALUES = 2**32 - 1

#: ``iso_range`` value that stores every brick with a finite sample.
ALL = "all"


@dataclass(frozen=True, eq=False)
class Pool:
    """The stored bricks of one volume for one brick size.

    ``samples``: the device records (:mod:`.layout`; one of zeros when no brick is
    stored), ``dtype`` their storage type; ``slot_of``: per brick (flat ``[z, y, x]``)
    its record, -1 if not stored; ``count``: the stored bricks;
    ``covers``: the ``(interval, halo)`` requests it was made for (intervals in kernel
    units, or :data:`ALL`; ``halo``: the bricks stored around those meeting the interval);
    ``ranges``, ``scales``: the records' cell ranges (:func:`accel.cell_ranges`).
    """

    samples: object
    dtype: np.dtype
    slot_of: np.ndarray
    count: int
    covers: tuple
    ranges: object
    scales: object

    @property
    def nbytes(self) -> int:
        return layout.pool_bytes(self.samples)

    @property
    def range_bytes(self) -> int:
        """Device bytes of the cell ranges and their scales."""
        import drjit as dr

        return 4 * (dr.width(self.ranges) + dr.width(self.scales))

    def covered(self, interval, halo: int = 0) -> bool:
        if any(given == ALL for given, _ in self.covers):
            return True
        if interval == ALL:
            return False
        lo, hi = interval
        return any(a <= lo and hi <= b and h >= halo for (a, b), h in self.covers)


class SharedSamples:
    """Device data of one Volume that every isosurface of it shares: per brick size the
    value ranges of the bricks (computed on first use, streaming) and the stored bricks."""

    def __init__(self, volume: Volume) -> None:
        self._volume = weakref.ref(volume)
        source = volume.values.dtype
        self.source_dtype = source
        self.dtype = layout.storage_dtype(source)
        # float data are stored centred on their mid-range, in float32: differences stay
        # resolved even for values like 1e6 +- 1e-2, and a new iso value does not touch
        # them. Integer and float16 samples are exact in float32 as they are.
        self._centred = self.dtype == np.float32
        # brick ranges by brick size: made on first use, kept
        self._derived: SharedCache[object, object] = SharedCache(weak=False)
        lo, hi = self.ranges(accel.DEFAULT_BRICK)
        if np.issubdtype(lo.dtype, np.floating) and np.isnan(lo).all():  # NaN: a brick without finite samples
            raise ValueError(f"{volume.source}: no finite samples (all NaN or infinite)")
        self.finite_range = (float(np.nanmin(lo)), float(np.nanmax(hi)))
        self.centre = float(0.5 * (self.finite_range[0] + self.finite_range[1])) if self._centred else 0.0
        self._lock = threading.Lock()
        self._pools: dict[int, Pool] = {}
        self._gradients: dict[int, tuple] = {}  # brick size -> (slot_of of its pool, gradient records)
        self._users: dict[int, weakref.WeakSet] = {}

    # -- units -------------------------------------------------------------
    def kernel_value(self, x):
        """Value(s) ``x`` of the data in the kernel's units: centred float32 for float data
        (the same arithmetic as the samples, so a sample equal to ``x`` stays equal), plain
        float32 for the others."""
        if self._centred:
            dt = self.source_dtype.type
            return (np.asarray(x, dtype=self.source_dtype) - dt(self.centre)).astype(np.float32)
        return np.asarray(x).astype(np.float32, copy=False)

    def _stored(self, slab: np.ndarray) -> np.ndarray:
        if self._centred:
            return (slab - self.source_dtype.type(self.centre)).astype(np.float32)
        return slab

    # -- per brick size ----------------------------------------------------
    def ranges(self, brick: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-brick ``(min, max)`` in the data's units (:func:`accel.brick_ranges`)."""
        return self._derived.get_or_make(("ranges", brick), lambda: accel.brick_ranges(self._volume().values, brick))

    def kernel_ranges(self, brick: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`ranges` in kernel units (NaN where a brick has no finite sample)."""
        def make():
            return tuple(self.kernel_value(r) for r in self.ranges(brick))  # NaN stays NaN
        return self._derived.get_or_make(("kernel ranges", brick), make)

    def pool(self, brick: int, interval, user=None, halo: int = 0) -> Pool:
        """The stored bricks of size ``brick`` covering ``interval`` (kernel units ``(lo, hi)``
        or :data:`ALL`) and, with ``halo`` > 0, every brick within ``halo`` bricks
        (Chebyshev distance) of those; ``user`` (an isosurface) is told through
        ``user._pool_changed()`` when a later request stores another set."""
        request = (interval, int(halo))
        with self._lock:
            current = self._pools.get(brick)
            if user is not None:
                self._users.setdefault(brick, weakref.WeakSet()).add(user)
            if current is not None and current.covered(*request):
                return current
            covers = (request,) if current is None else current.covers + (request,)
        made = self._make_pool(brick, covers, current)  # outside the lock: it reads the samples
        with self._lock:
            current = self._pools.get(brick)
            if current is not None and current.covered(*request) and set(covers) <= set(current.covers):
                return current  # another thread stored at least as much meanwhile
            self._pools[brick] = made
            others = [u for u in self._users.get(brick, ()) if u is not user]
        for other in others:
            other._pool_changed()
        return made

    def _make_pool(self, brick: int, covers: tuple, current: Pool | None = None) -> Pool:
        lo, hi = self.kernel_ranges(brick)
        # NaN: a brick without finite samples. An infinite bound is a finite sample beyond
        # float32 after centring (data near float32's limits): such a brick is stored, and
        # occupied when its bounds bracket the iso value, as brick_occupancy says.
        valued = ~np.isnan(lo)
        if any(interval == ALL for interval, _ in covers):
            stored = valued
        else:
            stored = np.zeros(lo.shape, bool)
            for (a, b), halo in covers:
                meets = valued & (lo <= b) & (hi >= a)
                # within ``halo`` bricks of one that meets the interval (a capped Chebyshev distance)
                stored |= meets if halo == 0 else brick_clearance(meets, cap=halo + 1) <= halo
            stored &= valued
        accel.check_stored_count(int(np.count_nonzero(stored)), brick)  # before reading anything
        if current is not None and np.array_equal(stored.ravel(), current.slot_of >= 0):
            # the same bricks: keep their records (nothing is read again)
            return Pool(current.samples, current.dtype, current.slot_of, current.count, tuple(covers),
                        current.ranges, current.scales)
        records, slot_of = self._records(brick, stored)
        samples = layout.upload(records)
        flat = np.flatnonzero(stored.ravel())  # the records' bricks, in slot order
        scales = accel.range_scales(lo.ravel()[flat], hi.ravel()[flat])
        ranges, scales = accel.cell_ranges(samples, self.dtype, self._volume().resolution, brick, flat, scales)
        return Pool(samples, self.dtype, slot_of, int(flat.size), tuple(covers), ranges, scales)

    def _records(self, size: int, stored: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The records of the ``stored`` bricks (flat order) and every brick's slot."""
        values = self._volume().values
        nbz, nby, nbx = stored.shape
        flat = np.flatnonzero(stored.ravel())
        slot_of = np.full(stored.size, -1, np.int32)
        slot_of[flat] = np.arange(flat.size, dtype=np.int32)
        side, stride = layout.record_side(size), layout.record_stride(size)
        records = np.zeros((max(flat.size, 1), stride), self.dtype)  # drjit cannot gather from nothing
        layers = np.flatnonzero(stored.reshape(nbz, -1).any(axis=1))

        def layer_records(z0: int, slab: np.ndarray) -> None:  # one layer of bricks; its own rows
            bz = z0 // size
            slab = self._stored(slab)
            # zeros beyond the grid: never a corner of a valid cell
            padded = np.zeros((side, nby * size + 1, nbx * size + 1), self.dtype)
            padded[:slab.shape[0], :slab.shape[1], :slab.shape[2]] = slab
            sz, sy, sx = padded.strides
            view = np.lib.stride_tricks.as_strided(padded, (nby, nbx, side, side, side),
                                                   (size * sy, size * sx, sz, sy, sx), writeable=False)
            by, bx = np.nonzero(stored[bz])
            records[slot_of[(bz * nby + by) * nbx + bx], :side**3] = view[by, bx].reshape(by.size, side**3)

        for_each_slab(values, side, size, layer_records, only=layers)
        return records, slot_of

    def gradient_records(self, pool: Pool, size: int):
        """Per stored brick of ``pool`` (bricks of ``size``), the central-difference gradients
        of its record's samples (:func:`accel.vertex_gradients` of the whole grid, x, y, z
        interleaved per sample, in the records' order): the device array behind smooth
        normals. Made on first use for each set of stored bricks; the last one per size is kept."""
        import mitsuba as mi

        with self._lock:
            kept = self._gradients.get(size)
            if kept is not None and kept[0] is pool.slot_of:
                return kept[1]
        values = 3 * layout.record_stride(size) * pool.count
        if values > MAX_GRADIENT_VALUES:  # before the host array (16 GiB and more) is made
            raise ValueError(f"normals='smooth': {pool.count} stored bricks of {size}^3 cells need {values} gradient "
                             f"values, more than the limit of {MAX_GRADIENT_VALUES} (32-bit indices); "
                             "use normals='analytic' or a narrower iso_range")
        records = mi.Float(self._gradient_records(size, pool.slot_of, pool.count).ravel())
        with self._lock:
            self._gradients[size] = (pool.slot_of, records)
        return records

    def _gradient_records(self, size: int, slot_of: np.ndarray, count: int) -> np.ndarray:
        """(records, stride, 3) float32: :meth:`gradient_records` on the host, a layer of
        bricks at a time (its rows, one more on either side for the differences across it)."""
        values = self._volume().values
        nz, ny, nx = values.shape
        nbz, nby, nbx = accel.brick_shape((nx, ny, nz), size)[::-1]
        stored = slot_of.reshape(nbz, nby, nbx) >= 0
        side, stride = layout.record_side(size), layout.record_stride(size)
        out = np.zeros((max(count, 1), stride, 3), np.float32)
        for bz in np.flatnonzero(stored.reshape(nbz, -1).any(axis=1)):
            z0 = int(bz) * size
            lo, hi = max(z0 - 1, 0), min(z0 + side + 1, nz)
            # rows z0 .. z0 + side - 1 of the whole grid's gradients: inside the slab each
            # has both neighbours, or it is a row on the grid's boundary (one-sided there too)
            g = accel.vertex_gradients(values[lo:hi])[z0 - lo:min(z0 + side, nz) - lo]
            padded = np.zeros((side, nby * size + 1, nbx * size + 1, 3), np.float32)  # zeros beyond the grid
            padded[:g.shape[0], :ny, :nx] = g
            sz, sy, sx, sc = padded.strides
            view = np.lib.stride_tricks.as_strided(padded, (nby, nbx, side, side, side, 3),
                                                   (size * sy, size * sx, sz, sy, sx, sc), writeable=False)
            by, bx = np.nonzero(stored[bz])
            out[slot_of[(bz * nby + by) * nbx + bx], :side**3] = view[by, bx].reshape(by.size, side**3, 3)
        return out


# One entry per Volume object (Volumes compare by identity) while an Isosurface
# uses its device copy: the SharedSamples are held weakly.
_SHARED: SharedCache[Volume, SharedSamples] = SharedCache()


def shared_samples(volume: Volume) -> SharedSamples:
    """The device copy of ``volume`` that its isosurfaces share (made on first use)."""
    return _SHARED.get_or_make(volume, lambda: SharedSamples(volume))
