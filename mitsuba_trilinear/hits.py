"""The numpy contract shared by grid and tetrahedral isosurfaces: rays in, :class:`Hits` out.

:func:`validated_rays` is the one check of user rays (shapes, finiteness,
ranges); every ``intersect`` of the package and the float64 references use it.
:func:`validated_normals` checks the ``normals`` option of both isosurfaces.
:func:`device_rays`, :func:`kernel_rays` and :func:`device_hits` carry rays
and hits between numpy and a kernel with at most one copy each way: the change
of coordinates and the misses' values happen in the kernel.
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
        values); zeros on a miss, and where the gradient vanishes (a ray into a
        cell whose samples all equal the iso value).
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


def validated_rays(origins, directions, tmin, tmax,
                   keep_float32: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) origins and directions and (N,) tmin, tmax as float64, or ``ValueError`` naming the argument.

    ``keep_float32``: origins and directions given as float32 stay so, and the bounds
    are float32 (for kernels, which convert exactly what they are given: saves copies)."""
    o = _rays("origins", origins, keep_float32)
    d = _rays("directions", directions, keep_float32)
    if o.shape != d.shape:
        raise ValueError(f"origins and directions: shapes differ, {o.shape} vs {d.shape}")
    n = o.shape[0]
    bound = np.float32 if keep_float32 else np.float64
    return o, d, _ray_bound("tmin", tmin, n, 0.0, bound), _ray_bound("tmax", tmax, n, np.inf, bound)


def _ray_bound(name: str, value, n: int, default: float, dtype=np.float64) -> np.ndarray:
    a = np.asarray(default if value is None else value, dtype=np.float64)
    if a.ndim == 0:
        if np.isnan(a):
            raise ValueError(f"{name}: contains NaN")
        return np.full(n, a, dtype)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected a number or an array of shape ({n},), got shape {a.shape}")
    if np.any(np.isnan(a)):
        raise ValueError(f"{name}: contains NaN")
    return a.astype(dtype, copy=False)


def _rays(name: str, array, keep_float32: bool = False) -> np.ndarray:
    a = np.asarray(array)
    if not (keep_float32 and a.dtype == np.float32):
        a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1 and a.shape == (3,):
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected an array of shape (N, 3), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return np.ascontiguousarray(a)


def device_rays(o: np.ndarray, d: np.ndarray, tmin: np.ndarray, tmax: np.ndarray) -> tuple:
    """Rays of :func:`validated_rays` as device arrays: origins and directions flat, in
    their type (float32 or float64, for :func:`kernel_rays`), the bounds in float32."""
    import mitsuba as mi

    flat = mi.Float if o.dtype == np.float32 else mi.Float64
    return (flat(o.ravel()), flat(d.ravel()), mi.Float(tmin.astype(np.float32, copy=False)),
            mi.Float(tmax.astype(np.float32, copy=False)))


def kernel_rays(o_flat, d_flat, to_kernel, origin) -> tuple:
    """In a kernel: flat world-space rays (:func:`device_rays`) in kernel space,
    ``x_kernel = to_kernel (x - origin)`` in float64 (float32 rays converted exactly)
    and then rounded to float32
    (``to_kernel``: a ``Matrix3d``, ``origin``: a ``Point3d``)."""
    import drjit as dr
    import mitsuba as mi

    given = (mi.Point3f, mi.Vector3f) if isinstance(o_flat, mi.Float) else (mi.Point3d, mi.Vector3d)
    o = mi.Point3d(dr.unravel(given[0], o_flat))
    d = mi.Vector3d(dr.unravel(given[1], d_flat))
    return mi.Point3f(to_kernel @ (o - origin)), mi.Vector3f(to_kernel @ d)


def device_hits(t, normal, cell, local, valid) -> tuple:
    """In a kernel: the fields of :class:`Hits` for :func:`hits_from_device` (misses get
    ``inf``, zeros and cell -1; non-finite normals become zeros)."""
    import drjit as dr
    import mitsuba as mi

    normal = dr.select(valid & dr.isfinite(normal), normal, 0.0)
    return dr.select(valid, t, dr.inf), normal, dr.select(valid, mi.Int32(cell), -1), dr.select(valid, local, 0.0)


def hits_from_device(t, normal, cell, local) -> Hits:
    """:class:`Hits` from the evaluated arrays of :func:`device_hits`, with a copy only where
    numpy needs another layout (``t`` is a view of the device array on the CPU)."""
    def rows(v):
        return np.stack([c.numpy() for c in v], axis=1)

    return Hits(t=t.numpy(), normal=rows(normal), cell=cell.numpy().astype(np.int64), local=rows(local))
