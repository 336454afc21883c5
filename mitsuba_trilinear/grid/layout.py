"""Device layout of the samples: the stored bricks, each with its apron, in the samples' own type.

Cells are grouped in bricks of ``s^3`` (the macrocell). Only the bricks that
the scene's iso values need are stored (:mod:`mitsuba_trilinear.grid.samples`
decides which), each as one record of its ``(s + 1)^3`` samples: the samples
on its far faces are repeated from the next brick, so the 8 corners of any of
its cells lie in its own record, a few cache lines, found from the brick word
alone (no second table). Records are padded to a multiple of 4 samples.

Types: 8- and 16-bit integers are packed into 32-bit words (drjit has no
16-bit integer arrays) and unpacked in the kernel, float16 stays float16,
float32 and float64 data are stored as centred float32 (see
:class:`~mitsuba_trilinear.grid.samples.SharedSamples`). Every stored type is
exact in float32, which the kernel computes in.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

#: Storage kinds by sample dtype: (bits per sample, signed) for the packed integers.
PACKED = {np.dtype(np.uint8): (8, False), np.dtype(np.int8): (8, True),
          np.dtype(np.uint16): (16, False), np.dtype(np.int16): (16, True)}


def storage_dtype(dtype: np.dtype) -> np.dtype:
    """The type a sample of ``dtype`` is stored in on the device."""
    dtype = np.dtype(dtype)
    if dtype in PACKED or dtype == np.float16:
        return dtype
    return np.dtype(np.float32)


def record_side(size: int) -> int:
    """Samples per axis of a brick record: ``size + 1``."""
    return size + 1


def record_stride(size: int) -> int:
    """Samples per record: ``(size + 1)^3`` rounded up to a multiple of 4."""
    return -(-record_side(size) ** 3 // 4) * 4


def upload(records: np.ndarray):
    """The device array of ``records`` (flat, in a :func:`storage_dtype`)."""
    dtype = records.dtype
    flat = np.ascontiguousarray(records).ravel()
    if dtype in PACKED:
        return mi.UInt32(flat.view(np.uint32))  # records are multiples of 4 samples
    if dtype == np.float16:
        return dr.float16_array_t(mi.Float)(flat)
    return mi.Float(flat.astype(np.float32, copy=False))


def device_uint32(a: np.ndarray) -> mi.UInt32:
    """``a`` (any integer array, values in uint32) copied into a device array of drjit's own.

    drjit imports a numpy array in place: a kernel that loads one is compiled for the
    array's alignment (which numpy leaves to chance: a new kernel when it changes), and
    a frozen kernel replayed on it may read it after numpy freed it (wrong words seen on
    the CPU). A copy into memory that drjit allocated, and keeps, has neither problem.
    It waits for the kernels queued before it (see :class:`Uploads`)."""
    a = np.asarray(a).ravel()
    uploads = Uploads([a.size])
    uploads.host[0][:] = a
    return uploads.device(0)


class Uploads:
    """Device uint32 arrays of drjit's own (see :func:`device_uint32`) of the given
    sizes, filled on the host through ``host[k]`` and taken with :meth:`device` once
    filled, up to the first kernel that reads them.

    On the CPU (LLVM), ``host[k]`` is the CPU view of the device memory, made while
    nothing else is queued: reaching device memory waits for the queued kernels, so
    arrays allocated together up front let the host fill them while kernels launched
    meanwhile run. Elsewhere ``host[k]`` is a numpy array, copied by the first
    :meth:`device` call that takes it.
    """

    def __init__(self, sizes) -> None:
        self._sizes = [int(n) for n in sizes]
        if dr.backend_v(mi.UInt32) == dr.JitBackend.LLVM:
            self._arrays = [dr.empty(mi.UInt32, max(n, 1)) for n in self._sizes]
            dr.eval(*self._arrays)
            self.host = [array.numpy()[:n] for array, n in zip(self._arrays, self._sizes)]
        else:
            self._arrays = [None] * len(self._sizes)
            self.host = [np.empty(n, np.uint32) for n in self._sizes]

    def device(self, k: int) -> mi.UInt32:
        """The device array ``k`` (its host part filled); ``UInt32(0)`` if it has no element."""
        if not self._sizes[k]:
            return mi.UInt32(0)
        if self._arrays[k] is None:
            self._arrays[k] = mi.UInt32(self.host[k])
        return self._arrays[k]


def pool_bytes(pool) -> int:
    """Device bytes of a pool made by :func:`upload`."""
    itemsize = 2 if dr.type_v(pool) == dr.VarType.Float16 else 4
    return itemsize * dr.width(pool)


def sample(pool, dtype: np.dtype, index: mi.UInt32, active) -> mi.Float:
    """Sample ``index`` of the pool as float32 (``dtype``: the pool's :func:`storage_dtype`)."""
    dtype = np.dtype(dtype)
    if dtype in PACKED:
        bits, signed = PACKED[dtype]
        per_word = 32 // bits
        word = dr.gather(mi.UInt32, pool, index // per_word, active)
        shift = (index % per_word) * bits
        if signed:  # the sample's top bit to bit 31, then an arithmetic shift back
            return mi.Float(mi.Int32(word << (32 - bits - shift)) >> (32 - bits))
        return mi.Float((word >> shift) & ((1 << bits) - 1))
    if dtype == np.float16:
        return mi.Float(dr.gather(dr.float16_array_t(mi.Float), pool, index, active))
    return dr.gather(mi.Float, pool, index, active)


def corner_indices(size: int, slot: mi.UInt32, local: mi.Vector3i) -> list:
    """Pool indices of the 8 corners (bits x | y << 1 | z << 2) of the cell at ``local``
    (``0 <= local < size``) of the brick stored in record ``slot``."""
    side = record_side(size)
    base = slot * record_stride(size) + mi.UInt32((local.z * side + local.y) * side + local.x)
    return [base + ((k & 1) + ((k >> 1) & 1) * side + (k >> 2) * side * side) for k in range(8)]
