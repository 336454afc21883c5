"""Cutting regions away from an isosurface (grid or tetrahedral): a half-space and/or a box.

Medical users cut the skin open to show what lies below. A cut region hides
the surface inside it (no cap is drawn): rays pass through it and find the
surface beyond. Along a ray, the kept part of ``[tmin, tmax]`` is the range
outside the half-space minus the range inside the box, so at most two
intervals, and the kernel is asked once per interval (:func:`clipped`).

Regions are given in some space related to an isosurface's kernel coordinates
(grid coordinates, or mesh coordinates minus the mesh's origin) by an affine
map ``x = M g + b`` (world space, or a shape's object space) and stored in
kernel space as planes ``dot(n, g) = c``; the ray parameter is the same in
both spaces. Parameters change through opaque arrays, so moving a cut does not
recompile kernels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import drjit as dr
import mitsuba as mi
import numpy as np

from .grid.solvers import fmax, fmin


def _vector(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected 3 finite numbers (x, y, z), got {np.asarray(value).tolist()!r}")
    return arr


@dataclass(frozen=True)
class Clip:
    """Cut regions in kernel coordinates.

    ``plane = (n, c)`` cuts away ``dot(n, g) > c``; ``box = (N, lo, hi)``
    cuts away the points with ``lo < N @ g < hi`` in all three rows.
    """

    plane: tuple[np.ndarray, float] | None = None
    box: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @staticmethod
    def make(
        plane_point: Sequence[float] | None = None,
        plane_normal: Sequence[float] | None = None,
        box_min: Sequence[float] | None = None,
        box_max: Sequence[float] | None = None,
        kernel_to_space: np.ndarray | None = None,
    ) -> "Clip":
        """Cut regions given in a space with ``x = M g + b`` (``kernel_to_space``, 4x4).

        The half-space through ``plane_point`` into which ``plane_normal``
        points, and the box ``[box_min, box_max]``, are cut away.
        """
        m = np.eye(4) if kernel_to_space is None else np.asarray(kernel_to_space, dtype=np.float64)
        linear, offset = m[:3, :3], m[:3, 3]
        plane = box = None
        if (plane_point is None) != (plane_normal is None):
            raise ValueError("clip plane: give both a point and a normal")
        if plane_normal is not None:
            n = _vector(plane_normal, "clip normal")
            if not np.any(n):
                raise ValueError("clip normal: must not be zero")
            p = _vector(plane_point, "clip point")
            # dot(n, M g + b) > dot(n, p)  <=>  dot(M^T n, g) > dot(n, p - b)
            n_grid = linear.T @ n
            scale = np.abs(n_grid).max()
            plane = (n_grid / scale, float(n @ (p - offset)) / scale)
        if (box_min is None) != (box_max is None):
            raise ValueError("clip box: give both a minimum and a maximum corner")
        if box_min is not None:
            lo, hi = _vector(box_min, "clip box minimum"), _vector(box_max, "clip box maximum")
            if np.any(lo >= hi):
                raise ValueError(f"clip box: minimum {lo.tolist()} must be below maximum {hi.tolist()} on every axis")
            # lo_a < (M g + b)_a < hi_a: the rows of M are the slab normals
            box = (linear.copy(), lo - offset, hi - offset)
        return Clip(plane, box)


class ClipData:
    """Device form of a :class:`Clip` (opaque arrays); ``has_plane`` and ``has_box`` shape the kernel."""

    DRJIT_STRUCT = {"plane_n": mi.Vector3f, "plane_c": mi.Float,
                    "box_n0": mi.Vector3f, "box_n1": mi.Vector3f, "box_n2": mi.Vector3f,
                    "box_lo": mi.Vector3f, "box_hi": mi.Vector3f}

    def __init__(self, clip: Clip | None = None) -> None:
        clip = clip or Clip()
        self.has_plane = clip.plane is not None
        self.has_box = clip.box is not None

        def vec(v) -> mi.Vector3f:
            return mi.Vector3f(*(dr.opaque(mi.Float, float(x), 1) for x in v))

        n, c = clip.plane if self.has_plane else (np.zeros(3), 0.0)
        self.plane_n, self.plane_c = vec(n), dr.opaque(mi.Float, float(c), 1)
        rows, lo, hi = clip.box if self.has_box else (np.eye(3), np.zeros(3), np.ones(3))
        self.box_n0, self.box_n1, self.box_n2 = (vec(r) for r in rows)
        self.box_lo, self.box_hi = vec(lo), vec(hi)

    def __hash__(self) -> int:  # frozen-function key: only the structure matters
        return hash((self.has_plane, self.has_box))

    def __eq__(self, other) -> bool:
        return isinstance(other, ClipData) and (self.has_plane, self.has_box) == (other.has_plane, other.has_box)


def cut_regions(plane: tuple | None = None, box: tuple | None = None,
                kernel_to_space: np.ndarray | None = None) -> ClipData:
    """Device cut regions from an isosurface's ``set_clip`` arguments: ``plane = (point,
    normal)`` cuts away the half-space into which ``normal`` points, ``box = (min_corner,
    max_corner)`` the box; ``None`` for none. Coordinates are those of the space that
    ``kernel_to_space`` (4x4, from kernel coordinates) leads to."""
    for name, pair in (("plane", plane), ("box", box)):
        if pair is not None and len(pair) != 2:
            what = "(point, normal)" if name == "plane" else "(min_corner, max_corner)"
            raise ValueError(f"clip {name}: expected a pair {what}, got {len(pair)} items")
    point, normal = (None, None) if plane is None else plane
    lo, hi = (None, None) if box is None else box
    return ClipData(Clip.make(point, normal, lo, hi, kernel_to_space))


def _slab(n: mi.Vector3f, lo, hi, o: mi.Point3f, d: mi.Vector3f):
    """Ray range with ``lo < dot(n, o + t d) < hi`` as ``(t_enter, t_exit)`` (empty: enter >= exit)."""
    s0, ds = dr.dot(n, o), dr.dot(n, d)
    inv = dr.rcp(ds)
    ta, tb = (lo - s0) * inv, (hi - s0) * inv
    parallel = ds == 0
    inside = (s0 > lo) & (s0 < hi)
    t_enter = dr.select(parallel, dr.select(inside, -dr.inf, dr.inf), fmin(ta, tb))
    t_exit = dr.select(parallel, dr.select(inside, dr.inf, -dr.inf), fmax(ta, tb))
    return t_enter, t_exit


def kept_intervals(clip: ClipData, o: mi.Point3f, d: mi.Vector3f, tmin: mi.Float, tmax: mi.Float):
    """The parts of ``[tmin, tmax]`` outside the cut regions: ``(a0, b0, a1, b1)``.

    The second interval is empty (``a1 > b1``) unless a box splits the range.
    """
    a, b = mi.Float(tmin), mi.Float(tmax)
    if clip.has_plane:
        s0, ds = dr.dot(clip.plane_n, o), dr.dot(clip.plane_n, d)
        t_plane = (clip.plane_c - s0) / ds
        a = dr.select(ds < 0, fmax(a, t_plane), a)
        b = dr.select(ds > 0, fmin(b, t_plane), b)
        b = dr.select((ds == 0) & (s0 > clip.plane_c), -dr.inf, b)  # parallel, on the cut side
    if not clip.has_box:
        return a, b, mi.Float(dr.inf), mi.Float(-dr.inf)
    t_in, t_out = mi.Float(-dr.inf), mi.Float(dr.inf)
    for n, lo, hi in ((clip.box_n0, clip.box_lo.x, clip.box_hi.x), (clip.box_n1, clip.box_lo.y, clip.box_hi.y),
                      (clip.box_n2, clip.box_lo.z, clip.box_hi.z)):
        enter, exit_ = _slab(n, lo, hi, o, d)
        t_in, t_out = fmax(t_in, enter), fmin(t_out, exit_)
    crosses = t_in < t_out
    a1 = dr.select(crosses, fmax(a, t_out), dr.inf)
    b1 = dr.select(crosses, b, -dr.inf)
    b0 = dr.select(crosses, fmin(b, t_in), b)
    return a, b0, a1, b1


def clipped(query: Callable, clip: ClipData, o: mi.Point3f, d: mi.Vector3f, tmin: mi.Float, tmax: mi.Float,
            active: mi.Bool):
    """``query(tmin, tmax, active)`` (a kernel call on the ray ``o + t d``, returning a hit
    with ``is_valid()``) on the parts of ``[tmin, tmax]`` outside the cut regions: one
    call, or two where a box splits the range and the first part holds no hit."""
    if not (clip.has_plane or clip.has_box):
        return query(tmin, tmax, active)
    a0, b0, a1, b1 = kept_intervals(clip, o, d, tmin, tmax)
    hit = query(a0, b0, active & (a0 <= b0))
    if clip.has_box:
        beyond = active & ~hit.is_valid() & (a1 <= b1)
        hit = dr.select(beyond, query(a1, b1, beyond), hit)
    return hit
