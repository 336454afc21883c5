"""Per-cell root finders that plug into the traversal of :mod:`mitsuba_trilinear.grid.kernel`.

The traversal hands each occupied cell to a solver as a :class:`Segment`:
the cell's 8 corner values (minus iso), the segment's end points in cell
coordinates, its ray-parameter range and the Bernstein coefficients of the
cubic ``f(s)``, ``s`` in ``[0, 1]``. The solver advances in *steps*, one per
iteration of the traversal's flat loop (one bisection node, one march sample,
or a whole closed-form solve), and reports a hit, or that the cell holds none.

====================  =======================================================
``interval``          ours: depth-first bisection on t with Bernstein bounds
``marmitt``           Marmitt et al. 2004: split at the roots of f', first
                      monotone piece with a sign change, repeated linear
                      interpolation
``neubauer``          Neubauer et al. 2002: repeated linear interpolation
                      between entry and exit, no root isolation
``analytic``          closed-form cubic roots (Schwarze's formulas)
``march``             fixed steps along the ray, bisection after a sign change
====================  =======================================================

Only ``interval`` guarantees the first crossing; the others are the methods
the literature and volume renderers use, kept here (on the same traversal, in
the same precision) to measure where they fail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..checks import as_int

DEFAULT_DEPTH = 14  # bisection leaves of 2^-14 of a segment, then a secant step
MAX_DEPTH = 22  # dyadic indices must stay exact in float32


def fmin(a, b):
    """Float minimum as a compare and select: drjit's ``dr.minimum`` is the IEEE
    NaN-propagating one, several instructions on x86. Not for NaN operands."""
    return dr.select(b < a, b, a)


def fmax(a, b):
    """Float maximum as a compare and select (see :func:`fmin`)."""
    return dr.select(b > a, b, a)


def fclip(x, lo, hi):
    """``x`` clamped to ``[lo, hi]`` by :func:`fmin` / :func:`fmax`."""
    return fmin(fmax(x, lo), hi)


def lerp(a, b, t):
    """``a + t (b - a)``, exact at t = 0 and t = 1 (the face snapping relies on it)."""
    return dr.fma(b, t, dr.fma(-a, t, a))


def blossom_box(c: list, a: mi.Vector3f, b: mi.Vector3f) -> dict:
    """Trilinear values at the 8 mixed points ``(a|b).x, (a|b).y, (a|b).z``.

    ``c`` are the corners ordered by bits ``x | y << 1 | z << 2``. Key ``(X,
    Y, Z)``: 0 takes the coordinate from ``a``, 1 from ``b``. The order (x,
    then y, then z) is that of a plain trilinear lookup, so ``[0,0,0]`` and
    ``[1,1,1]`` are bit-identical to evaluating at ``a`` and ``b``.
    """
    ex = {}
    for X, u in ((0, a.x), (1, b.x)):
        for y in (0, 1):
            for z in (0, 1):
                ex[X, y, z] = lerp(c[(y << 1) | (z << 2)], c[1 | (y << 1) | (z << 2)], u)
    exy = {}
    for X in (0, 1):
        for Y, v in ((0, a.y), (1, b.y)):
            for z in (0, 1):
                exy[X, Y, z] = lerp(ex[X, 0, z], ex[X, 1, z], v)
    out = {}
    for X in (0, 1):
        for Y in (0, 1):
            for Z, w in ((0, a.z), (1, b.z)):
                out[X, Y, Z] = lerp(exy[X, Y, 0], exy[X, Y, 1], w)
    return out


def bernstein_coefficients(c: list, a: mi.Vector3f, b: mi.Vector3f):
    """Bernstein coefficients of the cubic ``f(lerp(a, b, s))``, s in [0, 1].

    They are blossom values of the multi-affine interpolant: ``b0 = f(a)``,
    ``b3 = f(b)``; ``b1``/``b2`` average the three points that take one/two
    coordinates from ``b``.
    """
    m = blossom_box(c, a, b)
    b1 = (m[1, 0, 0] + m[0, 1, 0] + m[0, 0, 1]) * (1.0 / 3.0)
    b2 = (m[0, 1, 1] + m[1, 0, 1] + m[1, 1, 0]) * (1.0 / 3.0)
    return m[0, 0, 0], b1, b2, m[1, 1, 1]


def bernstein_eval(b, s):
    """de Casteljau evaluation of the cubic with Bernstein coefficients ``b`` at ``s``."""
    p01, p12, p23 = lerp(b[0], b[1], s), lerp(b[1], b[2], s), lerp(b[2], b[3], s)
    return lerp(lerp(p01, p12, s), lerp(p12, p23, s), s)


def power_coefficients(b):
    """``(a0, a1, a2, a3)`` with ``f(s) = a0 + a1 s + a2 s^2 + a3 s^3``."""
    return (
        b[0],
        3.0 * (b[1] - b[0]),
        3.0 * (b[0] - 2.0 * b[1] + b[2]),
        b[3] - 3.0 * b[2] + 3.0 * b[1] - b[0],
    )


def brackets(fa, fb):
    """Sign change (or a zero) between two values."""
    return ((fa <= 0) & (fb >= 0)) | ((fa >= 0) & (fb <= 0))


def strictly_opposite(fa, fb):
    """Nonzero values of opposite signs: a crossing lies strictly between them."""
    return ((fa < 0) & (fb > 0)) | ((fa > 0) & (fb < 0))


def _secant(s_a, s_b, f_a, f_b):
    """Zero of the chord through ``(s_a, f_a)``, ``(s_b, f_b)``, clamped to the interval."""
    denom = f_a - f_b
    frac = dr.select(denom != 0, f_a / denom, 0.5)
    return dr.fma(s_b - s_a, fclip(frac, 0.0, 1.0), s_a)


def _regula_falsi(b, s_a, s_b, f_a, f_b, iterations: int):
    """Repeated linear interpolation on a bracketing interval of the cubic ``b``."""
    for _ in range(iterations):
        s = _secant(s_a, s_b, f_a, f_b)
        f = bernstein_eval(b, s)
        keep_b = brackets(f_a, f)  # the root lies in [s_a, s]
        s_b, f_b = dr.select(keep_b, s, s_b), dr.select(keep_b, f, f_b)
        s_a, f_a = dr.select(keep_b, s_a, s), dr.select(keep_b, f_a, f)
    return _secant(s_a, s_b, f_a, f_b)


def _hull_holds_zero(b) -> mi.Bool:
    """Does the convex hull ``[min b, max b]`` of Bernstein coefficients hold 0? (False for NaN.)"""
    b0, b1, b2, b3 = b
    return ((b0 <= 0) | (b1 <= 0) | (b2 <= 0) | (b3 <= 0)) & ((b0 >= 0) | (b1 >= 0) | (b2 >= 0) | (b3 >= 0))


def _isolates(b) -> mi.Bool:
    """Do the coefficients change sign exactly once, with nonzero end values?

    Then the cubic has exactly one root in the open interval, a simple one
    (Descartes' rule of signs for the Bernstein basis).
    """
    b0, b1, b2, b3 = b
    wiggle = dr.select(b0 < 0, (b1 > 0) & (b2 < 0), (b1 < 0) & (b2 > 0))
    return strictly_opposite(b0, b3) & ~wiggle


def _half_leaf(level, leaf) -> mi.Float:
    """Half a leaf's length in units of a node at ``level``: ``2^(level - leaf) / 2`` (exact)."""
    return dr.reinterpret_array(mi.Float, (mi.UInt32(126) + level - leaf) << 23)


#: Newton steps tried on a node that isolates one root.
NEWTON_STEPS = 4


def _isolated_root(b, half):
    """Root of a Bernstein cubic on [0, 1] known to hold exactly one simple root.

    Safeguarded Newton from the chord's zero (a step leaving the bracket
    bisects it instead), then a certificate: the cubic changes sign between
    ``x - half`` and ``x + half``. Returns the chord's zero across that
    bracket and whether the certificate holds.
    """
    b0 = b[0]
    lo, hi = mi.Float(0.0), mi.Float(1.0)
    x = _secant(lo, hi, b0, b[3])
    for _ in range(NEWTON_STEPS):
        p01, p12, p23 = lerp(b[0], b[1], x), lerp(b[1], b[2], x), lerp(b[2], b[3], x)
        q0, q1 = lerp(p01, p12, x), lerp(p12, p23, x)
        f, df = lerp(q0, q1, x), 3.0 * (q1 - q0)
        same = (f < 0) == (b0 < 0)  # the root lies to the right of x
        lo, hi = dr.select(same, x, lo), dr.select(same, hi, x)
        newton = x - f / df
        inside = (newton > lo) & (newton < hi)  # false for NaN (df == 0)
        x = dr.select(f == 0, x, dr.select(inside, newton, 0.5 * (lo + hi)))
    x_a, x_b = fmax(x - half, 0.0), fmin(x + half, 1.0)
    f_a, f_b = bernstein_eval(b, x_a), bernstein_eval(b, x_b)
    # The chord across the certified bracket: as accurate as a bisection leaf's,
    # even where Newton has not settled to the last bit.
    return _secant(x_a, x_b, f_a, f_b), brackets(f_a, f_b)


@dataclass
class Segment:
    """An occupied cell as the traversal hands it to a solver (see module doc)."""

    corners: list  # 8 values minus iso, bits x | y << 1 | z << 2
    u_in: mi.Vector3f  # entry point in cell coordinates
    u_out: mi.Vector3f  # exit point
    t_in: mi.Float  # ray parameter (re-based) at the entry ...
    t_out: mi.Float  # ... and at the exit
    bern: tuple  # Bernstein coefficients of f on the whole segment
    field: object  # callable: field value minus iso at re-based ray parameter t
    speed: mi.Float  # cells travelled per unit of t (|d| in grid space)


@dataclass
class StepResult:
    """What :meth:`Solver.step` reports for a cell."""

    state: object  # the solver's state for the next step
    found: mi.Bool  # a hit ...
    s_hit: mi.Float  # ... at this segment parameter (-1: the hit lies before the segment)
    t_hit: mi.Float  # ... and re-based ray parameter
    exhausted: mi.Bool  # the cell holds no further crossing


class _NoState:
    DRJIT_STRUCT = {"unused": mi.Bool}

    def __init__(self, unused=None):
        self.unused = unused


class Solver:
    """Interface: ``initial_state()``, ``begin(seg, state, restart)``, ``step(seg, state)``.

    ``step`` returns a :class:`StepResult`. ``restart`` in ``begin`` is true when the
    previous cell along the ray was not searched (first cell, or skipped as
    empty).
    """

    options: dict = {}
    #: Does the solver read ``Segment.bern``? (The traversal skips computing it if not.)
    uses_bernstein = True
    #: Does the traversal ask :meth:`may_hold` before handing a cell over?
    prefilter = False
    #: Whether ``step`` samples ``Segment.field`` (anywhere along the ray, also in cells
    #: of bricks that are not occupied: the grid then keeps every brick's record slot).
    uses_field = False

    def may_hold(self, bern: tuple) -> mi.Bool:
        """Can a segment with Bernstein coefficients ``bern`` hold a crossing? (Only if ``prefilter``.)"""
        return mi.Bool(True)

    def initial_state(self):
        return _NoState(mi.Bool(False))

    # Solvers with the same class and options trace the same code, so frozen
    # kernel recordings (keyed by hash) are shared between them.
    def __eq__(self, other):
        return type(self) is type(other) and self.options == other.options

    def __hash__(self):
        return hash((type(self).__name__, tuple(sorted(self.options.items()))))

    def begin(self, seg: Segment, state, restart):
        return state

    def _segment_hit(self, seg: Segment, s):
        return s, dr.fma(seg.t_out - seg.t_in, s, seg.t_in)


class IntervalSolver(Solver):
    """Interval bisection with Bernstein bounds (options ``depth``, ``tol``).

    A stack-free depth-first search over dyadic sub-segments ``(level,
    index)``: a node whose Bernstein hull excludes 0 is dropped, the leftmost
    node that may hold a crossing is split, and at the leaf depth a sign change
    of the leaf's end values is accepted and refined by one secant step. Each
    node's coefficients are blossom values at its end points, so adjacent
    nodes (and adjacent cells) share end values bit for bit.

    Shortcut: a node whose coefficients change sign exactly once holds exactly
    one simple root (Descartes' rule for Bernstein polynomials), the first of
    the segment since every node to its left was dropped. It is then refined
    by safeguarded Newton steps and accepted once a sign change brackets it
    within a leaf's width; if that fails (a root too flat for float32), the
    search splits the node as usual. Most hit cells finish in one step.
    """

    uses_bernstein = False  # each node computes its own coefficients
    prefilter = True  # the root node's hull test, done during the walk

    def may_hold(self, bern):
        return _hull_holds_zero(bern)

    class State:
        DRJIT_STRUCT = {"level": mi.UInt32, "index": mi.UInt32, "leaf": mi.UInt32}

        def __init__(self, level=None, index=None, leaf=None):
            self.level, self.index, self.leaf = level, index, leaf

    def __init__(self, depth: int = DEFAULT_DEPTH, tol: float = 0.0):
        self.depth, self.tol = depth, tol
        self.options = {"depth": depth, "tol": tol}

    def initial_state(self):
        return self.State(mi.UInt32(0), mi.UInt32(0), mi.UInt32(self.depth))

    def _leaf(self, u_in, u_out) -> mi.UInt32:
        """Leaf depth of a segment: ``depth``, or less where ``tol`` is reached sooner."""
        if self.tol > 0:
            length = dr.norm(u_out - u_in)
            need = dr.ceil(dr.log2(dr.maximum(length, 1e-30) / self.tol))
            return mi.UInt32(dr.clip(need, 0.0, float(self.depth)))
        return mi.UInt32(self.depth)

    def begin(self, seg, state, restart):
        return self.State(mi.UInt32(0), mi.UInt32(0), self._leaf(seg.u_in, seg.u_out))

    @dr.syntax
    def step(self, seg: Segment, state) -> StepResult:
        level, index = state.level, state.index
        # Exactly 2^-level, built from the float's exponent bits.
        scale = dr.reinterpret_array(mi.Float, (mi.UInt32(127) - level) << 23)
        s_a = mi.Float(index) * scale
        s_b = mi.Float(index + 1) * scale
        b0, b1, b2, b3 = bernstein_coefficients(
            seg.corners, lerp(seg.u_in, seg.u_out, s_a), lerp(seg.u_in, seg.u_out, s_b)
        )
        may_cross = _hull_holds_zero((b0, b1, b2, b3))
        at_leaf = level >= state.leaf
        found = may_cross & at_leaf & brackets(b0, b3)
        s_hit = _secant(s_a, s_b, b0, b3)

        # Shortcut for a node that isolates one simple root (see class doc).
        single = may_cross & ~at_leaf & _isolates((b0, b1, b2, b3))
        if single:
            x, certified = _isolated_root((b0, b1, b2, b3), _half_leaf(level, state.leaf))
            found |= single & certified
            s_hit = dr.select(single, dr.fma(s_b - s_a, x, s_a), s_hit)
        descend = may_cross & ~at_leaf & ~found
        # Next node in depth-first order: climb past right children.
        nxt = index + 1
        up = dr.tzcnt(nxt)
        exhausted = ~found & ~descend & (up >= level)
        level_next = dr.select(descend, level + 1, dr.select(exhausted, 0, level - up))
        index_next = dr.select(descend, index << 1, dr.select(exhausted, 0, nxt >> up))
        s_hit, t_hit = self._segment_hit(seg, s_hit)
        return StepResult(self.State(level_next, index_next, state.leaf), found, s_hit, t_hit, exhausted)


class NeubauerSolver(Solver):
    """Repeated linear interpolation between the segment's end values (option ``iterations``).

    Finds a crossing only when the end values differ in sign, so two crossings
    inside one cell are both missed (Neubauer et al. 2002).
    """

    def __init__(self, iterations: int = 3):
        self.iterations = iterations
        self.options = {"iterations": iterations}

    def step(self, seg: Segment, state) -> StepResult:
        b = seg.bern
        found = brackets(b[0], b[3])
        s = _regula_falsi(b, mi.Float(0.0), mi.Float(1.0), b[0], b[3], self.iterations)
        s_hit, t_hit = self._segment_hit(seg, s)
        return StepResult(state, found, s_hit, t_hit, ~found)


class MarmittSolver(Solver):
    """Split at the roots of f', take the first monotone piece with a sign change,
    refine by repeated linear interpolation (option ``iterations``; Marmitt et al. 2004).
    """

    def __init__(self, iterations: int = 3):
        self.iterations = iterations
        self.options = {"iterations": iterations}

    def step(self, seg: Segment, state) -> StepResult:
        b = seg.bern
        a0, a1, a2, a3 = power_coefficients(b)
        # f'(s) = 3 a3 s^2 + 2 a2 s + a1: stable quadratic formula.
        qa, qb, qc = 3.0 * a3, 2.0 * a2, a1
        disc = dr.fma(qb, qb, -4.0 * qa * qc)
        q = -0.5 * (qb + dr.copysign(dr.sqrt(dr.maximum(disc, 0.0)), qb))
        r1 = dr.select(qa != 0, q / qa, -qc / qb)
        r2 = dr.select(q != 0, qc / q, r1)
        real = (disc >= 0) | (qa == 0)
        e_lo, e_hi = dr.minimum(r1, r2), dr.maximum(r1, r2)
        ok_lo = real & (e_lo > 0) & (e_lo < 1)
        ok_hi = real & (e_hi > 0) & (e_hi < 1)
        s1 = dr.select(ok_lo, e_lo, 0.0)
        s2 = dr.select(ok_hi, e_hi, s1)
        f0, f1, f2, f3 = b[0], bernstein_eval(b, s1), bernstein_eval(b, s2), b[3]
        in_a, in_b, in_c = brackets(f0, f1), brackets(f1, f2), brackets(f2, f3)
        lo = dr.select(in_a, 0.0, dr.select(in_b, s1, s2))
        hi = dr.select(in_a, s1, dr.select(in_b, s2, 1.0))
        f_lo = dr.select(in_a, f0, dr.select(in_b, f1, f2))
        f_hi = dr.select(in_a, f1, dr.select(in_b, f2, f3))
        found = in_a | in_b | in_c
        s = _regula_falsi(b, lo, hi, f_lo, f_hi, self.iterations)
        s_hit, t_hit = self._segment_hit(seg, s)
        return StepResult(state, found, s_hit, t_hit, ~found)


class AnalyticSolver(Solver):
    """Closed-form roots of the power-form cubic (Schwarze's formulas); smallest in [0, 1].

    Lower-degree formulas when the leading coefficients are exactly zero. The
    closed form loses accuracy where the cubic's coefficients cancel.
    """

    def step(self, seg: Segment, state) -> StepResult:
        a0, a1, a2, a3 = power_coefficients(seg.bern)
        nan = mi.Float(dr.nan)
        # Cubic: s^3 + A s^2 + B s + C with s = y - A/3, y^3 + 3p y + 2q = 0.
        A, B, C = a2 / a3, a1 / a3, a0 / a3
        sq_a = A * A
        p = (1.0 / 3.0) * (-(1.0 / 3.0) * sq_a + B)
        q = 0.5 * ((2.0 / 27.0) * A * sq_a - (1.0 / 3.0) * A * B + C)
        cb_p = p * p * p
        disc = q * q + cb_p
        shift = A * (1.0 / 3.0)
        # three real roots (disc < 0)
        phi = (1.0 / 3.0) * dr.acos(dr.clip(-q / dr.sqrt(dr.maximum(-cb_p, 1e-38)), -1.0, 1.0))
        mag = 2.0 * dr.sqrt(dr.maximum(-p, 0.0))
        three = disc < 0
        y1 = mag * dr.cos(phi)
        y2 = -mag * dr.cos(phi + math.pi / 3.0)
        y3 = -mag * dr.cos(phi - math.pi / 3.0)
        # one real root (disc >= 0)
        sqrt_d = dr.sqrt(dr.maximum(disc, 0.0))
        y_one = dr.cbrt(sqrt_d - q) - dr.cbrt(sqrt_d + q)
        c1 = dr.select(three, y1, y_one) - shift
        c2 = dr.select(three, y2, nan) - shift
        c3 = dr.select(three, y3, nan) - shift
        # Quadratic and linear fall-backs for exactly vanishing leading terms.
        quad = a3 == 0
        qd = a1 * a1 - 4.0 * a2 * a0
        sq = dr.sqrt(dr.select(qd >= 0, qd, nan))
        lin = quad & (a2 == 0)
        c1 = dr.select(quad, dr.select(lin, -a0 / a1, (-a1 - sq) / (2.0 * a2)), c1)
        c2 = dr.select(quad, dr.select(lin, nan, (-a1 + sq) / (2.0 * a2)), c2)
        c3 = dr.select(quad, nan, c3)
        best = mi.Float(dr.inf)
        for c in (c1, c2, c3):
            best = dr.select((c >= 0) & (c <= 1) & (c < best), c, best)
        found = best <= 1
        s_hit, t_hit = self._segment_hit(seg, dr.select(found, best, 0.0))
        return StepResult(state, found, s_hit, t_hit, ~found)


class MarchSolver(Solver):
    """Fixed-step ray marching (option ``step`` in cells along the ray), bisection
    refinement (option ``refine`` iterations) after a sign change between samples.

    Samples sit at multiples of the step from the ray's entry into the grid and
    are trilinear lookups. Empty cells are skipped by the shared traversal: the
    first sample after a skipped run is taken at the entry of the next occupied
    cell and compared with the last sample before the run (so, like a marcher
    that clamps its last sample to the end of a non-empty interval, it sees a
    crossing just before the gap). Sheets thinner than the step are missed.
    """

    uses_field = True

    class State:
        DRJIT_STRUCT = {"f_prev": mi.Float, "t_prev": mi.Float, "k": mi.Float,
                        "fresh": mi.Bool, "at_entry": mi.Bool}

        def __init__(self, f_prev=None, t_prev=None, k=None, fresh=None, at_entry=None):
            self.f_prev, self.t_prev, self.k = f_prev, t_prev, k
            self.fresh, self.at_entry = fresh, at_entry  # no sample yet / next sample at cell entry

    def __init__(self, step: float = 0.5, refine: int = 10):
        self.step_cells, self.refine = step, refine
        self.options = {"step": step, "refine": refine}

    def initial_state(self):
        return self.State(mi.Float(0.0), mi.Float(0.0), mi.Float(0.0), mi.Bool(True), mi.Bool(False))

    def begin(self, seg, state, restart):
        first = restart & state.fresh  # the very first sample: at the cell entry
        k_after_entry = dr.floor(seg.t_in * seg.speed / self.step_cells) + 1.0
        return self.State(
            dr.select(first, seg.bern[0], state.f_prev),
            dr.select(first, seg.t_in, state.t_prev),
            dr.select(restart, k_after_entry, state.k),
            state.fresh & ~restart,
            restart & ~state.fresh,
        )

    def step(self, seg: Segment, state) -> StepResult:
        at_entry = state.at_entry
        t_k = dr.select(at_entry, seg.t_in, state.k * (self.step_cells / seg.speed))
        exhausted = ~at_entry & (t_k > seg.t_out)
        f_k = dr.select(at_entry, seg.bern[0], seg.field(t_k))
        found = ~exhausted & brackets(state.f_prev, f_k)
        # Bisection on [t_prev, t_k], then a secant step.
        t_a, t_b, f_a, f_b = state.t_prev, t_k, state.f_prev, f_k
        for _ in range(self.refine):
            t_m = 0.5 * (t_a + t_b)
            f_m = seg.field(t_m)
            left = brackets(f_a, f_m)
            t_b, f_b = dr.select(left, t_m, t_b), dr.select(left, f_m, f_b)
            t_a, f_a = dr.select(left, t_a, t_m), dr.select(left, f_a, f_m)
        t_hit = _secant(t_a, t_b, f_a, f_b)
        length = seg.t_out - seg.t_in
        inside = (t_hit >= seg.t_in) & (length > 0)
        s_hit = dr.select(inside, (t_hit - seg.t_in) / dr.select(length > 0, length, 1.0), -1.0)
        moved = ~exhausted & ~found
        state = self.State(
            dr.select(moved, f_k, state.f_prev),
            dr.select(moved, t_k, state.t_prev),
            dr.select(moved & ~at_entry, state.k + 1.0, state.k),
            state.fresh,
            mi.Bool(False),
        )
        return StepResult(state, found, dr.clip(s_hit, -1.0, 1.0), t_hit, exhausted)


#: Method name -> (solver class, default options).
METHODS = {
    "interval": (IntervalSolver, {"depth": DEFAULT_DEPTH, "tol": 0.0}),
    "marmitt": (MarmittSolver, {"iterations": 3}),
    "neubauer": (NeubauerSolver, {"iterations": 3}),
    "analytic": (AnalyticSolver, {}),
    "march": (MarchSolver, {"step": 0.5, "refine": 10}),
}


def make_solver(method: str, **options) -> Solver:
    """Build the solver for ``method`` with validated ``options`` (defaults filled in)."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    cls, defaults = METHODS[method]
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        known = ", ".join(sorted(defaults)) or "none"
        raise TypeError(f"unknown option(s) {', '.join(unknown)} for method {method!r}; expected: {known}")
    merged = {**defaults, **options}
    for name, lo, hi in (("depth", 1, MAX_DEPTH), ("iterations", 0, 64), ("refine", 0, 64)):
        if name in merged:
            merged[name] = as_int(merged[name], name, lo, hi)
    for name, positive in (("tol", False), ("step", True)):
        if name in merged:
            try:
                v = float(merged[name])
            except (TypeError, ValueError):
                raise ValueError(f"{name}: expected a number of cells, got {merged[name]!r}") from None
            if not math.isfinite(v) or v < 0 or (positive and v == 0):
                bound = "> 0" if positive else ">= 0"
                raise ValueError(f"{name}: expected a finite number of cells {bound}, got {merged[name]!r}")
            merged[name] = v
    return cls(**merged)
