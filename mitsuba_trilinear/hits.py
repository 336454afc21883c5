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

    ``normal`` and ``local`` are views of one ``(N, PACKET)`` float32 buffer that the
    kernels write a row per ray (columns 0..2 and 3..5): each row's three
    components are adjacent, rows are :data:`PACKET` floats apart;
    ``np.ascontiguousarray`` gives a compact copy.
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
                   for_kernel: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) origins and directions and (N,) tmin, tmax as float64, or ``ValueError`` naming the argument.

    ``for_kernel``: what :func:`device_rays` takes instead. Origins, directions and
    bound arrays given as float32 stay so, scalar bounds stay 0-d float32 arrays
    (one value for every ray: kernels convert exactly what they are given, saving
    copies), and the values of the arrays are not looked at: the kernel reads them
    anyway and reports non-finite origins or directions and NaN bounds
    (:func:`kernel_rays`, :func:`check_ray_faults`), where a pass on the host costs
    up to a quarter of the trace."""
    o = _rays("origins", origins, for_kernel)
    d = _rays("directions", directions, for_kernel)
    if o.shape != d.shape:
        raise ValueError(f"origins and directions: shapes differ, {o.shape} vs {d.shape}")
    n = o.shape[0]
    return o, d, _ray_bound("tmin", tmin, n, 0.0, for_kernel), _ray_bound("tmax", tmax, n, np.inf, for_kernel)


def _ray_bound(name: str, value, n: int, default: float, for_kernel: bool = False) -> np.ndarray:
    a = np.asarray(default if value is None else value)
    if not (for_kernel and a.dtype == np.float32):
        a = np.asarray(a, dtype=np.float64)
    if a.ndim == 0:
        if np.isnan(a):
            raise ValueError(f"{name}: contains NaN")
        return np.asarray(a, np.float32) if for_kernel else np.full(n, a, np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected a number or an array of shape ({n},), got shape {a.shape}")
    if not for_kernel and a.size and np.isnan(a.max()):  # max propagates NaN
        raise ValueError(f"{name}: contains NaN")
    return a


def _rays(name: str, array, for_kernel: bool = False) -> np.ndarray:
    a = np.asarray(array)
    if not (for_kernel and a.dtype == np.float32):
        a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1 and a.shape == (3,):
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected an array of shape (N, 3), got shape {a.shape}")
    if not for_kernel and not _all_finite(a):
        raise ValueError(f"{name}: {NON_FINITE}")
    return np.ascontiguousarray(a)


NON_FINITE = "contains non-finite values"


def _all_finite(a: np.ndarray) -> bool:
    """``np.isfinite(a).all()`` without a boolean temporary: NaN propagates through
    ``min``/``max`` and infinities are their own extremes, so two reductions decide."""
    return a.size == 0 or bool(np.isfinite(a.min()) and np.isfinite(a.max()))


def device_rays(o: np.ndarray, d: np.ndarray, tmin: np.ndarray, tmax: np.ndarray) -> tuple:
    """Rays of ``validated_rays(..., for_kernel=True)`` as device arrays, for
    :func:`kernel_rays`: origins and directions flat, everything in its type
    (float32 or float64); a 0-d bound is one opaque value for every ray (no array
    of copies to write and read)."""
    import drjit as dr
    import mitsuba as mi

    def flat(a):
        kind = mi.Float if a.dtype == np.float32 else mi.Float64
        return dr.opaque(kind, float(a), 1) if a.ndim == 0 else kind(a.ravel())

    return flat(o), flat(d), flat(tmin), flat(tmax)


def ray_faults():
    """A fresh ``faults`` word for :func:`kernel_rays`, made outside the kernel."""
    import drjit as dr
    import mitsuba as mi

    faults = dr.zeros(mi.UInt32, 1)
    dr.make_opaque(faults)
    return faults


def kernel_rays(o_flat, d_flat, tmin, tmax, to_kernel, origin, faults) -> tuple:
    """In a kernel: the world-space rays of :func:`device_rays` in kernel space,
    ``x_kernel = to_kernel (x - origin)`` in float64 (float32 rays converted exactly)
    and then rounded to float32, and their bounds in float32
    (``to_kernel``: a ``Matrix3d``, ``origin``: a ``Point3d``).

    Returns ``(o, d, tmin, tmax, good)``: ``good`` masks the rays whose origin and
    direction are finite and whose bounds are not NaN (trace only those). Each
    argument with a bad value sets its bit in ``faults`` (:func:`ray_faults`; read
    by :func:`check_ray_faults`); only faulty lanes write, so good rays pay nothing."""
    import drjit as dr
    import mitsuba as mi

    given = (mi.Point3f, mi.Vector3f) if isinstance(o_flat, mi.Float) else (mi.Point3d, mi.Vector3d)
    o = mi.Point3d(dr.unravel(given[0], o_flat))
    d = mi.Vector3d(dr.unravel(given[1], d_flat))
    good = mi.Bool(True)
    for bit, ok in enumerate((dr.all(dr.isfinite(o)), dr.all(dr.isfinite(d)), ~dr.isnan(tmin), ~dr.isnan(tmax))):
        # Direct: atomics on the word itself, only from faulty lanes
        dr.scatter_reduce(dr.ReduceOp.Or, faults, mi.UInt32(1 << bit), mi.UInt32(0), ~ok, mode=dr.ReduceMode.Direct)
        good &= ok
    return mi.Point3f(to_kernel @ (o - origin)), mi.Vector3f(to_kernel @ d), mi.Float(tmin), mi.Float(tmax), good


def check_ray_faults(faults) -> None:
    """``ValueError`` naming the argument if ``faults`` (:func:`kernel_rays`, evaluated)
    report bad values."""
    bits = int(faults.numpy()[0])
    for bit, (name, what) in enumerate((("origins", NON_FINITE), ("directions", NON_FINITE),
                                        ("tmin", "contains NaN"), ("tmax", "contains NaN"))):
        if bits & (1 << bit):
            raise ValueError(f"{name}: {what}")


#: Floats per ray in the buffer that kernels write normals and local coordinates into
#: (:func:`hit_buffers`): a power of two, so that drjit writes each ray's row with
#: vector stores (a packet scatter) in one kernel, where three scatters per vector
#: would start three, and numpy reads the rows in place, with no copy to interleave them.
PACKET = 8


def hit_buffers(n: int) -> tuple:
    """Made outside kernels for :func:`device_hits`: the uninitialized row buffer of ``n``
    rays (flat, ``PACKET * n`` float32) and the rays' lane index ``0 .. n - 1`` (in
    memory: a frozen kernel may not size anything by the rays; kept for the last ``n``
    up to :data:`KEPT_LANES`, so that no large call leaves its index behind)."""
    import drjit as dr
    import mitsuba as mi

    lanes = _LANES.get(n)
    if lanes is None:
        lanes = dr.arange(mi.UInt32, n)
        dr.make_opaque(lanes)
        _LANES.clear()
        if n <= KEPT_LANES:
            _LANES[n] = lanes
    # left unevaluated: made opaque, drjit would copy it before the first scatter into it (drjit 1.5)
    return dr.empty(mi.Float, PACKET * n), lanes


_LANES: dict = {}
#: The largest ray count whose lane index :func:`hit_buffers` keeps (4 bytes a ray).
KEPT_LANES = 1 << 22


def device_hits(t, normal, cell, local, valid, rows, lanes) -> tuple:
    """In a kernel: the fields of :class:`Hits` for :func:`hits_from_device` (misses get
    ``inf``, zeros and cell -1; non-finite normals become zeros; cells as int64).
    ``normal`` and ``local`` are written into row ``lanes`` of ``rows`` (:func:`hit_buffers`);
    returns ``(t, cell, rows)``.

    Element-wise only: a frozen replay for another number of rays reuses the recording,
    so nothing here may be sized by the rays (``dr.ravel`` would be)."""
    import drjit as dr
    import mitsuba as mi

    normal = dr.select(valid & dr.isfinite(normal), normal, 0.0)
    local = dr.select(valid, local, 0.0)
    row = [normal.x, normal.y, normal.z, local.x, local.y, local.z] + [mi.Float(0.0)] * (PACKET - 6)
    dr.scatter(rows, mi.ArrayXf(*row), lanes)  # one packet per lane
    return dr.select(valid, t, dr.inf), dr.select(valid, mi.Int64(cell), -1), rows  # (unsigned 32- or 64-bit cells)


def hits_from_device(t, cell, rows) -> Hits:
    """:class:`Hits` from the evaluated arrays of :func:`device_hits`: views of the
    device arrays on the CPU, no copies."""
    packed = rows.numpy().reshape(-1, PACKET)
    return Hits(t=t.numpy(), normal=packed[:, 0:3], cell=cell.numpy(), local=packed[:, 3:6])
