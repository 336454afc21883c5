"""Public Python API: an isosurface of a volume, intersected with numpy rays.

:class:`Isosurface` owns the device-side grid and runs the same drjit kernel
(:mod:`mitsuba_trilinear.grid.kernel`) that the renderer uses; the numpy methods
are a thin wrapper that converts arrays and world coordinates.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Iterator, Sequence

import drjit as dr
import mitsuba as mi
import numpy as np

from . import accel, kernel, solvers
from .distances import row_stride
from .. import clipping
from ..checks import as_int
from ..hits import (Hits, check_ray_faults, device_hits, device_rays, hit_buffers, hits_from_device, kernel_rays,
                    ray_faults, validated_normals, validated_rays)
from . import samples as _samples
from .samples import shared_samples
from ..volume import Volume, as_volume, validate_iso, warn_if_empty
from ..frozen import frozen_kernel, package_call

#: Macrocell (brick) side in cells for empty-space skipping.
DEFAULT_MACROCELL = accel.DEFAULT_BRICK

#: Intersection methods selectable with ``method=`` and their default options.
METHODS = {name: dict(defaults) for name, (_, defaults) in solvers.METHODS.items()}


class Isosurface:
    """The iso-value surface of the trilinear interpolant of a volume.

    Parameters
    ----------
    values : array_like (nz, ny, nx) or Volume
        Samples indexed ``[z, y, x]``. A :class:`Volume` brings its own
        spacing and offset.
    iso : float
        Iso value; the surface is where the interpolant crosses it.
    spacing : float or (sx, sy, sz)
        Sample spacing along x, y, z in world units.
    offset : (ox, oy, oz)
        World position of sample ``[0, 0, 0]``.
    method : str
        Per-cell root finder (see :mod:`mitsuba_trilinear.grid.solvers`):
        ``"interval"`` (ours, default; options ``depth`` = maximum bisection
        depth per cell segment, default 14, and ``tol`` = stop below this
        sub-segment length in cells, default 0), ``"marmitt"`` and
        ``"neubauer"`` (option ``iterations`` of linear interpolation, default
        3), ``"analytic"`` (closed-form cubic roots), ``"march"`` (options
        ``step`` in cells, default 0.5, and ``refine`` bisection iterations,
        default 10). Only ``interval`` guarantees the first crossing.
    normals : {"analytic", "smooth"}, optional
        Gradient of the interpolant itself, or trilinear interpolation of
        per-sample central differences.
    macrocell : int, optional
        Side of the bricks of cells (default 4). Each brick's value range is
        kept; for an iso value, a ray crosses a cube of empty bricks in one
        step and tests cells only inside bricks that bracket the iso value.
    iso_range : (lo, hi), "iso" or "all", optional
        Which bricks' samples are stored on the device: those whose value
        range meets the iso value or ``[lo, hi]`` (later ``set_iso`` calls
        within it read nothing again), only those the iso value needs
        (``"iso"``), or every brick with a finite sample (``"all"``). Default: ``"all"`` for volumes of at most 2^24 samples,
        else only the bricks the iso value needs; an iso value outside what
        is stored reads the samples again (from the host array or memory
        map), which takes about as long as building the isosurface.

    The drjit-level methods work in kernel space: grid coordinates, sample
    ``[k, j, i]`` at ``(i, j, k)``.

    Threads may share an isosurface: :meth:`set_iso`, :meth:`set_clip` and the
    refresh after another isosurface of the volume stored other bricks each
    replace the kernel's data as a whole, and each :meth:`intersect` /
    :meth:`intersect_kernel` sees the data of one iso value and one cut (the
    one set before it or after it, never parts of both).
    """

    def __init__(
        self,
        values,
        iso: float,
        spacing: Sequence[float] | float = (1, 1, 1),
        offset: Sequence[float] = (0, 0, 0),
        method: str = "interval",
        **options,
    ) -> None:
        if isinstance(values, Volume) and (
            np.any(np.asarray(spacing) != 1) or np.any(np.asarray(offset) != 0)
        ):
            raise ValueError("spacing/offset: a Volume carries its own; do not pass them as well")
        self.volume = as_volume(values, spacing, offset)
        normals = validated_normals(options.pop("normals", "analytic"))
        brick = as_int(options.pop("macrocell", DEFAULT_MACROCELL), "macrocell", minimum=1)
        _check_kernel_scale(self.volume, brick)
        iso_range = _iso_range(options.pop("iso_range", None))
        self.method = method
        self.normals = normals
        self.solver = solvers.make_solver(method, **options)
        self.options = {**self.solver.options, "normals": normals, "macrocell": brick, "iso_range": iso_range}
        self._iso = validate_iso(iso)
        with package_call():  # device data from here on (see frozen.package_call)
            shared = self._shared = shared_samples(self.volume)
            self._finite_range = shared.finite_range
            if iso_range is None:
                iso_range = _samples.ALL if self.volume.values.size <= _samples.ALL_BRICKS_SAMPLES else "iso"
            self._iso_range = iso_range
            self.grid = kernel.GridData(res=self.volume.resolution, values=mi.Float(0.0),
                                        iso=dr.opaque(mi.Float, self._kernel_iso(self._iso), 1), brick=brick,
                                        bricks=mi.UInt32(0), bits=mi.UInt32(0), dtype=str(shared.dtype))
            self._brick_min, self._brick_max = shared.kernel_ranges(brick)
            self._pool = None
            self._near_field = False  # see keep_field_near_surface
            self._table = None  # (pool, occupied bricks, crop region) of the brick words in use
            self._transform = None  # (volume geometry, device arrays) of _world_transform
            self.clip = clipping.ClipData()
            # Held while the kernel's data are replaced or read (see the class docstring).
            self._lock = threading.Lock()
            self._stale = False  # another isosurface of the volume stored other bricks meanwhile
            self._warn_if_empty()
            with self._changing():
                self._update_acceleration()

    # -- iso value ---------------------------------------------------------
    @property
    def iso(self) -> float:
        return self._iso

    def set_iso(self, iso: float) -> None:
        """Change the iso value; only the per-iso acceleration words are recomputed."""
        iso = validate_iso(iso)
        with package_call(), self._changing():  # no decorator: the warning names the caller's line
            self._iso = iso
            self._update_acceleration()
        self._warn_if_empty()

    def _warn_if_empty(self) -> None:
        warn_if_empty(self.volume.source, self._finite_range, self._iso, stacklevel=3)

    def _kernel_iso(self, iso: float) -> float:
        """The iso value in the kernel's units (see :meth:`SharedSamples.kernel_value`)."""
        return float(self._shared.kernel_value(iso))

    def _needed(self):
        """The values whose bricks must be stored (kernel units), or ``"all"``."""
        k = self._kernel_iso(self._iso)
        if self._iso_range == _samples.ALL:
            return _samples.ALL
        if self._iso_range == "iso":
            return (k, k)
        lo, hi = (self._kernel_iso(v) for v in self._iso_range)
        return (min(lo, k), max(hi, k))

    @contextlib.contextmanager
    def _changing(self) -> Iterator[None]:
        """Hold :attr:`_lock`; before letting go, and after, take up stored bricks that
        another isosurface of the volume made meanwhile (:meth:`_pool_changed`)."""
        with self._lock:
            yield
            while self._stale:
                self._update_acceleration()
        self._refresh_if_stale()

    def _update_acceleration(self) -> None:
        """Stored bricks (if the iso value needs others), brick words and occupied-brick
        cell bits for the current iso value (with :attr:`_lock` held)."""
        self._stale = False
        # Near the surface: the bricks within NEAR_FIELD_CELLS of those needed (unless all are stored).
        halo = -(-self.NEAR_FIELD_CELLS // self.grid.brick) if self._near_field and self._iso_range != _samples.ALL else 0
        pool = self._pool = self._shared.pool(self.grid.brick, self._needed(), user=self, halo=halo)
        iso = dr.opaque(mi.Float, self._kernel_iso(self._iso), 1)
        occupied = accel.brick_occupancy(self._brick_min, self._brick_max, self._kernel_iso(self._iso))
        flat = np.flatnonzero(occupied.ravel()).astype(np.uint32)
        last = self._table
        # The same bricks bracket the new value (common for nearby values in sparse scans):
        # the empty bricks' words stand, only the occupied ones' are made again.
        same = last is not None and last[0] is pool and np.array_equal(last[1], flat)
        cells = accel.CellBits(pool.ranges, pool.scales, self.grid.brick, pool.count, iso)
        bricks, flat, crop_lo, crop_shape = accel.brick_table(
            occupied, self.grid.brick, pool.slot_of, flat, cells,
            words=self.grid.bricks if same else None, region=last[2] if same else None)
        self._table = (pool, flat, (crop_lo, crop_shape))
        self.occupied_bricks = int(flat.size)
        self.grid.bits = cells.bits
        self.grid.iso = iso
        self.grid.values = pool.samples
        if self.normals == "smooth":
            self.grid.gradients = self._shared.gradient_records(pool, self.grid.brick)
        self.grid.bricks = bricks
        if self.solver.uses_field or self._near_field:
            self.grid.slots = mi.UInt32(pool.slot_of.astype(np.uint32))  # -1 -> kernel.NOT_STORED
        self.grid.set_crop(crop_lo[::-1], crop_shape[::-1])

    @package_call()
    def _pool_changed(self) -> None:
        """Another isosurface of the volume made the stored bricks change: use the new ones.

        Called from whichever thread stored them, which may hold another isosurface's
        lock: waiting for this one's could deadlock, so a busy isosurface is left to the
        thread that holds it (:meth:`_refresh_if_stale`); the bricks it uses until then
        stay valid."""
        self._stale = True
        self._refresh_if_stale()

    def _refresh_if_stale(self) -> None:
        """Take up new stored bricks, unless another thread holds :attr:`_lock`: that one
        does it when it lets go (it checks after releasing, so none is missed)."""
        while self._stale and self._lock.acquire(blocking=False):
            try:
                while self._stale:
                    self._update_acceleration()
            finally:
                self._lock.release()

    #: How far from the surface (cells) :meth:`keep_field_near_surface` keeps the field.
    NEAR_FIELD_CELLS = 2

    @package_call()
    def keep_field_near_surface(self) -> None:
        """Keep the field readable within :data:`NEAR_FIELD_CELLS` cells of the surface
        (:func:`kernel.cell_field`), for this and every later iso value: the bricks around
        those that the iso value needs are stored too (unless every brick is), and each
        brick's record slot is kept. For searches next to the surface, such as the
        silhouette points of ``iso_prb_projective``, without a float32 copy of every sample."""
        if self._near_field:
            return
        with self._changing():
            self._near_field = True
            self._update_acceleration()

    @property
    def stored_bricks(self) -> int:
        """Bricks whose samples are on the device (see ``iso_range``)."""
        return self._pool.count

    @property
    def sample_bytes(self) -> int:
        """Device bytes of the stored bricks' samples (their own type, with aprons)."""
        return self._pool.nbytes

    # -- cut regions -------------------------------------------------------
    @package_call()
    def set_clip(self, plane: tuple | None = None, box: tuple | None = None,
                 kernel_to_space: np.ndarray | None = None) -> None:
        """Cut regions away from the surface (rays see what lies beyond); ``None`` for none.

        ``plane = (point, normal)`` cuts away the half-space into which
        ``normal`` points; ``box = (min_corner, max_corner)`` cuts away the
        box. Coordinates are world coordinates of the volume, or of the space
        that ``kernel_to_space`` (4x4, from grid coordinates) leads to.
        """
        m = self.volume.grid_to_world if kernel_to_space is None else kernel_to_space
        clip = clipping.cut_regions(plane, box, m)
        with self._changing():
            self.clip = clip

    @property
    @package_call()
    def memory_bytes(self) -> int:
        """Bytes held beyond the stored samples (:attr:`sample_bytes`): brick ranges, brick
        words, cell bits and cell ranges of the stored bricks, the bricks' record slots (for
        solvers that need them), and the stored bricks' sample gradients if smooth normals."""
        extra = self._brick_min.nbytes + self._brick_max.nbytes + self._pool.range_bytes
        extra += 4 * dr.width(self.grid.bricks) + 4 * dr.width(self.grid.bits)
        if self.grid.slots is not None:
            extra += 4 * dr.width(self.grid.slots)
        if self.grid.gradients is not None:
            extra += 4 * dr.width(self.grid.gradients)
        return extra

    # -- drjit level (shared with the renderer) ----------------------------
    @package_call()
    def intersect_kernel(self, o: mi.Point3f, d: mi.Vector3f, tmin, tmax, active=True,
                         any_hit: bool = False, frozen: bool = False) -> kernel.GridHit:
        """Kernel call on rays in kernel space, here grid coordinates (see
        :func:`kernel.intersect_grid`); ``t`` is the same as in world coordinates.

        ``any_hit=True`` answers occlusion queries: a hit is valid where the ray
        crosses the surface in range, but its ``t`` need not be the first
        crossing. ``frozen=True`` evaluates the hits at once by replaying the kernel that
        the first such call recorded (``dr.freeze``), without tracing Python
        again: for standalone launches, not inside a traced computation such as
        a render.
        """
        args = (mi.Point3f(o), mi.Vector3f(d), mi.Float(tmin), mi.Float(tmax), mi.Bool(active))
        with self._changing():  # traced (or replayed) on the data of one iso value and cut
            clip = self.clip
            if frozen:
                return _frozen_hits(self.grid, clip, (clip.has_plane, clip.has_box), *args, self.solver, any_hit)
            return _clipped_hits(self.grid, clip, *args, self.solver, any_hit)

    @package_call()
    def gradient_kernel(self, o: mi.Point3f, d: mi.Vector3f, hit: kernel.GridHit, active=True) -> mi.Vector3f:
        """Field gradient at ``hit`` in kernel space (grid units), per the ``normals`` option.

        ``o``, ``d``: the kernel-space ray of ``hit`` (unused here: a grid hit carries
        its cell and local coordinates; the same signature as
        :meth:`TetIsosurface.gradient_kernel <mitsuba_trilinear.tet.isosurface.TetIsosurface.gradient_kernel>`).
        """
        with self._changing():
            return _grid_gradient(self.grid, hit, mi.Bool(active), self.normals)

    @package_call()
    def field_kernel(self, cell: mi.Vector3i, local: mi.Vector3f, active=True) -> tuple[mi.Float, mi.Vector3f]:
        """Field minus iso value and its gradient (grid units) in ``cell`` at cell-local
        ``local``, from the stored samples (:func:`kernel.cell_field`): readable in the cells
        of hits, and within :data:`NEAR_FIELD_CELLS` of the surface after
        :meth:`keep_field_near_surface`; NaN where the samples are not stored."""
        with self._changing():
            return kernel.cell_field(self.grid, cell, local, mi.Bool(active))

    # -- numpy level -------------------------------------------------------
    @package_call()
    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf) -> Hits:
        """First crossings of world-space rays ``origins + t * directions``.

        ``origins``/``directions`` are (N, 3) arrays; ``tmin``/``tmax`` numbers
        or (N,) arrays. Computation is in float32.
        """
        o, d, lo, hi = validated_rays(origins, directions, tmin, tmax, for_kernel=True)
        if o.shape[0] == 0:
            return Hits.empty()

        rays = device_rays(o, d, lo, hi)
        faults = ray_faults()
        rows, lanes = hit_buffers(o.shape[0])
        with self._changing():  # one iso value and cut for the whole call (see the class docstring)
            clip = self.clip
            out = _frozen_world_hits(self.grid, clip, (clip.has_plane, clip.has_box), *rays, *self._world_transform(),
                                     faults, rows, lanes, self.solver, self.normals)
        dr.eval(out)
        check_ray_faults(faults)
        return hits_from_device(*out)

    def _world_transform(self) -> tuple:
        """World -> grid ``x_grid = L^-1 (x - offset)`` (float64) and the normals' ``L^-T``
        (gradients are covectors) as device arrays, made once per volume geometry: as
        literals, each call would copy their 21 values to the device one by one."""
        linear, offset = self.volume.linear, np.asarray(self.volume.offset, dtype=np.float64)
        key = (linear.tobytes(), offset.tobytes())
        if self._transform is None or self._transform[0] != key:
            inv_linear = np.linalg.inv(linear)
            arrays = (mi.Matrix3d(inv_linear), mi.Point3d(*(float(v) for v in offset)),
                      mi.Matrix3f(inv_linear.T.astype(np.float32)))
            dr.make_opaque(*arrays)
            self._transform = (key, arrays)
        return self._transform[1]


def _iso_range(value):
    """The ``iso_range`` option: None, ``"iso"``, ``"all"``, or a finite ``(lo, hi)`` with ``lo <= hi``."""
    if value is None or (isinstance(value, str) and value in ("iso", _samples.ALL)):
        return value
    if isinstance(value, str):
        raise ValueError(f"iso_range: expected (lo, hi), 'iso' or 'all', got {value!r}")
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"iso_range: expected (lo, hi), 'iso' or 'all', got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"iso_range: expected finite lo <= hi, got ({lo}, {hi})")
    return (lo, hi)


def _grid_gradient(grid, hit, active, normals: str) -> mi.Vector3f:
    if normals == "smooth":
        return kernel.smooth_gradient(grid, hit, active)
    return kernel.analytic_gradient(grid, hit, active)


# Standalone launches replay recorded kernels instead of tracing Python again.
# Module-level functions: a frozen function owned by each Isosurface would form
# a reference cycle, and the cycle collector could then destroy one while
# another records. Recordings are keyed by the arguments' layout and by the
# solver (equal solvers compare equal); ``limit`` bounds how many are kept. Not
# by the number of rays: a call with another number replays the same recording
# (drjit 1.5), so nothing in these kernels may be sized by the rays (no
# ``dr.ravel``, ``dr.arange(n)``, ``dr.full(..., n)``: the size recorded would be
# replayed). Re-recording is not warned about (frozen.NEVER_WARN).


def _clipped_hits(grid, clip, o, d, tmin, tmax, active, solver, any_hit):
    """The kernel on the parts of ``[tmin, tmax]`` outside the cut regions (one or two calls)."""
    return clipping.clipped(lambda lo, hi, on: kernel.intersect_grid(grid, o, d, lo, hi, on, solver, any_hit),
                            clip, o, d, tmin, tmax, active)


# ``cuts`` (which cut regions exist) is passed apart from ``clip`` so that it keys the recordings.
@frozen_kernel(limit=16)
def _frozen_hits(grid, clip, cuts, o, d, tmin, tmax, active, solver, any_hit):
    return _clipped_hits(grid, clip, o, d, tmin, tmax, active, solver, any_hit)


@frozen_kernel(limit=16)
def _frozen_world_hits(grid, clip, cuts, o, d, tmin, tmax, to_grid, offset, normal_matrix, faults, rows, lanes, solver,
                       normals):
    o, d, tmin, tmax, good = kernel_rays(o, d, tmin, tmax, to_grid, offset, faults)
    hit = _clipped_hits(grid, clip, o, d, tmin, tmax, good, solver, False)
    valid = hit.is_valid()
    # World gradient: f_world(x) = f_grid(L^-1 (x - offset)), so grad_world = L^-T grad_grid.
    # A branch, not a masked expression: packets of missing rays skip the corner gathers.
    def gradient(grid, hit, valid):
        return mi.Vector3f(normal_matrix @ _grid_gradient(grid, hit, valid, normals))

    grad_world = dr.if_stmt((grid, hit, valid), valid, gradient, lambda grid, hit, valid: mi.Vector3f(0.0))
    return device_hits(hit.t, -dr.normalize(grad_world), hit.cell, hit.local, valid, rows, lanes)


#: The cell sizes (world units) the kernel takes: it walks in float32 grid coordinates, where
#: ray directions of unit length become 1/size, which must stay far from float32 underflow
#: (1e-38, flushed to zero) and overflow.
KERNEL_CELL_SIZES = (1e-12, 1e12)


#: Samples per axis the kernel takes: it finds a point's cell from float32 grid coordinates,
#: exact integers up to 2^24.
MAX_AXIS_SAMPLES = 2**24
#: Brick words the kernel indexes (32-bit signed arithmetic over the rows of bricks).
MAX_BRICK_WORDS = 2**31 - 1


def _check_kernel_scale(volume: Volume, brick: int) -> None:
    nx, ny, nz = volume.resolution
    if max(volume.resolution) > MAX_AXIS_SAMPLES:
        raise ValueError(f"{volume.source}: {nx}x{ny}x{nz} samples; expected at most {MAX_AXIS_SAMPLES} per axis "
                         "(the kernel locates cells in float32 grid coordinates): crop or downsample the volume")
    nbx, nby, nbz = accel.brick_shape(volume.resolution, brick)
    words = row_stride(nbx) * nby * nbz
    if words > MAX_BRICK_WORDS:
        raise ValueError(f"{volume.source}: {nx}x{ny}x{nz} samples make {words} brick words with macrocell {brick}; "
                         f"expected at most {MAX_BRICK_WORDS}: use larger macrocells, or crop or downsample the volume")
    sizes = np.linalg.svd(volume.linear, compute_uv=False)
    lo, hi = KERNEL_CELL_SIZES
    if sizes.min() < lo or sizes.max() > hi:
        raise ValueError(f"{volume.source}: spacing: expected cell sizes within [{lo:g}, {hi:g}] world units "
                         f"(the kernel works in float32 grid coordinates), got {tuple(volume.spacing)}")


def intersect_rays(
    values,
    iso: float,
    origins,
    directions,
    spacing: Sequence[float] | float = (1, 1, 1),
    offset: Sequence[float] = (0, 0, 0),
    method: str = "interval",
    tmin=0.0,
    tmax=np.inf,
    **options,
) -> Hits:
    """One-shot :meth:`Isosurface.intersect` (builds the isosurface, traces, returns hits)."""
    return Isosurface(values, iso, spacing, offset, method, **options).intersect(
        origins, directions, tmin=tmin, tmax=tmax
    )
