"""Mitsuba adapter: the ``trilinear`` shape plugin.

A stand-in mesh at the grid box corners (see :mod:`.base`); the isosurface is
intersected by :mod:`mitsuba_trilinear.grid.kernel` through the methods below,
which the package's integrators call. All isosurface logic stays in
:class:`~mitsuba_trilinear.grid.isosurface.Isosurface`.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..grid import kernel
from ..grid.isosurface import METHODS, Isosurface
from ..grid.samples import ALL_BRICKS_SAMPLES
from ..io.series import VolumeSeries, frame_index
from ..volume import Volume
from .base import IsosurfaceShape, SilhouettePoint, clip_props, held_plane, refuse_emitter, surface_props, transform_matrix
from .placement import opaque_affine
from .sources import grid_to_object_matrix, placement_from_props, source_from_props

#: What :meth:`TrilinearShape.intersect_preliminary` returns.
PreliminaryHit = kernel.GridHit  # (kernel.WideGridHit for grids of more than kernel.MAX_CELLS cells)

#: Golden-section steps of the search for a silhouette point (the bracket shrinks 0.618x a step).
_GOLDEN_STEPS = 40
#: How close (cells) to a plane a silhouette point is held on it.
_PLANE_TOL = 1e-3
#: Volumes of more samples do not offer the scene parameter ``data`` (a float32 copy of
#: every sample, on the host and on the device: 8 GiB for a 1024^3 scan).
DATA_PARAM_SAMPLES = ALL_BRICKS_SAMPLES


def _iso_range_prop(value):
    """The ``iso_range`` property: ``"iso"``, ``"all"`` or two numbers ``"lo, hi"`` (checked by
    :class:`Isosurface`, whose message names what was given)."""
    text = str(value).strip()
    if text in ("iso", "all"):
        return text
    parts = text.replace(",", " ").split()
    try:
        return tuple(float(v) for v in parts)
    except ValueError:
        return text


def _param_error(shape_id: str, message: str) -> ValueError:
    return ValueError(f"trilinear shape {shape_id!r}: {message}")


class TrilinearShape(IsosurfaceShape):
    """Trilinear isosurface (``trilinear``)
    -------------------------------------

    The surface where the trilinear interpolant of a scalar grid crosses an
    iso value, ray traced directly (no triangles). Render it with the
    package's integrators (``iso_path``, ``iso_direct``, ``iso_aov``).

    .. list-table::
       :widths: 20 80

       * - filename
         - |string| Volume file (``.npy``, ``.npz``, ``.raw``, ``.vol``,
           ``.nii``, ``.nii.gz``, ``.dcm``) or DICOM series folder, resolved
           like other scene files. Give this or ``data``. A time series: a
           4-D NIfTI file (without ``volume``), or a glob pattern (``*``,
           ``?``, ``[``) matching same-shaped files, in natural order
           (``t_2`` before ``t_10``); see ``frame``.
       * - spacing, offset
         - |vector| or |float|, |point| With ``filename`` for files that
           record no placement (``.npy``, ``.npz``, raw): sample spacing and
           the position of sample ``[0, 0, 0]``; given, they make
           ``placement`` default to ``volume``.
       * - key, volume, dims, dtype, byte_order, header_bytes
         - |string|, |int| Loader options with ``filename``: the ``.npz``
           array, one volume of a 4-D NIfTI file (no series then), and for
           raw files ``dims`` ("nx, ny, nz"), ``dtype``, ``byte_order``,
           ``header_bytes``.
       * - data
         - |tensor| Python only: array ``[z, y, x]`` (or ``[z, y, x, 1]``),
           a :class:`~mitsuba_trilinear.volume.Volume`, or a
           :class:`~mitsuba_trilinear.io.series.VolumeSeries`.
       * - frame
         - |int| With a series: the frame shown (default 0; ``0 <= frame <
           frames``). Frames are read when first shown.
       * - dataset
         - |string| A real scan that an installable package ships, by name
           (see :mod:`mitsuba_trilinear.data.scans`), instead of a file.
       * - iso
         - |float| Iso value (required).
       * - placement
         - |string| Object space of the grid: ``unit`` (the grid box is
           ``[0, 1]^3``, like ``gridvolume`` / ``sdfgrid``; bounding boxes
           stored in ``.vol`` files are ignored) or ``volume`` (the volume's
           own coordinates: the NIfTI affine or DICOM patient coordinates in
           millimetres, spacing and orientation included). Default:
           ``volume`` for files and data sets that record a placement (NIfTI,
           DICOM), files given ``spacing`` or ``offset``, and Volume
           objects; ``unit`` otherwise.
       * - to_world
         - |transform| Places the object space in the scene.
       * - clip_point, clip_normal
         - |point|, |vector| Cut away the half-space through ``clip_point``
           into which ``clip_normal`` points (object space). The surface
           there is hidden, not capped: rays see what lies beyond.
       * - clip_min, clip_max
         - |point| Cut away the box between these corners (object space).
       * - normals
         - |string| ``analytic`` (gradient of the interpolant, default) or
           ``smooth`` (interpolated central differences).
       * - inside
         - |string| Which side faces away from the normal: ``above`` (values
           above ``iso`` are inside, e.g. CT densities; default) or
           ``below`` (e.g. signed distances).
       * - method
         - |string| Per-cell root finder: ``interval`` (default), ``marmitt``,
           ``neubauer``, ``analytic`` or ``march`` (see
           :mod:`mitsuba_trilinear.grid.solvers`; only ``interval`` guarantees the
           first crossing).
       * - depth, tol
         - |int|, |float| ``interval``: maximum bisection depth per cell
           (default 14), optional stopping length in cells (default 0).
       * - iterations
         - |int| ``marmitt`` / ``neubauer``: linear-interpolation steps (3).
       * - step, refine
         - |float|, |int| ``march``: step in cells (0.5), bisection steps (10).
       * - macrocell
         - |int| Brick side in cells for empty-space skipping (4).
       * - iso_range
         - |string| Which bricks' samples the device stores: ``"lo, hi"``
           (those later ``iso`` values in that range need, so changing it
           there reads no samples again), ``iso`` (only those the iso value
           needs) or ``all``. Default: ``all`` up to 2^24 samples, else
           ``iso`` (see :class:`Isosurface`).
       * - (nested bsdf)
         - |bsdf| Material of the surface.

    Several shapes of one file (same options) or of one Volume object share
    one copy of the samples; each has its own iso value, BSDF, normals and
    cuts.

    Python: ``shape.iso``, ``shape.set_iso(value)`` (the next render uses
    it; no scene reload), ``shape.frame_count``, ``shape.frame`` and
    ``shape.set_frame(k)`` (a series' frame, shown by the next render with
    the kernels compiled already), ``shape.set_clip(plane=(point, normal),
    box=(lo, hi))`` (object space; ``None`` removes), ``shape.to_world``
    (4x4), ``shape.isosurface`` (the :class:`Isosurface`).

    Scene parameters (``params = mi.traverse(scene)``, keys ``<id>.<name>``;
    ``params.update()`` applies them; new values recompile no kernel, except
    that adding or removing a cut changes the kernel):

    .. list-table::
       :widths: 20 80

       * - iso
         - ``mi.Float`` of one value; applied as ``set_iso``.
       * - data
         - ``mi.TensorXf`` ``[nz, ny, nx]``: the samples, float32 (a copy,
           made on the first traversal; those of the frame shown). A tensor
           of the same shape replaces them for this shape only and rebuilds
           its acceleration data (until another frame is shown). Offered for
           volumes of at most 2^24 samples: a larger scan is not copied
           whole (give the shape a new volume instead).
       * - frame
         - ``mi.Int32`` of one value, not differentiable: the frame of a
           series shown, applied as ``set_frame`` (0 for one volume). Given
           with ``data`` in one update, ``data`` replaces that frame's samples.
       * - to_world
         - |transform| Moves the surface and its bounding box.
       * - clip_point, clip_normal, clip_min, clip_max
         - ``mi.Point3f`` / ``mi.Vector3f`` The cuts, object space. No cut:
           all three components NaN, for both of a pair (point and normal,
           or both corners); NaN removes a cut, finite values set one.
       * - bsdf.*
         - The nested BSDF's own parameters.

    The stand-in mesh's buffers are not offered. A bad value (another shape
    of ``data``, a non-finite ``iso``, a non-invertible ``to_world``, a zero
    clip normal ...) raises a one-line ``ValueError`` naming the parameter,
    and the shape keeps its previous state. ``iso``, ``data`` and
    ``to_world`` are differentiable (with ``iso_prb`` / ``iso_prb_projective``;
    hits are attached by implicit differentiation, see
    :meth:`IsosurfaceShape._attach`); the cuts are not.
    """

    KIND = "trilinear"
    OWN_PARAMS = ("data", "frame")

    def __init__(self, props: mi.Properties) -> None:
        shape_id = props.id() or "<unnamed>"
        refuse_emitter(props, f"trilinear shape {shape_id!r}")
        source, placed = source_from_props(props, f"trilinear shape {shape_id!r}")
        series = source if isinstance(source, VolumeSeries) else None
        try:
            frame = frame_index(props.get("frame", 0), 1 if series is None else len(series), "'frame'")
        except ValueError as exc:
            raise ValueError(f"trilinear shape {shape_id!r} parameter {exc}") from None
        volume = source if series is None else series.frame(frame)
        placement = placement_from_props(props, placed, f"trilinear shape {shape_id!r}")
        clip = clip_props(props, f"trilinear shape {shape_id!r}")
        iso, inside, normals = surface_props(props, f"trilinear shape {shape_id!r}")
        options = {"normals": normals}
        for name in sorted({opt for defaults in METHODS.values() for opt in defaults} | {"macrocell"}):
            if name in props:
                options[name] = props[name]
        if "iso_range" in props:
            options["iso_range"] = _iso_range_prop(props["iso_range"])
        to_world = props.get("to_world", mi.ScalarTransform4f())
        method = str(props.get("method", "interval"))

        try:
            isosurface = Isosurface(volume, iso, method=method, **options)
        except (TypeError, ValueError) as exc:
            raise _param_error(shape_id, str(exc)) from None

        grid_to_object = grid_to_object_matrix(volume, placement)
        to_world = transform_matrix(to_world, f"trilinear shape {shape_id!r} parameter 'to_world'")
        super().__init__(props, isosurface, shape_id, inside, grid_to_object, to_world, clip)
        self.placement = placement
        self.series = series  # the VolumeSeries shown, or None
        self._frame = frame

    def _param_names(self) -> tuple[str, ...]:
        names = super()._param_names()
        if self.isosurface.volume.values.size > DATA_PARAM_SAMPLES:
            return tuple(name for name in names if name != "data")
        return names

    # -- frames of a series (see IsosurfaceShape.set_frame) -------------------
    @property
    def frame_count(self) -> int:
        return 1 if self.series is None else len(self.series)

    @property
    def frame(self) -> int:
        return self._frame

    def _frame_params(self) -> tuple[str, ...]:
        return ("data",)

    def _show_frame(self, k: int) -> None:
        self.isosurface = self._rebuilt(self.series.frame(k), self.iso, self.isosurface.clip)
        self._frame = k

    def _rebuilt(self, volume: Volume, iso: float, clip) -> Isosurface:
        """This shape's isosurface for new samples of the same shape: the acceleration data are
        built anew on the device copy of ``volume`` (shared by its isosurfaces); the kernels
        take the same arguments, so nothing is compiled anew."""
        surface = self.isosurface
        rebuilt = Isosurface(volume, iso, method=surface.method, **surface.options)
        rebuilt.clip = clip
        return rebuilt

    def _move(self, to_world: np.ndarray) -> None:
        # Composed in double precision, then handed to the float32 kernels.
        grid_to_world = to_world @ self._kernel_to_object
        nx, ny, nz = self.isosurface.grid.res
        corners = [(grid_to_world @ np.array([x * (nx - 1), y * (ny - 1), z * (nz - 1), 1.0]))[:3]
                   for z in (0, 1) for y in (0, 1) for x in (0, 1)]
        self._write_corners(np.array(corners))
        self._grid_to_world, self._world_to_grid, self._grid_corner = opaque_affine(grid_to_world)

    # -- scene parameters ``data`` and ``frame`` (see IsosurfaceShape.traverse) --
    def _own_value(self, name: str):  # "data" (the base class answers for "frame")
        return mi.TensorXf(self.isosurface.volume.values.astype(np.float32))

    def _stage_own(self, new: dict, staged: dict) -> None:
        iso = staged.get("iso", self.iso)
        clip = staged["clip"]["data"] if "clip" in staged else self.isosurface.clip
        if "frame" in new:
            value = new["frame"]
            if dr.width(value) != 1:
                raise self._bad("'frame'", f"expected one value, got {dr.width(value)}")
            k = self._frame_index(int(np.array(value).ravel()[0]))
            staged["frame"] = k
            if k != self._frame and "data" not in new:  # (given data replace the frame's samples)
                try:
                    staged["isosurface"] = self._rebuilt(self.series.frame(k), iso, clip)
                except ValueError as exc:
                    raise self._bad("'frame'", str(exc)) from None
        if "data" not in new:
            return
        value, old = new["data"], self.isosurface.volume
        if not isinstance(value, mi.TensorXf):
            raise self._bad("'data'", f"expected a mi.TensorXf, got {type(value).__name__}")
        if tuple(value.shape) != old.shape:
            raise self._bad("'data'", f"expected shape (nz, ny, nx) = {old.shape}, got {tuple(value.shape)}")
        try:  # a Volume of its own: shapes that shared the old samples keep them
            volume = Volume(np.array(value), spacing=old.spacing, offset=old.offset, orientation=old.orientation,
                            source=old.source, placed=old.placed)
            staged["isosurface"] = self._rebuilt(volume, iso, clip)
        except ValueError as exc:
            raise self._bad("'data'", str(exc)) from None

    def _commit(self, staged: dict) -> None:
        super()._commit(staged)
        if staged.get("frame", self._frame) != self._frame:
            self._frame = staged["frame"]
            self._publish(("data",))  # the new frame's samples (unless data were given)

    def to_string(self) -> str:
        nx, ny, nz = self.isosurface.grid.res
        frames = "" if self.series is None else f", frame={self._frame} of {len(self.series)}"
        return f"TrilinearShape[id={self.shape_id!r}, res={nx}x{ny}x{nz}, iso={self.iso}, inside={self.inside}{frames}]"

    # -- intersection (called by the package's integrators) ----------------
    def intersect_preliminary(self, ray: mi.Ray3f, active: mi.Bool = True) -> PreliminaryHit:
        """First crossing with ``0 <= t <= ray.maxt`` (``t`` in units of ``ray.d``; inf on a miss)."""
        return self.isosurface.intersect_kernel(*self._grid_ray(ray), 0.0, ray.maxt, active)

    def hit_type(self) -> type:
        """The type :meth:`intersect_preliminary` returns (by the grid's size, see :func:`kernel.hit_type`)."""
        return kernel.hit_type(self.isosurface.grid.res)

    def ray_test(self, ray: mi.Ray3f, active: mi.Bool = True) -> mi.Bool:
        """Does the ray cross the surface with ``0 <= t <= ray.maxt``? (Any crossing will do.)"""
        return self.isosurface.intersect_kernel(*self._grid_ray(ray), 0.0, ray.maxt, active, any_hit=True).is_valid()

    def _grid_ray(self, ray: mi.Ray3f) -> tuple[mi.Point3f, mi.Vector3f]:
        """The ray in grid space; the parameter t is unchanged (an affine map)."""
        o = mi.Point3f(self._world_to_grid @ mi.Vector3f(ray.o - self._grid_corner))
        return o, self._world_to_grid @ ray.d

    def compute_interaction(self, ray: mi.Ray3f, hit: PreliminaryHit, active: mi.Bool = True,
                            ray_flags=mi.RayFlags.All) -> mi.SurfaceInteraction3f:
        """Surface interaction at ``hit``: position, oriented normal, frames, this shape;
        attached to the derivatives of ``iso``, ``data`` and ``to_world`` (see
        :meth:`IsosurfaceShape._attach`) unless ``ray_flags`` has ``DetachShape``."""
        valid = mi.Bool(active) & hit.is_valid()
        cell = kernel.cell_coordinates(self.isosurface.grid.res, hit.cell)
        p_grid = mi.Point3f(mi.Vector3f(cell) + hit.local)
        o, d = self._grid_ray(ray)
        grad = self.isosurface.gradient_kernel(o, d, hit, valid)
        # Gradients transform with the inverse transpose of grid -> world.
        n = dr.normalize(self._grid_to_world @ mi.Normal3f(grad)) * self._orientation

        p = self._grid_to_world @ mi.Vector3f(p_grid) + self._grid_corner
        return self._interaction(ray, hit, p_grid, p, n, hit.cell, valid, ray_flags)

    _kernel_ray = _grid_ray

    def _cell_hit(self, q: mi.Point3f) -> PreliminaryHit:
        """The cell holding grid point ``q`` (clamped to the grid), as a hit for ``_field``."""
        res = self.isosurface.grid.res
        cell = kernel.cell_of(res, q)
        return kernel.hit_type(res)(mi.Float(0.0), kernel.flat_cell(res, cell), mi.Vector3f(q) - mi.Vector3f(cell))

    def silhouette_point(self, ray: mi.Ray3f, hit: PreliminaryHit, active: mi.Bool) -> SilhouettePoint:
        """See :meth:`IsosurfaceShape.silhouette_point`. Past the hit, ``sign * (f - iso)``
        rises from 0 to its maximum where the ray is tangent to the surface or meets a
        crease (a cell face, a cut, the grid box): found by golden-section search over
        one cell. Before the hit, a cut (or the box) that the ray enters through just
        before it gives the other candidate, ``-sign * (f - iso)`` there; the smaller wins."""
        o, d = self._grid_ray(ray)
        nx, ny, nz = self.isosurface.grid.res

        def field(t):
            q = dr.fma(d, t, o)
            return self._field(self._cell_hit(q), q, active)[0]

        _, grad_hit = self._field(hit, dr.fma(d, hit.t, o), active)
        sign = dr.sign(dr.dot(grad_hit, d))
        ta, tb = self._kept_interval(o, d, hit.t)
        ta, tb = kernel.clip_to_box(mi.Vector3f(0.0), mi.Vector3f(nx - 1, ny - 1, nz - 1), o, d, ta, tb)
        cell = dr.rcp(dr.norm(d))  # one cell along the ray
        t_after = _golden_max(lambda t: sign * field(t), dr.maximum(hit.t - 0.25 * cell, ta),
                              dr.minimum(hit.t + cell, tb), active)
        after = sign * field(t_after)
        before = dr.select(ta > hit.t - cell, -sign * field(ta), dr.inf)
        use_before = before < after
        sign = dr.select(use_before, -sign, sign)
        t = dr.select(use_before, ta, t_after)
        q = dr.fma(d, t, o)
        cell_hit = self._cell_hit(q)
        value, gradient = self._field(cell_hit, q, active)
        faces = [(mi.Vector3f(*(1.0 if k == axis else 0.0 for k in range(3))), q[axis] - dr.round(q[axis]))
                 for axis in range(3)]
        normal = held_plane(self._cut_planes(q) + faces, _PLANE_TOL)
        valid = active & dr.isfinite(t) & (ta <= tb)
        return SilhouettePoint(t, sign, q, normal, gradient, sign * value, valid, cell_hit)

    def _field(self, hit: PreliminaryHit, q: mi.Point3f, active) -> tuple[mi.Float, mi.Vector3f]:
        res = self.isosurface.grid.res
        cell = kernel.cell_coordinates(res, hit.cell)
        local = mi.Vector3f(q) - mi.Vector3f(cell)
        iso = self._param("iso")
        if self._samples_tracked():  # derivatives in the samples: through the parameter
            value, gradient = kernel.interpolant(self._params["data"].array, res, cell, local, active)
            return value - iso, gradient
        # Else from the stored records, in the samples' own type: no float32 copy of every
        # sample (4 GiB for a 1024^3 scan). The value is already minus iso; the iso value's
        # derivative is attached (-1), the primal unchanged.
        value, gradient = self.isosurface.field_kernel(cell, local, active)
        return value + (dr.detach(iso) - iso), gradient

    def prepare_field_near_surface(self) -> None:
        if not self._samples_tracked():
            self.isosurface.keep_field_near_surface()

    def _samples_tracked(self) -> bool:
        """Does the ``data`` parameter (if offered yet) track derivatives?"""
        data = self._params.get("data")
        return data is not None and dr.grad_enabled(data)


@dr.syntax
def _golden_max(func, lo: mi.Float, hi: mi.Float, active: mi.Bool) -> mi.Float:
    """Where ``func`` (of the ray parameter) is largest on ``[lo, hi]`` (unimodal there)."""
    ratio = 0.6180339887
    a, b = mi.Float(lo), mi.Float(hi)
    step = mi.UInt32(0)
    while active & (step < _GOLDEN_STEPS):
        c1 = b - ratio * (b - a)
        c2 = a + ratio * (b - a)
        left = func(c1) > func(c2)
        a, b = dr.select(left, a, c1), dr.select(left, c2, b)
        step += 1
    return 0.5 * (a + b)
