"""Validation of user-given numbers: the one place that turns a bad integer or
triple into a ``ValueError`` naming the parameter, expected vs got."""

from __future__ import annotations

import numbers

import numpy as np


def as_int(value, name: str, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an ``int`` within ``[minimum, maximum]`` (either bound optional), or raise.

    Accepts Python and numpy integers and integral floats (``3.0``, as scene
    properties and command lines give them); refuses booleans, other floats,
    strings and non-finite values.
    """
    integral = isinstance(value, (numbers.Integral, np.integer)) or (
        isinstance(value, (float, np.floating)) and np.isfinite(value) and float(value).is_integer()
    )
    if maximum is None:
        bound = "" if minimum is None else f" >= {minimum}"
    else:
        bound = f" <= {maximum}" if minimum is None else f" in [{minimum}, {maximum}]"
    if isinstance(value, (bool, np.bool_)) or not integral:
        raise ValueError(f"{name}: expected an integer{bound}, got {value!r}")
    v = int(value)
    if (minimum is not None and v < minimum) or (maximum is not None and v > maximum):
        raise ValueError(f"{name}: expected an integer{bound}, got {v}")
    return v


def as_triple(value, name: str, positive: bool = False) -> tuple[float, float, float]:
    """``value`` (a number, repeated, or 3 numbers x, y, z) as 3 finite floats, or raise;
    ``positive=True`` also requires each to be > 0."""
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
