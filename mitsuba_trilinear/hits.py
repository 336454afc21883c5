"""The numpy contract shared by grid and tetrahedral isosurfaces: rays in, :class:`Hits` out.

:func:`validated_rays` is the one check of user rays (shapes, finiteness,
ranges); every ``intersect`` of the package and the float64 references use it.
:func:`validated_normals` checks the ``normals`` option of both isosurfaces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The ``normals`` option of every isosurface: the gradient of the interpolant, or
#: interpolated per-vertex gradients.
NORMALS = ("analytic", "smooth")


def validated_normals(normals) -> str:
    """The ``normals`` option, or ``ValueError`` naming it."""
    if normals not in NORMALS:
        raise ValueError(f"normals: expected one of {', '.join(NORMALS)}, got {normals!r}")
    return normals


@dataclass
class Hits:
    """Result of ``intersect`` of an :class:`Isosurface` or a :class:`TetIsosurface` for N rays.

    Attributes
    ----------
    t : (N,) float32
        Ray parameter of the first crossing (units of the given direction),
        ``np.inf`` on a miss.
    normal : (N, 3) float32
        Unit world-space normal ``-grad f / |grad f|`` (pointing toward lower
        values); zeros on a miss.
    cell : (N,) int64
        Grids: flat index ``(k*(ny-1) + j)*(nx-1) + i`` of the hit cell;
        tetrahedral meshes: the hit tetrahedron. -1 on a miss.
    local : (N, 3) float32
        Grids: hit coordinates inside the cell, in [0, 1]^3; tetrahedral
        meshes: barycentric coordinates 1..3 in the tetrahedron. Zeros on a miss.
    """

    t: np.ndarray
    normal: np.ndarray
    cell: np.ndarray
    local: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool: which rays hit."""
        return np.isfinite(self.t)

    @staticmethod
    def empty() -> "Hits":
        """The result for no rays."""
        z = np.zeros((0, 3), np.float32)
        return Hits(np.zeros(0, np.float32), z, np.zeros(0, np.int64), z.copy())


def _rays(name: str, array) -> np.ndarray:
    a = np.asarray(array, dtype=np.float64)
    if a.ndim == 1 and a.shape == (3,):
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected an array of shape (N, 3), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def validated_rays(origins, directions, tmin, tmax) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) origins and directions and (N,) tmin, tmax as float64, or ``ValueError`` naming the argument."""
    o = _rays("origins", origins)
    d = _rays("directions", directions)
    if o.shape != d.shape:
        raise ValueError(f"origins and directions: shapes differ, {o.shape} vs {d.shape}")
    n = o.shape[0]
    return o, d, _ray_bound("tmin", tmin, n, 0.0), _ray_bound("tmax", tmax, n, np.inf)


def _ray_bound(name: str, value, n: int, default: float) -> np.ndarray:
    a = np.asarray(default if value is None else value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name}: expected a number or an array of shape ({n},), got shape {a.shape}")
    if np.any(np.isnan(a)):
        raise ValueError(f"{name}: contains NaN")
    return a
