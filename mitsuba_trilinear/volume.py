"""Scalar volume data: a validated 3-D sample array and its placement in space.

Conventions (shared with Mitsuba's ``gridvolume`` and ``sdfgrid``): the array
is indexed ``values[k, j, i]`` = ``[z, y, x]``. Sample ``values[k, j, i]`` sits
at world position ``offset + (i*sx, j*sy, k*sz)`` with ``spacing=(sx, sy, sz)``.
Non-finite samples (NaN, +-inf) are allowed: every cell that touches one is
treated as empty and never produces a hit.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


def _as_triple(value, name: str, positive: bool) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected 3 numbers (x, y, z), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite numbers, got {tuple(arr)}")
    if positive and not np.all(arr > 0):
        raise ValueError(f"{name}: expected positive numbers, got {tuple(arr)}")
    return tuple(float(v) for v in arr)


def validate_values(values, source: str = "values") -> np.ndarray:
    """Return ``values`` as a C-contiguous ``[z, y, x]`` float array, or raise.

    float64 and 32/64-bit integer input stays float64, everything else becomes
    float32.

    ``source`` names the parameter or file in error messages.
    """
    try:
        arr = np.asarray(values)
    except Exception as exc:  # e.g. ragged nested lists
        raise ValueError(f"{source}: cannot be read as an array ({exc})") from None
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_
    ):
        raise ValueError(f"{source}: expected a numeric array, got dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise ValueError(f"{source}: expected real values, got dtype {arr.dtype}")
    if arr.ndim != 3:
        raise ValueError(
            f"{source}: expected a 3-D array indexed [z, y, x], got {arr.ndim}-D shape {arr.shape}"
        )
    if min(arr.shape) < 2:
        raise ValueError(
            f"{source}: every axis needs at least 2 samples to form a cell, got shape {arr.shape} [z, y, x]"
        )
    # float64 and wide integers keep float64, so that data with a large offset
    # (values ~1e6 varying by 1e-2) survives until the kernel centres it.
    wide = arr.dtype == np.float64 or (np.issubdtype(arr.dtype, np.integer) and arr.dtype.itemsize >= 4)
    return np.ascontiguousarray(arr, dtype=np.float64 if wide else np.float32)


def validate_iso(iso, name: str = "iso") -> float:
    """Return ``iso`` as a finite float, or raise ``ValueError`` naming it."""
    try:
        value = float(iso)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {iso!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value}")
    return value


@dataclass(frozen=True)
class Volume:
    """A scalar grid with its placement.

    Parameters
    ----------
    values : array_like, shape (nz, ny, nx)
        Samples, indexed ``[z, y, x]``; at least 2 per axis. Stored as float64
        when given as float64 or 32/64-bit integers, else as float32.
    spacing : float or (sx, sy, sz)
        Distance between neighbouring samples along x, y, z (world units).
    offset : (ox, oy, oz)
        World position of sample ``values[0, 0, 0]``.
    source : str
        Where the data came from (file name or ``"values"``), for messages.
    """

    values: np.ndarray
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str = field(default="values", compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", validate_values(self.values, self.source))
        object.__setattr__(self, "spacing", _as_triple(self.spacing, "spacing", True))
        object.__setattr__(self, "offset", _as_triple(self.offset, "offset", False))

    @property
    def shape(self) -> tuple[int, int, int]:
        """Sample counts ``(nz, ny, nx)``."""
        return self.values.shape  # type: ignore[return-value]

    @property
    def resolution(self) -> tuple[int, int, int]:
        """Sample counts ``(nx, ny, nz)``."""
        nz, ny, nx = self.values.shape
        return nx, ny, nz

    @property
    def extent(self) -> tuple[float, float, float]:
        """World size of the grid box along x, y, z."""
        return tuple((n - 1) * s for n, s in zip(self.resolution, self.spacing))  # type: ignore[return-value]


def load_volume(path: str | os.PathLike, **options) -> Volume:
    """Load a volume file; the format follows the file name's suffix.

    See :mod:`mitsuba_trilinear.loaders` for the formats and their options.
    """
    from .loaders import load

    return load(path, **options)


def as_volume(data, spacing: Sequence[float] | float = (1, 1, 1), offset=(0, 0, 0)) -> Volume:
    """Return ``data`` if it is a :class:`Volume`, else wrap the array in one."""
    if isinstance(data, Volume):
        return data
    return Volume(data, spacing=spacing, offset=offset)
