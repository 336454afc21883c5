"""The device copy of a volume's samples that all its isosurfaces share."""

from __future__ import annotations

import weakref

import mitsuba as mi
import numpy as np

from ..cache import SharedCache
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
        # brick ranges by brick size, and the gradients: made on first use, kept
        self._derived: SharedCache[object, object] = SharedCache(weak=False)

    def brick_ranges(self, brick: int) -> tuple[np.ndarray, np.ndarray]:
        return self._derived.get_or_make(
            ("ranges", brick), lambda: accel.brick_ranges(self.device_values, self._volume().resolution, brick))

    def gradients(self) -> mi.Float:
        return self._derived.get_or_make(
            "gradients", lambda: mi.Float(accel.vertex_gradients(self._volume().values).ravel()))


# One entry per Volume object (Volumes compare by identity) while an Isosurface
# uses its device copy: the SharedSamples are held weakly.
_SHARED: SharedCache[Volume, SharedSamples] = SharedCache()


def shared_samples(volume: Volume) -> SharedSamples:
    """The device copy of ``volume`` that its isosurfaces share (made on first use)."""
    return _SHARED.get_or_make(volume, lambda: SharedSamples(volume))
