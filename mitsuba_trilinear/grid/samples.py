"""The device copy of a volume's samples that all its isosurfaces share."""

from __future__ import annotations

import threading
import weakref

import mitsuba as mi
import numpy as np

from ..volume import Volume
from . import accel, layout


class SharedSamples:
    """Device data of one Volume that every isosurface of it shares: the centred
    float32 samples in blocked order, brick value ranges per brick size and
    per-sample gradients (the latter two computed on first use)."""

    def __init__(self, volume: Volume) -> None:
        values = volume.values
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            raise ValueError(f"{volume.source}: no finite samples (all NaN or infinite)")
        self.finite_range = (float(finite.min()), float(finite.max()))
        # The kernel works on float32 samples centred on the data's mid-range:
        # differences stay resolved even for values like 1e6 +- 1e-2, and a new
        # iso value does not touch the samples.
        self.centre = float(0.5 * (self.finite_range[0] + self.finite_range[1]))
        centred = (values - values.dtype.type(self.centre)).astype(np.float32)
        self.device_values = mi.Float(layout.blocked(centred))
        self._volume = weakref.ref(volume)
        self._ranges: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._gradients: mi.Float | None = None

    def brick_ranges(self, brick: int) -> tuple[np.ndarray, np.ndarray]:
        if brick not in self._ranges:
            ranges = accel.brick_ranges(self.device_values, self._volume().resolution, brick)
            with _SHARING:
                self._ranges.setdefault(brick, ranges)
        return self._ranges[brick]

    def gradients(self) -> mi.Float:
        if self._gradients is None:
            gradients = mi.Float(accel.vertex_gradients(self._volume().values).ravel())
            with _SHARING:
                if self._gradients is None:
                    self._gradients = gradients
        return self._gradients


# One entry per live Volume object (Volumes compare by identity), held weakly:
# the device copy lives as long as an Isosurface uses it.
_SHARED: "weakref.WeakKeyDictionary[Volume, weakref.ref[SharedSamples]]" = weakref.WeakKeyDictionary()


# Mitsuba builds shapes in parallel, and a thread waiting for a drjit kernel
# may run another shape's constructor meanwhile: so nothing is computed while
# the lock is held, and the first result stored is the one all share.
_SHARING = threading.Lock()


def shared_samples(volume: Volume) -> SharedSamples:
    ref = _SHARED.get(volume)
    shared = ref() if ref is not None else None
    if shared is None:
        made = SharedSamples(volume)
        with _SHARING:
            ref = _SHARED.get(volume)
            shared = ref() if ref is not None else None
            if shared is None:
                shared = made
                _SHARED[volume] = weakref.ref(made)
    return shared
