"""Ray / trilinear-isosurface intersection by interval bisection, in drjit.

Everything here works in *grid space*: sample ``(i, j, k)`` sits at ``(i, j,
k)``, so cell ``(i, j, k)`` is the unit box ``[i, i+1] x [j, j+1] x [k, k+1]``.
Affine maps keep the ray parameter, so callers transform rays into grid space
and get world ``t`` back unchanged. The kernel knows nothing of Mitsuba
shapes; it runs on plain ``mi.Point3f`` / ``mi.Vector3f`` / ``mi.Float``
arrays, vectorised over rays, so that a future Python ``mi.Shape`` can call it
from ``ray_intersect_preliminary``.

Method (per ray; an outer loop, one solver step per iteration, around a
tight inner walk):

1. Clip the ray to the crop box (the bounding box of the bricks that bracket
   the iso value) and ``[tmin, tmax]``; re-base it at the entry point so that
   cell-local coordinates stay small and exact.
2. Walk the cells with a 3-D DDA whose loop carries only the cell, its entry
   t and entry axis. An empty brick (macrocell) is left in one step through
   the far faces of a cube of empty bricks that starts at it and extends
   towards the ray's octant (its word keeps, per octant, how far ahead the
   bricks stay empty, and its distance to the nearest occupied brick); inside
   occupied bricks, an empty half-size sub-brick is left in one step and a
   cell whose bit is off is stepped over, and a solver
   with a cheap per-ray test (``prefilter``) drops cells that cannot hold a
   crossing without leaving the walk. On LLVM a packet of lanes runs a loop
   while any lane needs it, so the walk is kept small.
3. In an occupied cell the field along the ray is a cubic in the segment
   parameter ``s`` in ``[0, 1]``; a solver (:mod:`mitsuba_trilinear.grid.solvers`)
   searches it, one step per loop iteration. The default, interval
   bisection, bounds the cubic by its Bernstein coefficients (blossom values
   of the multi-affine interpolant at the segment's end points), keeps the
   leftmost sub-segment whose bound contains zero, and accepts a sign change
   at the leaf depth, refined by a secant step.

Watertightness: a cell's exit point is snapped onto the face it leaves through
and becomes the next cell's entry point bit for bit; trilinear evaluation is
ordered (x, then y, then z, with the exact lerp ``fma(b, t, fma(-a, t, a))``)
so that the two cells sharing a face compute identical values there. Every
sign change of the field along the ray therefore falls into some cell's
segment: no ray slips through a face, edge or corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from . import layout
from .accel import OCCUPIED, brick_shape, words_per_brick
from .distances import AHEAD_BITS, CLEARANCE_SHIFT, MAX_AHEAD, row_stride
from .solvers import (
    IntervalSolver,
    Segment,
    Solver,
    bernstein_coefficients,
    fclip,
    fmax,
    fmin,
    lerp,
    strictly_opposite,
)

__all__ = ["GridData", "GridHit", "WideGridHit", "cell_field", "intersect_grid"]

#: ``GridData.slots`` of a brick whose samples are not stored.
NOT_STORED = 0xFFFFFFFF


class GridHit:
    """Result of :func:`intersect_grid`: where a ray first crosses the iso value.

    ``t`` is ``+inf`` on a miss; ``cell`` is the flat cell index ``(k*(ny-1) +
    j)*(nx-1) + i`` (32-bit; 64-bit in a :class:`WideGridHit`, see :func:`hit_type`);
    ``local`` the hit's coordinates in that cell, in [0, 1]^3.
    """

    DRJIT_STRUCT = {"t": mi.Float, "cell": mi.UInt32, "local": mi.Vector3f}

    def __init__(self, t=None, cell=None, local=None):
        self.t = t
        self.cell = cell
        self.local = local

    def is_valid(self) -> mi.Bool:
        return self.t < dr.inf


class WideGridHit(GridHit):
    """A :class:`GridHit` of a grid of more than :data:`MAX_CELLS` cells, whose flat cell
    index needs 64 bits (see :func:`hit_type`)."""

    DRJIT_STRUCT = {"t": mi.Float, "cell": mi.UInt64, "local": mi.Vector3f}


@dataclass
class GridData:
    """Device-side grid: samples, acceleration words and the iso value.

    ``values`` holds the stored bricks' samples, a record per brick in its own
    type (:mod:`mitsuba_trilinear.grid.layout`). Cells are grouped in bricks of
    ``brick^3``; ``bricks`` holds one word per brick and ``bits`` one bit per
    cell of the stored bricks, set for the occupied ones (see
    :mod:`mitsuba_trilinear.grid.accel`).
    ``iso`` is a one-element opaque array, so a new iso value reuses compiled
    kernels. ``gradients`` (x, y, z interleaved per sample of each record) backs smooth normals.
    """

    res: tuple[int, int, int]  # (nx, ny, nz)
    values: object  # the stored brick records (:mod:`.layout`)
    iso: mi.Float
    brick: int  # brick side in cells
    # per brick of the crop region: clearance and distances ahead (empty) or OCCUPIED | slot << 8 | mask
    bricks: mi.UInt32
    bits: mi.UInt32  # cell bits of the occupied bricks, by slot
    gradients: mi.Float | None = None
    # The crop region, in bricks (x, y, z): the bounding box of the occupied
    # bricks. Opaque arrays, so a new iso value reuses compiled kernels.
    crop_lo: mi.Vector3i | None = None
    crop_res: mi.Vector3i | None = None
    crop_stride: mi.Int32 | None = None  # words per row of ``bricks`` (:func:`.distances.row_stride`)
    dtype: str = "float32"  # the records' storage type (:func:`layout.storage_dtype`)
    # Per brick of the grid: its record, or NOT_STORED (for solvers that sample the
    # field anywhere along the ray, e.g. march; None otherwise).
    slots: mi.UInt32 | None = None

    @property
    def brick_res(self) -> tuple[int, int, int]:
        """Bricks per axis (x, y, z) of the whole grid."""
        return brick_shape(self.res, self.brick)

    def set_crop(self, lo: tuple[int, int, int], res: tuple[int, int, int]) -> None:
        """Set the crop region: first brick ``lo`` and bricks per axis ``res`` (x, y, z)."""
        self.crop_lo = mi.Vector3i(*(dr.opaque(mi.Int32, int(v), 1) for v in lo))
        self.crop_res = mi.Vector3i(*(dr.opaque(mi.Int32, int(v), 1) for v in res))
        self.crop_stride = dr.opaque(mi.Int32, row_stride(int(res[0])), 1)


def _brick_of(size: int, cell: mi.Vector3i) -> mi.Vector3i:
    """The brick of a cell (non-negative coordinates): a shift for power-of-two bricks,
    where the walk's box arithmetic is the hot path, else a division."""
    if size & (size - 1) == 0:
        return cell >> (size.bit_length() - 1)
    return cell // size


def _word(grid: GridData, cell: mi.Vector3i, active) -> mi.UInt32:
    """The word of ``cell``'s brick (outside the crop region: an empty brick's, clearance 1)."""
    c = _brick_of(grid.brick, cell) - grid.crop_lo
    in_crop = dr.all((c >= 0) & (c < grid.crop_res))
    word = dr.gather(mi.UInt32, grid.bricks, mi.UInt32((c.z * grid.crop_res.y + c.y) * grid.crop_stride + c.x),
                     active & in_crop)
    return dr.select(in_crop, word, 1 << CLEARANCE_SHIFT)


def octant_of(d: mi.Vector3f) -> mi.UInt32:
    """The octant of ray directions ``d`` as the brick words number them (bit 0: x not
    positive, bit 1: y, bit 2: z; see :func:`~mitsuba_trilinear.grid.distances.distance_ahead`)."""
    return dr.select(d.x > 0, 0, 1) | dr.select(d.y > 0, 0, 2) | dr.select(d.z > 0, 0, 4)


def _corners_in(grid: GridData, slot: mi.UInt32, cell: mi.Vector3i, active) -> list:
    """The 8 corner samples of ``cell`` minus iso from the brick record ``slot`` (bit order)."""
    local = cell - (cell // grid.brick) * grid.brick
    return [layout.sample(grid.values, grid.dtype, index, active) - grid.iso
            for index in layout.corner_indices(grid.brick, slot, local)]


def _gather_corners(grid: GridData, cell: mi.Vector3i, active, word=None) -> list:
    """The 8 corner samples minus iso of a cell of an occupied brick (bit order
    x | y << 1 | z << 2); ``word``: its brick word, if known."""
    if word is None:
        word = _word(grid, cell, active)
    return _corners_in(grid, (word >> 8) & 0x7FFFFF, cell, active)


def cell_of(res, p: mi.Point3f) -> mi.Vector3i:
    """The cell holding grid-space point ``p`` of a grid of ``res = (nx, ny, nz)`` samples
    (clamped to the grid)."""
    nx, ny, nz = res
    return dr.clip(mi.Vector3i(dr.floor(p)), 0, mi.Vector3i(nx - 2, ny - 2, nz - 2))


def _locate(grid: GridData, cell: mi.Vector3i, ahead_at: mi.UInt32, active):
    """Where ``cell`` sits in the acceleration words: ``(reach, hop, occupied, word)``.

    ``reach`` is 0 in a brick that brackets the iso value, otherwise the side
    in bricks of a cube of empty bricks that has the brick at its corner and
    extends towards the ray's octant (:func:`octant_of`, whose distance ahead
    is at bit ``ahead_at`` of empty bricks' words): the larger of
    the brick's clearance and its distance ahead
    (:func:`~mitsuba_trilinear.grid.accel.brick_table`); ``hop``: the cell's
    half-size sub-brick of an occupied brick holds no occupied cell;
    ``occupied``: the cell's own bit; ``word``: the brick's word.
    """
    size = grid.brick
    word = _word(grid, cell, active)
    in_use = word >= OCCUPIED
    ahead = (word >> ahead_at) & MAX_AHEAD
    reach = dr.select(in_use, 0, dr.maximum(word >> CLEARANCE_SHIFT, ahead))
    local = cell - _brick_of(size, cell) * size
    hop = mi.Bool(False)
    if size % 2 == 0:
        sub = local // (size // 2)
        hop = in_use & (((word >> mi.UInt32(sub.x | (sub.y << 1) | (sub.z << 2))) & 1) == 0)
    flat = mi.UInt32((local.z * size + local.y) * size + local.x)
    index = ((word >> 8) & 0x7FFFFF) * words_per_brick(size) + (flat >> 5)
    bit = dr.gather(mi.UInt32, grid.bits, index, active & in_use & ~hop)
    return reach, hop, in_use & ~hop & (((bit >> (flat & 31)) & 1) == 1), word


def field_at(grid: GridData, p: mi.Point3f, active) -> mi.Float:
    """Trilinear interpolant minus iso at grid-space points ``p`` (clamped to the box).

    Needs ``grid.slots`` (every brick's record); NaN in a brick that is not stored.
    """
    cell = cell_of(grid.res, p)
    return cell_field(grid, cell, fclip(p - mi.Vector3f(cell), 0.0, 1.0), active)[0]


def clip_to_box(lo: mi.Vector3f, hi: mi.Vector3f, o: mi.Point3f, d: mi.Vector3f, tmin: mi.Float, tmax: mi.Float):
    """Ray interval ``[t_enter, t_exit]`` inside the box ``[lo, hi]`` and ``[tmin, tmax]``.

    Zero direction components are handled explicitly (the slab is then the
    whole line or nothing), so rays along grid planes never produce NaN.
    """
    inv_d = dr.rcp(d)
    t_lo = (lo - o) * inv_d
    t_hi = (hi - o) * inv_d
    zero = d == 0
    within = (o >= lo) & (o <= hi)
    t_a = dr.select(zero, dr.select(within, -dr.inf, dr.inf), fmin(t_lo, t_hi))
    t_b = dr.select(zero, dr.select(within, dr.inf, -dr.inf), fmax(t_lo, t_hi))
    t_enter = fmax(fmax(fmax(t_a.x, t_a.y), t_a.z), tmin)
    t_exit = fmin(fmin(fmin(t_b.x, t_b.y), t_b.z), tmax)
    return t_enter, t_exit


@dr.syntax
def intersect_grid(
    grid: GridData,
    o: mi.Point3f,
    d: mi.Vector3f,
    tmin: mi.Float,
    tmax: mi.Float,
    active: mi.Bool,
    solver: Solver | None = None,
    any_hit: bool = False,
) -> GridHit:
    """First crossing of the iso value along ``o + t d`` (grid space), ``t`` in ``[tmin, tmax]``.

    Parameters
    ----------
    grid : GridData
    o, d : ray origin and direction in grid space (``d`` need not be unit length).
    tmin, tmax : accepted ray-parameter range.
    active : lanes to trace.
    solver : per-cell root finder (:mod:`mitsuba_trilinear.grid.solvers`);
        default interval bisection at depth 14.
    any_hit : for occlusion: with a prefiltering solver, stop at the first cell
        whose segment certainly holds a crossing (its end values have strictly
        opposite signs) and report its exit point, not the crossing.
    """
    if solver is None:
        solver = IntervalSolver()
    nx, ny, nz = grid.res
    cell_max = mi.ScalarVector3i(nx - 2, ny - 2, nz - 2)  # constants in the kernel, not loop state

    # -- Stage 1: clip to the crop box, re-base at the entry point --------
    # The box: the grid's cells, cropped to the bounding box of the occupied bricks.
    box_lo = mi.Vector3f(grid.crop_lo * grid.brick)
    box_hi = mi.Vector3f(dr.minimum((grid.crop_lo + grid.crop_res) * grid.brick, cell_max + 1))
    t_enter, t_exit = clip_to_box(box_lo, box_hi, o, d, tmin, tmax)
    # Strict: a ray that only touches the box (at an edge or corner) has no segment.
    active = mi.Bool(active) & (t_enter < t_exit)
    t_enter = dr.select(active, t_enter, 0.0)
    t_span = dr.select(active, t_exit - t_enter, 0.0)
    p0 = dr.select(active, dr.fma(d, t_enter, o), 0.0)
    speed = dr.norm(d)

    positive = d > 0
    inv_d = dr.rcp(d)  # unused on axes with d == 0 (their boundary is at +inf)
    exit_face = dr.select(positive, mi.Vector3f(1.0), mi.Vector3f(0.0))
    entry_face = dr.select(positive, mi.Vector3f(0.0), mi.Vector3f(1.0))

    def field(t):  # for solvers that sample the volume along the ray
        return field_at(grid, dr.fma(d, t, p0), active)

    def exits(lo, hi):
        """Ray parameters of the exit faces of the box of cells ``[lo, hi)``, per axis."""
        t_face = dr.select(d == 0, dr.inf, (mi.Vector3f(dr.select(positive, hi, lo)) - p0) * inv_d)
        # A box face is never left before t_span, which the slab test took from
        # the exact origin: at grazing angles p0's rounding would move it.
        outward = dr.select(positive, hi == cell_max + 1, lo == 0)
        return dr.select(outward, fmax(t_face, t_span), t_face)

    def segment(cell, t_in, axis_in, t_next=None):
        """The ray's segment in ``cell``: entry and exit points (cell coordinates), exit t.

        ``t_next``: the cell's :func:`exits`, if already known."""
        # Entry point: the previous cell's snapped exit point (same arithmetic,
        # so the two cells agree bit for bit), or p0 itself in the first cell.
        # p0 is not clamped: rounding can leave it a hair outside its cell, and
        # moving it onto the face would shift the ray sideways (by up to |d|
        # ulp(t_enter) for far origins), enough to step over a shallow pair of
        # crossings.
        u_in = fclip(dr.fma(d, t_in, p0) - mi.Vector3f(cell), 0.0, 1.0)
        u_in = mi.Vector3f(
            dr.select(axis_in == 0, entry_face.x, u_in.x),
            dr.select(axis_in == 1, entry_face.y, u_in.y),
            dr.select(axis_in == 2, entry_face.z, u_in.z),
        )
        u_in = dr.select(axis_in == 3, p0 - mi.Vector3f(cell), u_in)
        if t_next is None:
            t_next = exits(cell, cell + 1)
        t_out = fmin(fmin(fmin(t_next.x, t_next.y), t_next.z), t_span)
        # Exit point, snapped exactly onto the face the ray leaves through.
        u_out = fclip(dr.fma(d, t_out, p0) - mi.Vector3f(cell), 0.0, 1.0)
        leave_x = (t_next.x <= t_next.y) & (t_next.x <= t_next.z) & (t_next.x <= t_span)
        leave_y = ~leave_x & (t_next.y <= t_next.z) & (t_next.y <= t_span)
        leave_z = ~leave_x & ~leave_y & (t_next.z <= t_span)
        u_out = mi.Vector3f(
            dr.select(leave_x, exit_face.x, u_out.x),
            dr.select(leave_y, exit_face.y, u_out.y),
            dr.select(leave_z, exit_face.z, u_out.z),
        )
        return u_in, u_out, t_out

    cell = cell_of(grid.res, p0)
    ahead_at = AHEAD_BITS * octant_of(d)
    t_in = mi.Float(0.0)
    # Axis through which the ray entered ``cell`` (3: it starts there, at p0).
    axis_in = mi.UInt32(3)

    # -- Loop state of the cell being searched ------------------------------
    u_in, u_out = mi.Vector3f(0.0), mi.Vector3f(0.0)
    t_out = mi.Float(0.0)
    c0, c1, c2, c3 = mi.Float(0.0), mi.Float(0.0), mi.Float(0.0), mi.Float(0.0)
    c4, c5, c6, c7 = mi.Float(0.0), mi.Float(0.0), mi.Float(0.0), mi.Float(0.0)
    # Only for solvers that take them: unchanged loop state would make drjit trace the loop twice.
    b0, b1, b2, b3 = [mi.Float(0.0) for _ in range(4)] if solver.uses_bernstein else [None] * 4
    state = solver.initial_state()
    searching = mi.Bool(False)  # the current cell is set up and being searched
    leaving = mi.Bool(False)  # the current cell was searched: step out of it first
    searched_last = mi.Bool(False)  # was the cell before the current one searched?
    found = mi.Bool(False)
    hit_t = mi.Float(dr.inf)
    hit_s = mi.Float(0.0)

    # The loops (and the branches in them) leave out of their state what they only read:
    # drjit would trace a loop body a second time to drop such variables (and the loops
    # nested in it, again).
    while dr.hint(active, label="intersect_grid", exclude=[ahead_at, d, grid, p0, positive, solver, speed, t_span]):
        # -- Stage 2: walk to the next occupied cell ------------------------
        # A tight inner loop that carries only (cell, t_in, axis_in): empty
        # space is crossed a cube of bricks or a cell per step.
        walking = active & ~searching
        while dr.hint(walking, label="intersect_grid walk",
                      exclude=[ahead_at, d, grid, p0, positive, solver, speed, t_span]):
            reach, hop, occupied, word = _locate(grid, cell, ahead_at, walking & ~leaving)
            occupied &= ~leaving
            # The box to leave: the cell; or a cube of empty bricks from the cell's
            # brick on, towards the ray's octant (it leaves only through the far faces,
            # so the near ones may stay at the brick's); or, in an occupied brick, an
            # empty half-size sub-brick.
            size = grid.brick
            jump = ~leaving & (reach > 0)
            side = dr.select(jump, mi.Int32(reach), 1)  # in boxes of the step's kind
            if dr.hint(size & (size - 1) == 0 and size > 1, mode="scalar"):
                # Power-of-two bricks: a box of side ``side`` 2^k from the cell's block of
                # 2^k cells, k = log2(size) for a jump, one less for a hop, 0 for a cell:
                # shifts, no divisions, no per-case boxes.
                hop &= ~leaving
                k = dr.select(jump, mi.Int32(size.bit_length() - 1), dr.select(hop, mi.Int32(size.bit_length() - 2), 0))
                block = cell >> k
                b_lo = dr.select(positive, block, block - side + 1) << k
                lo = dr.maximum(b_lo, 0)
                hi = dr.minimum(b_lo + (side << k), cell_max + 1)
            else:
                brick = _brick_of(size, cell)
                b_lo = dr.select(positive, brick, brick - side + 1) * size
                lo = dr.select(jump, dr.maximum(b_lo, 0), cell)
                hi = dr.select(jump, dr.minimum(b_lo + side * size, cell_max + 1), cell + 1)
                if dr.hint(size % 2 == 0, mode="scalar"):
                    hop &= ~leaving
                    s_lo = (cell // (size // 2)) * (size // 2)
                    lo = dr.select(hop, s_lo, lo)
                    hi = dr.select(hop, dr.minimum(s_lo + size // 2, cell_max + 1), hi)
            # Where the ray leaves the box (for every lane, without a branch: the
            # result is used only where the walk goes on).
            t_face = exits(lo, hi)
            t_x = fmax(fmin(fmin(t_face.x, t_face.y), t_face.z), t_in)
            go_x = (t_face.x <= t_face.y) & (t_face.x <= t_face.z)
            go_y = ~go_x & (t_face.y <= t_face.z)
            # The cell beyond the face the ray leaves through; on the other
            # axes, the cell of the exit point (kept inside the box).
            inside = dr.clip(mi.Vector3i(dr.floor(dr.fma(d, t_x, p0))), lo, hi - 1)
            beyond = dr.select(positive, hi, lo - 1)
            cell_next = mi.Vector3i(
                dr.select(go_x, beyond.x, inside.x),
                dr.select(go_y, beyond.y, inside.y),
                dr.select(~go_x & ~go_y, beyond.z, inside.z),
            )
            if dr.hint(solver.prefilter, mode="scalar"):
                # Cheap per-ray test of an occupied cell, without leaving the walk.
                if dr.hint(occupied, exclude=[ahead_at, d, grid, p0, positive, solver, speed, t_span]):
                    u_a, u_b, _ = segment(cell, t_in, axis_in, t_face)  # the box is the cell here
                    bern = bernstein_coefficients(_gather_corners(grid, cell, occupied, word), u_a, u_b)
                    occupied &= solver.may_hold(bern)
            walking &= ~occupied
            cell = dr.select(walking, cell_next, cell)
            axis_in = dr.select(walking, dr.select(go_x, mi.UInt32(0), dr.select(go_y, mi.UInt32(1), mi.UInt32(2))),
                                axis_in)
            t_in = dr.select(walking, t_x, t_in)
            searched_last = dr.select(walking, leaving, searched_last)
            leaving &= ~walking
            gone = walking & ((t_x >= t_span) | dr.any((cell < 0) | (cell > cell_max)))
            active &= ~gone
            walking &= ~gone

        active &= ~found

        # -- Stage 3: set up a newly reached occupied cell ------------------
        if dr.hint(active & ~searching, exclude=[ahead_at, d, grid, p0, positive, solver, speed, t_span]):
            u_in, u_out, t_out = segment(cell, t_in, axis_in)
            corners = _gather_corners(grid, cell, active)
            c0, c1, c2, c3 = corners[0], corners[1], corners[2], corners[3]
            c4, c5, c6, c7 = corners[4], corners[5], corners[6], corners[7]
            if dr.hint(solver.uses_bernstein, mode="scalar"):
                b0, b1, b2, b3 = bernstein_coefficients(corners, u_in, u_out)
            seg = Segment(corners, u_in, u_out, t_in, t_out, (b0, b1, b2, b3), field, speed)
            state = solver.begin(seg, state, ~searched_last)
            searching = mi.Bool(True)
            if dr.hint(any_hit and solver.prefilter, mode="scalar"):
                # Occlusion: a segment whose end values have strictly opposite signs holds a
                # crossing; its exit point will do.
                ends = bernstein_coefficients(corners, u_in, u_out) if not solver.uses_bernstein else (b0, b1, b2, b3)
                found = strictly_opposite(ends[0], ends[3])
                hit_t = dr.select(found, t_out, hit_t)
                hit_s = dr.select(found, -1.0, hit_s)  # located from the ray below
        active &= ~found

        # -- Stage 4: one solver step in the current cell -------------------
        if dr.hint(active, exclude=[ahead_at, d, grid, p0, positive, solver, speed, t_span]):
            seg = Segment([c0, c1, c2, c3, c4, c5, c6, c7], u_in, u_out, t_in, t_out, (b0, b1, b2, b3), field, speed)
            step = solver.step(seg, state)
            state, found, hit_s, hit_t = step.state, step.found, step.s_hit, step.t_hit
            active &= ~found
            leaving = step.exhausted & active
            searching = ~step.exhausted
            # The last cell of the ray: nothing lies beyond its exit.
            active &= ~(step.exhausted & (t_out >= t_span))

    # -- Stage 5: the hit in cell terms --------------------------------------
    # Hits inside the current segment come from its exact end points; a march
    # hit may lie in an earlier cell and is located from the ray instead.
    in_segment = hit_s >= 0
    p_hit = dr.fma(d, hit_t, p0)
    hit_cell = dr.select(in_segment, cell, cell_of(grid.res, p_hit))
    hit_local = fclip(dr.select(in_segment, lerp(u_in, u_out, hit_s), p_hit - mi.Vector3f(hit_cell)), 0.0, 1.0)
    flat = flat_cell(grid.res, hit_cell)
    return hit_type(grid.res)(
        dr.select(found, t_enter + hit_t, dr.inf),
        dr.select(found, flat, 0),
        dr.select(found, hit_local, 0.0),
    )


#: Cells of a grid whose hits name their cell by a 32-bit index (:class:`GridHit`); the
#: hits of larger grids are :class:`WideGridHit`.
MAX_CELLS = 2**32 - 1


def cell_count(res) -> int:
    """Cells of a grid of ``res = (nx, ny, nz)`` samples."""
    nx, ny, nz = res
    return (nx - 1) * (ny - 1) * (nz - 1)


def hit_type(res) -> type:
    """The hit type of a grid of ``res`` samples: :class:`GridHit`, or :class:`WideGridHit`
    beyond :data:`MAX_CELLS` cells (chosen when the kernel is traced, so the common grids
    keep 32-bit cell indices and their kernels' outputs)."""
    return WideGridHit if cell_count(res) > MAX_CELLS else GridHit


def flat_cell(res, cell: mi.Vector3i):
    """The flat index ``(k*(ny-1) + j)*(nx-1) + i`` of cell ``(i, j, k)``, exact: unsigned
    32-bit arithmetic up to :data:`MAX_CELLS` cells, 64-bit beyond (the ``cell`` type of
    :func:`hit_type`)."""
    nx, ny, _ = res
    index = hit_type(res).DRJIT_STRUCT["cell"]
    return (index(cell.z) * (ny - 1) + index(cell.y)) * (nx - 1) + index(cell.x)


def cell_coordinates(res, cell) -> mi.Vector3i:
    """Inverse of the flat cell index (32- or 64-bit, see :func:`flat_cell`): ``(i, j, k)``."""
    nx, ny, _ = res
    i = cell % (nx - 1)
    rest = cell // (nx - 1)
    return mi.Vector3i(mi.Int32(i), mi.Int32(rest % (ny - 1)), mi.Int32(rest // (ny - 1)))


def _corner_gradient(c: list, u, v, w) -> mi.Vector3f:
    """Gradient of the trilinear interpolant of corners ``c`` (bit order) at local ``(u, v, w)``."""
    def bilerp(c00, c10, c01, c11, s, r):
        return lerp(lerp(c00, c10, s), lerp(c01, c11, s), r)

    # Differences along one axis, interpolated over the other two.
    gx = bilerp(c[1] - c[0], c[3] - c[2], c[5] - c[4], c[7] - c[6], v, w)
    gy = bilerp(c[2] - c[0], c[3] - c[1], c[6] - c[4], c[7] - c[5], u, w)
    gz = bilerp(c[4] - c[0], c[5] - c[1], c[6] - c[2], c[7] - c[3], u, v)
    return mi.Vector3f(gx, gy, gz)


def analytic_gradient(grid: GridData, hit: GridHit, active) -> mi.Vector3f:
    """Gradient of the trilinear interpolant at ``hit``, in grid units."""
    c = _gather_corners(grid, cell_coordinates(grid.res, hit.cell), active)
    return _corner_gradient(c, hit.local.x, hit.local.y, hit.local.z)


def interpolant(values: mi.Float, res, cell: mi.Vector3i, local: mi.Vector3f, active) -> tuple[mi.Float, mi.Vector3f]:
    """Value and gradient (grid units) of the trilinear interpolant in ``cell`` at ``local``.

    ``values``: the raw samples, flat in ``[z, y, x]`` order (not the kernel's
    blocked, centred copy); ``res = (nx, ny, nz)``. Plain gathers and
    arithmetic, so that drjit's AD differentiates the result in the samples and
    in ``local`` (how hits are attached to scene parameters).
    """
    nx, ny, _ = res
    base = (mi.UInt32(cell.z) * ny + mi.UInt32(cell.y)) * nx + mi.UInt32(cell.x)  # (unsigned: arrays of up to 2^32)
    c = [dr.gather(mi.Float, values, base + (k & 1) + ((k >> 1) & 1) * nx + (k >> 2) * nx * ny, active)
         for k in range(8)]
    return _trilinear(c, local), _corner_gradient(c, local.x, local.y, local.z)


def cell_field(grid: GridData, cell: mi.Vector3i, local: mi.Vector3f, active) -> tuple[mi.Float, mi.Vector3f]:
    """Value minus iso and gradient (grid units) of ``cell``'s trilinear interpolant at
    cell-local coordinates ``local`` (beyond [0, 1]^3: the cell's polynomial extended), from
    the stored record of the cell's brick: found through ``grid.slots`` where the grid keeps
    them, else through the brick's word (occupied bricks, which hold every hit).

    NaN where the brick is not stored. Plain gathers and arithmetic: differentiable in
    ``local`` (the samples are constants).
    """
    if grid.slots is not None:
        nbx, nby, _ = grid.brick_res
        b = _brick_of(grid.brick, cell)
        slot = dr.gather(mi.UInt32, grid.slots, mi.UInt32((b.z * nby + b.y) * nbx + b.x), active)
    else:
        word = _word(grid, cell, active)
        slot = dr.select(word >= OCCUPIED, (word >> 8) & 0x7FFFFF, NOT_STORED)
    stored = mi.Bool(active) & (slot != NOT_STORED)
    c = _corners_in(grid, slot, cell, stored)
    value, gradient = _trilinear(c, local), _corner_gradient(c, local.x, local.y, local.z)
    return dr.select(stored, value, dr.nan), dr.select(stored, gradient, dr.nan)


def _trilinear(c: list, local: mi.Vector3f) -> mi.Float:
    """The trilinear interpolant of corners ``c`` (bit order) at ``local``: along x, then y,
    then z (the order that keeps shared faces bit-exact, see the module doc)."""
    u, v, w = local.x, local.y, local.z
    return lerp(lerp(lerp(c[0], c[1], u), lerp(c[2], c[3], u), v), lerp(lerp(c[4], c[5], u), lerp(c[6], c[7], u), v), w)


def smooth_gradient(grid: GridData, hit: GridHit, active) -> mi.Vector3f:
    """Trilinear interpolation of per-sample central-difference gradients (grid units),
    read from the gradient records of the hit brick (``grid.gradients``, see
    :meth:`~mitsuba_trilinear.grid.samples.SharedSamples.gradient_records`).

    Falls back to the analytic gradient where the sample gradients are not
    finite (next to NaN data).
    """
    cell = cell_coordinates(grid.res, hit.cell)
    word = _word(grid, cell, active)
    stored = mi.Bool(active) & (word >= OCCUPIED)  # a hit's brick brackets the iso value
    local = cell - _brick_of(grid.brick, cell) * grid.brick
    u, v, w = hit.local.x, hit.local.y, hit.local.z
    g = [mi.Vector3f(*(dr.gather(mi.Float, grid.gradients, index * 3 + axis, stored) for axis in range(3)))
         for index in layout.corner_indices(grid.brick, (word >> 8) & 0x7FFFFF, local)]
    ex = [lerp(g[2 * e], g[2 * e + 1], u) for e in range(4)]
    grad = lerp(lerp(ex[0], ex[1], v), lerp(ex[2], ex[3], v), w)
    fallback = mi.Bool(active) & (~stored | ~dr.all(dr.isfinite(grad)) | (dr.squared_norm(grad) == 0))
    # A branch: packets where no lane falls back skip the corner gathers.
    return dr.if_stmt((grid, hit, fallback, grad), fallback,
                      lambda grid, hit, fallback, grad: analytic_gradient(grid, hit, fallback),
                      lambda grid, hit, fallback, grad: grad)
