"""Scalar volume data: a validated 3-D sample array and its placement in space.

Conventions (shared with Mitsuba's ``gridvolume`` and ``sdfgrid``): the array
is indexed ``values[k, j, i]`` = ``[z, y, x]``. Sample ``values[k, j, i]`` sits
at world position ``offset + R @ (i*sx, j*sy, k*sz)`` with
``spacing=(sx, sy, sz)`` and ``R`` the ``orientation`` (identity unless the
file's voxel axes are oblique). Non-finite samples (NaN, +-inf) are allowed:
every cell that touches one is treated as empty and never produces a hit.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .checks import as_triple


#: Sample types kept as they are (on the host and on the device, converted in the kernel):
#: every value of them is exact in float32.
NATIVE_DTYPES = tuple(np.dtype(t) for t in ("uint8", "int8", "uint16", "int16", "float16", "float32"))


def validate_values(values, source: str = "values") -> np.ndarray:
    """Return ``values`` as a C-contiguous ``[z, y, x]`` array in native byte order, or raise.

    uint8, int8, uint16, int16, float16 and float32 keep their type (a
    memory-mapped array stays mapped, nothing is copied); bool becomes uint8;
    float64 and 32/64-bit integers become float64, which the kernel centres
    before rounding to float32.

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
    native = arr.dtype.newbyteorder("=")
    if arr.dtype == np.bool_:
        native = np.dtype(np.uint8)
    elif native not in NATIVE_DTYPES:
        # float64 and wide integers keep float64, so that data with a large offset
        # (values ~1e6 varying by 1e-2) survives until the kernel centres it.
        native = np.dtype(np.float64)
    return np.ascontiguousarray(arr, dtype=native)  # no copy when it already is (a memory map stays one)


def _orientation(value) -> tuple[tuple[float, ...], ...]:
    """Validate a 3x3 matrix whose columns are the world directions of the i, j, k axes."""
    arr = np.asarray(np.eye(3) if value is None else value, dtype=np.float64)
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise ValueError(f"orientation: expected a finite 3x3 matrix (columns: directions of x, y, z), got {arr.shape}")
    norms = np.linalg.norm(arr, axis=0)
    if np.any(norms == 0):
        raise ValueError("orientation: a column (axis direction) is zero")
    arr = arr / norms
    # nearly dependent columns would make the world-to-grid map blow up rounding errors
    if abs(np.linalg.det(arr)) < 1e-6:
        raise ValueError("orientation: the axis directions are (nearly) coplanar")
    return tuple(tuple(float(v) for v in row) for row in arr)


class EmptySurfaceWarning(UserWarning):
    """The iso value cannot produce a surface: it lies outside the range of the
    finite samples, or the volume is constant."""


def warn_if_empty(source: str, value_range: tuple[float, float], iso: float, kind: str = "volume",
                  stacklevel: int = 2) -> None:
    """Raise :class:`EmptySurfaceWarning` if ``iso`` cannot give a surface for finite values in
    ``value_range`` (constant data, or ``iso`` outside the range)."""
    lo, hi = value_range
    if lo == hi:
        warnings.warn(f"{source}: constant {kind} (every finite sample is {lo:g}): no isosurface",
                      EmptySurfaceWarning, stacklevel=stacklevel + 1)
    elif not lo <= iso <= hi:
        warnings.warn(f"{source}: iso value {iso:g} is outside the data range [{lo:g}, {hi:g}]: the surface is empty",
                      EmptySurfaceWarning, stacklevel=stacklevel + 1)


def validate_iso(iso, name: str = "iso") -> float:
    """Return ``iso`` as a finite float, or raise ``ValueError`` naming it."""
    try:
        value = float(iso)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {iso!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value}")
    return value


@dataclass(frozen=True, eq=False)
class Volume:
    """A scalar grid with its placement.

    Parameters
    ----------
    values : array_like, shape (nz, ny, nx)
        Samples, indexed ``[z, y, x]``; at least 2 per axis. uint8, int8,
        uint16, int16, float16 and float32 keep their type (and a memory map
        stays one); bool becomes uint8; float64 and 32/64-bit integers float64.
    spacing : float or (sx, sy, sz)
        Distance between neighbouring samples along x, y, z (world units).
    offset : (ox, oy, oz)
        World position of sample ``values[0, 0, 0]``.
    orientation : (3, 3) array_like, optional
        Columns: world directions of the x, y, z sample axes (normalised on
        input; identity by default). Oblique NIfTI and DICOM grids have one.
    source : str
        Where the data came from (file name or ``"values"``), for messages.
    placed : bool
        Whether the placement was recorded by the source (NIfTI affine, DICOM
        positions) rather than defaulted; a scene shape then uses it.

    Volumes compare by identity: shapes and isosurfaces built from one
    Volume object share its device copy.
    """

    values: np.ndarray
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[tuple[float, ...], ...] | None = None
    source: str = "values"
    placed: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", validate_values(self.values, self.source))
        object.__setattr__(self, "spacing", as_triple(self.spacing, "spacing", True))
        object.__setattr__(self, "offset", as_triple(self.offset, "offset", False))
        object.__setattr__(self, "orientation", _orientation(self.orientation))
        object.__setattr__(self, "placed", bool(self.placed))

    @property
    def axis_aligned(self) -> bool:
        """Whether the sample axes are the world axes (no rotation)."""
        return bool(np.array_equal(np.asarray(self.orientation), np.eye(3)))

    @property
    def linear(self) -> np.ndarray:
        """3x3 map from grid steps (i, j, k) to world vectors: ``orientation @ diag(spacing)``."""
        return np.asarray(self.orientation) * np.asarray(self.spacing)[None, :]

    @property
    def grid_to_world(self) -> np.ndarray:
        """4x4 affine from grid coordinates (i, j, k) to world positions."""
        m = np.eye(4)
        m[:3, :3] = self.linear
        m[:3, 3] = self.offset
        return m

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


def as_volume(data, spacing: Sequence[float] | float = (1, 1, 1), offset=(0, 0, 0)) -> Volume:
    """Return ``data`` if it is a :class:`Volume`, else wrap the array in one."""
    if isinstance(data, Volume):
        return data
    return Volume(data, spacing=spacing, offset=offset)
