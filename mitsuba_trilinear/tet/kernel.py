"""Ray / isosurface intersection in a tetrahedral mesh, in drjit.

Inside a tetrahedron the interpolant is linear in barycentric coordinates,
so along a ray it is linear in t: a tetrahedron's segment of the ray holds a
crossing exactly when the field's values at its two ends lie on opposite
sides of the iso value, and the crossing is the root of that line. What
matters is the traversal.

Method (per ray, one loop, one step per iteration):

* Entry: the faces between tetrahedra that may hold a crossing ("active":
  their vertex values bracket the iso value) and the rest of space form a
  triangle mesh, rebuilt per iso value and traced by Mitsuba's ray tracer
  (Embree). Its BVH is the coarse hierarchy that lets a ray cross inactive
  regions, however many tetrahedra they hold, in one query; a non-convex
  mesh is left and re-entered by querying again.
* Walk: from tetrahedron to neighbour through the face the ray leaves by,
  while the neighbour is active. The exit face is decided by the signs of
  Plücker products of the ray with the tetrahedron's edges, each edge taken
  in the direction of increasing vertex index, so the two tetrahedra that
  share a face compute bit-identical products and agree on whether the ray
  passes through it: no ray leaks between them or sticks. The exit point's t
  and value (from the same products, as barycentric weights) become the next
  tetrahedron's entry values unchanged.
* A ray that starts inside the active region first meets an active face
  from behind; it is then walked backwards from that face to its origin,
  keeping the crossing nearest to the origin, and resumes forwards from the
  face if there was none.

Everything is in mesh coordinates; affine maps keep t, so callers transform
rays and get t back unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..grid.solvers import fmax, fmin

#: Faces opposite each local vertex, oriented outwards for a positively
#: oriented tetrahedron (det[p1-p0, p2-p0, p3-p0] > 0).
FACES = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))
#: The six edges as local vertex pairs; FACE_EDGES gives, per face, the edge
#: index and the direction (+1: as listed here) of its three sides a->b, b->c, c->a.
EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _face_edges():
    index = {e: k for k, e in enumerate(EDGES)}
    out = []
    for a, b, c in FACES:
        sides = []
        for u, v in ((a, b), (b, c), (c, a)):
            sides.append((index[(u, v)], 1.0) if (u, v) in index else (index[(v, u)], -1.0))
        out.append(tuple(sides))
    return tuple(out)


FACE_EDGES = _face_edges()

_NONE = 0xFFFFFFFF
# Directions of the symbolic perturbation (generic, so that no mesh edge lines up with them).
_E1 = mi.ScalarVector3f(0.5870, 0.6914, 0.4212)
_E2 = mi.ScalarVector3f(0.3129, -0.5917, 0.7430)
_E2_E1 = dr.cross(_E2, _E1)

#: Walk steps per ray before giving up (a safeguard against cycling at degenerate contacts).
MAX_STEPS = 1 << 20


class TetHit:
    """Result of :func:`intersect_tets`: ``t`` (inf on a miss) and the hit tetrahedron ``tet``."""

    DRJIT_STRUCT = {"t": mi.Float, "tet": mi.UInt32}

    def __init__(self, t=None, tet=None):
        self.t = t
        self.tet = tet

    def is_valid(self) -> mi.Bool:
        return self.t < dr.inf


@dataclass
class TetData:
    """Device-side mesh: vertex positions and values, tetrahedra, neighbours, and per iso
    value the active set and the Embree scene of the active region's boundary."""

    points: mi.Float  # (P, 3) interleaved
    values: mi.Float  # (P,), centred; iso subtracted in the kernel
    iso: mi.Float  # opaque, one element
    tets: mi.UInt32  # (T, 4)
    neighbors: mi.Int32  # (T, 4): 4 * neighbour + its local face, -1 on the mesh boundary
    active: mi.UInt32  # (T,) 1 where the tetrahedron's values bracket the iso value
    boundary: mi.Scene | None  # triangles between active tetrahedra and the rest
    face_tet: mi.UInt32  # per boundary triangle: its active tetrahedron and local face (4 * tet + face)
    extent: float  # bounding-box diagonal, the scale of the step past a face
    grads: mi.Float  # (T, 3) the field's gradient in each tetrahedron


def vertex_position(data: TetData, index, active) -> mi.Point3f:
    """Position of vertex ``index`` (kernel coordinates)."""
    return mi.Point3f(*(dr.gather(mi.Float, data.points, 3 * index + a, active) for a in range(3)))


def _frame(data: TetData, tet, active) -> tuple[list, mi.Point3f, mi.Matrix3f]:
    """Vertex ids, first vertex and inverse edge matrix of tetrahedron ``tet``: barycentric
    weights 1..3 of ``p`` are ``inverse @ (p - q0)`` (so the rows are their gradients)."""
    ids = [dr.gather(mi.UInt32, data.tets, 4 * tet + k, active) for k in range(4)]
    q = [vertex_position(data, ids[k], active) for k in range(4)]
    e1, e2, e3 = q[1] - q[0], q[2] - q[0], q[3] - q[0]
    return ids, q[0], dr.rcp(mi.Matrix3f(e1.x, e2.x, e3.x, e1.y, e2.y, e3.y, e1.z, e2.z, e3.z))


def barycentric(data: TetData, p: mi.Point3f, tet, active) -> list:
    """Barycentric coordinates of the point ``p`` (kernel coordinates) in tetrahedron ``tet``: four weights."""
    _, q0, inverse = _frame(data, tet, active)
    lam = inverse @ mi.Vector3f(p - q0)
    return [1.0 - lam.x - lam.y - lam.z, lam.x, lam.y, lam.z]


def interpolant(data: TetData, values: mi.Float, tet, p: mi.Point3f, active) -> tuple[mi.Float, mi.Vector3f]:
    """Value and gradient of the linear interpolant of per-vertex ``values`` (raw, not the
    kernel's centred copy) in tetrahedron ``tet`` at ``p`` (kernel coordinates).

    The gradient of a barycentric weight is a row of the inverse edge matrix;
    plain gathers and arithmetic, so that drjit's AD differentiates the result
    in ``values`` and ``p`` (how hits are attached to scene parameters).
    """
    ids, q0, inverse = _frame(data, tet, active)
    v = [dr.gather(mi.Float, values, ids[k], active) for k in range(4)]
    rise = mi.Vector3f(v[1] - v[0], v[2] - v[0], v[3] - v[0])
    gradient = mi.Vector3f(inverse[0] * rise.x + inverse[1] * rise.y + inverse[2] * rise.z)  # inverse^T rise
    return v[0] + dr.dot(gradient, p - q0), gradient




@dr.syntax
def walk(data: TetData, o: mi.Point3f, d: mi.Vector3f, tet, t: mi.Float, t_end: mi.Float,
         rising: mi.Float | None, active: mi.Bool, steps: int):
    """Walk ``o + t d`` from ``t`` in tetrahedron ``tet`` on through the mesh until ``t_end``,
    the mesh boundary, or (``rising`` given) a neighbour in which ``rising * field``
    falls along the ray; ``(t, tet, normal, ok)``: where it stopped, the tetrahedron
    before that, the unit normal of the face it stopped on (zero at ``t_end``), and
    whether it stopped within ``steps`` tetrahedra. For silhouettes, where the
    piecewise-linear field along a ray peaks on a face; not watertight like
    :func:`intersect_tets` (a ray through an edge may take either side)."""
    t, tet = mi.Float(t), mi.UInt32(tet)
    normal = mi.Vector3f(0.0)
    going, ok = mi.Bool(active), mi.Bool(False)
    step = mi.UInt32(0)
    while going:
        _, q0, inverse = _frame(data, tet, going)
        start, rate = inverse @ mi.Vector3f(o - q0), inverse @ d
        weights = [1.0 - start.x - start.y - start.z, start.x, start.y, start.z]
        rates = [-rate.x - rate.y - rate.z, rate.x, rate.y, rate.z]
        rows = [-(inverse[0] + inverse[1] + inverse[2]), inverse[0], inverse[1], inverse[2]]
        t_exit, face, face_normal = mi.Float(dr.inf), mi.UInt32(0), mi.Vector3f(0.0)
        for k in range(4):  # the ray leaves where a falling barycentric weight reaches 0
            t_k = dr.select(rates[k] < 0, -weights[k] / rates[k], dr.inf)
            first = t_k < t_exit
            t_exit, face, face_normal = dr.select(first, t_k, t_exit), dr.select(first, k, face), \
                dr.select(first, mi.Vector3f(rows[k]), face_normal)
        at_end = going & (t_exit >= t_end)
        link = dr.gather(mi.Int32, data.neighbors, 4 * tet + face, going & ~at_end)
        next_tet = mi.UInt32(dr.maximum(link, 0)) >> 2
        on_face = going & ~at_end & (link < 0)
        if dr.hint(rising is not None, mode="scalar"):
            grad = mi.Vector3f(*(dr.gather(mi.Float, data.grads, 3 * next_tet + a, going & ~on_face) for a in range(3)))
            on_face |= going & ~at_end & (rising * dr.dot(grad, d) <= 0)
        t = dr.select(at_end, t_end, dr.select(going, t_exit, t))
        normal = dr.select(on_face, dr.normalize(face_normal), normal)
        ok |= at_end | on_face
        going &= ~(at_end | on_face)
        tet = dr.select(going, next_tet, tet)
        step += 1
        going &= step < steps
    return t, tet, normal, ok


@dataclass
class _Step:
    """What :func:`_tet_step` finds in one tetrahedron of the walk."""

    exit_face: mi.UInt32  # local face the ray leaves by (4: none pierced)
    t_exit: mi.Float  # t where it leaves ...
    f_exit: mi.Float  # ... and the field value there (minus iso)
    exit_ok: mi.Bool  # the exit weights are usable (not so when the ray lies in the face)
    t_entry: mi.Float  # t and field value at the entry face (for a fresh entry)
    f_entry: mi.Float
    entry_ok: mi.Bool  # the entry face is pierced from outside
    slope: mi.Float  # the tetrahedron's field along the ray: slope * t - lift
    lift: mi.Float


def _tet_step(data: TetData, o: mi.Point3f, d: mi.Vector3f, tet, entry, sigma, active) -> _Step:
    """Exit face, its t and field value for the ray walking through ``tet`` (direction ``sigma``),
    and the same for the entry face ``entry`` (for a fresh entry)."""
    ids = [dr.gather(mi.UInt32, data.tets, 4 * tet + k, active) for k in range(4)]
    rel = [vertex_position(data, ids[k], active) - o for k in range(4)]
    vals = [dr.gather(mi.Float, data.values, ids[k], active) - data.iso for k in range(4)]
    # Plücker side of the ray and each edge, the edge directed from the lower to the
    # higher global vertex index: identical in every tetrahedron that has the edge.
    # ``side`` is exact (it gives the barycentric weights); ``key`` breaks its ties
    # by a symbolic perturbation of the ray (origin by eps*E1, direction by delta*E2,
    # 1 >> eps >> delta): the sign of the first nonzero term of
    # det[d + delta E2, A - eps E1, B - eps E1], consistent across tetrahedra too,
    # so that rays along faces, edges and through vertices cross each face or not.
    side, key = [], []
    d_e1 = dr.cross(d, _E1)  # the perturbation terms as dot products with per-ray vectors
    for a, b in EDGES:
        lo_first = ids[a] < ids[b]
        p_lo = dr.select(lo_first, rel[a], rel[b])
        p_hi = dr.select(lo_first, rel[b], rel[a])
        edge = p_hi - p_lo
        moment = dr.cross(p_lo, p_hi)
        s0 = dr.dot(d, moment)
        s1 = -dr.dot(edge, d_e1)  # -det[d, E1, edge]
        s2 = dr.dot(_E2, moment)  # det[E2, A, B]
        s3 = -dr.dot(edge, _E2_E1)  # -det[E2, E1, edge]
        k = dr.select(s0 != 0, s0, dr.select(s1 != 0, s1, dr.select(s2 != 0, s2, s3)))
        orient = dr.select(lo_first, sigma, -sigma)
        side.append(s0 * orient)
        key.append(k * orient)
    grad = mi.Vector3f(*(dr.gather(mi.Float, data.grads, 3 * tet + a, active) for a in range(3)))
    slope = dr.dot(grad, d)
    # the tetrahedron's linear field along the ray, f = slope * t - lift: its root lift / slope
    # does not depend on how well the ray meets the faces (a face nearly parallel to the
    # ray makes its crossing point, and so the end values, ill-conditioned)
    lift = dr.dot(grad, rel[0]) - vals[0]

    # the exit face: the first pierced from inside that is not the entry; the entry face
    # must be pierced from outside (else Embree's triangle was not the ray's)
    exit_face = mi.UInt32(4)
    entry_ok = mi.Bool(False)
    for f in range(4):
        k = [key[e] * sgn for e, sgn in FACE_EDGES[f]]  # sides a->b, b->c, c->a
        pierced = (k[0] > 0) & (k[1] > 0) & (k[2] > 0)
        exit_face = dr.select(pierced & (entry != f) & (exit_face == 4), f, exit_face)
        entry_ok = dr.select(entry == f, (k[0] < 0) & (k[1] < 0) & (k[2] < 0), entry_ok)

    def point_on(face):
        """t and field value where the ray meets ``face`` (exact barycentric weights from the
        sides), and whether the weights are usable (not so when the ray lies in the face)."""
        corner = [[rel[v] for v in FACES[f]] for f in range(4)]
        value = [[vals[v] for v in FACES[f]] for f in range(4)]
        weight = [[side[e] * sgn for e, sgn in FACE_EDGES[f]] for f in range(4)]
        pick = [[None] * 3 for _ in range(3)]
        for slot in range(3):
            # weight of a: side b->c, of b: c->a, of c: a->b
            w = weight[3][(slot + 1) % 3]
            p, v = corner[3][slot], value[3][slot]
            for f in (2, 1, 0):
                take = face == f
                w = dr.select(take, weight[f][(slot + 1) % 3], w)
                p = dr.select(take, corner[f][slot], p)
                v = dr.select(take, value[f][slot], v)
            pick[slot] = (w, p, v)
        total = pick[0][0] + pick[1][0] + pick[2][0]
        q = (pick[0][1] * pick[0][0] + pick[1][1] * pick[1][0] + pick[2][1] * pick[2][0]) / total
        f_q = (pick[0][2] * pick[0][0] + pick[1][2] * pick[1][0] + pick[2][2] * pick[2][0]) / total
        return dr.dot(q, d) / dr.squared_norm(d), f_q, total != 0

    t_exit, f_exit, exit_ok = point_on(exit_face)
    t_entry, f_entry, _ = point_on(entry)  # all its weights have the other sign: the same point
    return _Step(exit_face, t_exit, f_exit, exit_ok, t_entry, f_entry, entry_ok, slope, lift)


def _crossing(t_a, f_a, t_b, f_b, lo, hi):
    """Root of the line through (t_a, f_a), (t_b, f_b) if its sign changes within [lo, hi]
    (``t_a``, ``t_b`` in either order)."""
    span = t_b - t_a
    slope = dr.select(span != 0, (f_b - f_a) / span, 0.0)
    t0 = fmin(fmax(t_a, lo), hi)
    t1 = fmin(fmax(t_b, lo), hi)
    g0 = f_a + slope * (t0 - t_a)
    g1 = f_a + slope * (t1 - t_a)
    g0 = dr.select(t0 == t_a, f_a, g0)
    g1 = dr.select(t1 == t_b, f_b, g1)
    changes = (g0 >= 0) != (g1 >= 0)
    root = t0 + (t1 - t0) * (g0 / (g0 - g1))
    root = fmin(fmax(root, fmin(t0, t1)), fmax(t0, t1))
    within = (fmax(t_a, t_b) >= lo) & (fmin(t_a, t_b) <= hi)
    return changes & within, root


@dr.syntax
def intersect_tets(data: TetData, o: mi.Point3f, d: mi.Vector3f, tmin: mi.Float, tmax: mi.Float,
                   active: mi.Bool, any_hit: bool = False) -> TetHit:
    """First crossing of the iso value along ``o + t d`` (mesh coordinates) with ``tmin <= t <= tmax``.

    ``any_hit=True`` (occlusion) stops at any crossing in range.
    """
    o, d = mi.Point3f(o), mi.Vector3f(d)
    tmin, tmax = mi.Float(tmin), mi.Float(tmax)
    active = mi.Bool(active) & (tmin <= tmax)
    if dr.hint(data.boundary is None, mode="scalar"):  # no active tetrahedron: nothing to hit
        # element-wise, not sized by dr.width: a frozen replay for another number of rays
        # reuses this recording, with any size it saw baked in
        return TetHit(dr.select(active, mi.Float(dr.inf), dr.inf), dr.select(active, mi.UInt32(0), 0))
    nudge = 2.0**-20 * (data.extent * dr.rcp(dr.norm(d)))  # a step past a face met at its own point
    # the query's jitter is along E1, the first-order term of the walk's symbolic
    # perturbation, so that Embree's triangle is mostly the one the walk expects
    jitter_o = (data.extent * 2.0**-22) * _E1

    # ---------------- Loop state ----------------
    tet = mi.Int32(-1)  # -1: find the next entry into the active region
    entry = mi.UInt32(4)  # local face the walk entered by (4: none)
    fresh = mi.Bool(False)  # entry values still to be taken from the entry face
    t_in, f_in = mi.Float(0.0), mi.Float(0.0)
    sigma = mi.Float(1.0)  # +1 walking forwards, -1 backwards to the origin
    t_query = mi.Float(tmin)  # the next entry query starts here
    last_code = mi.UInt32(_NONE)  # boundary triangle (4 * tet + face) the ray last met
    t_resume = mi.Float(0.0)  # where the forward walk resumes after a backward one
    best_t, best_tet = mi.Float(dr.inf), mi.UInt32(0)
    steps = mi.UInt32(0)
    tries = mi.UInt32(0)  # restarts with a jittered ray

    # (what the loop only reads stays out of its state: drjit would trace the body twice)
    while dr.hint(active, label="intersect_tets", exclude=[data, nudge, tmax, tmin]):
        # -- Stage 1: entry query against the active region's boundary --------
        querying = active & (tet < 0)
        if dr.hint(querying, exclude=[data, nudge, tmax, tmin]):
            # Embree is not watertight at edges and vertices: the query ray is moved by a
            # tiny jitter (the walk then checks that its triangle is the right one). It is
            # unbounded: an origin inside the active region is only recognised by the
            # triangle it meets from behind, which may lie beyond tmax.
            ray = mi.Ray3f(o + t_query * d + jitter_o, d)
            pi = data.boundary.ray_intersect_preliminary(ray, coherent=False, active=querying)
            found = querying & pi.is_valid()
            code = dr.gather(mi.UInt32, data.face_tet, pi.prim_index, found)
            # the triangle just left, met again at the point it was left by: step past it
            again = found & (code == last_code)
            t_query[again] = t_query + dr.maximum(pi.t, 0.0) + nudge * (1.0 + dr.abs(t_query))
            active[querying & ~found] = False
            hit = found & ~again
            from_behind = _faces_away(data, code, d, hit)
            t_face = t_query + pi.t
            # entering beyond tmax: nothing in range
            active[hit & ~from_behind & (t_face > tmax)] = False
            hit &= active
            tet[hit] = mi.Int32(code >> 2)
            entry[hit] = code & 3
            fresh[hit] = True
            last_code[hit] = code
            # met from behind: the origin is inside the active region; walk back to it
            sigma[hit] = dr.select(from_behind, -1.0, 1.0)
            t_resume[hit & from_behind] = t_face

        # -- Stage 2: one tetrahedron of the walk --------------------------------
        walking = active & (tet >= 0) & ~querying
        if dr.hint(walking, exclude=[data, nudge, tmax, tmin]):
            current = mi.UInt32(tet)
            step = _tet_step(data, o, d, current, entry, sigma, walking)
            exit_face, t_x, f_x = step.exit_face, step.t_exit, step.f_exit
            # Embree's triangle at an edge or vertex need not be the one the (perturbed)
            # ray enters by: then the ray is moved by a tiny jitter, which makes it
            # generic, and traced again from the start
            restart = walking & fresh & ~step.entry_ok & (tries < 3)
            tries[restart] += 1
            o[restart] = o + (data.extent * 2.0**-18 * mi.Float(tries)) * _E1
            d[restart] = d + dr.norm(d) * (2.0**-18 * mi.Float(tries)) * _E2
            tet[restart] = -1
            t_query[restart] = tmin
            last_code[restart] = _NONE
            sigma[restart] = 1.0
            best_t[restart] = dr.inf
            walking &= ~restart
            # a fresh entry through a face the ray lies in: its t is the query's
            t_in[walking & fresh] = dr.select(dr.isfinite(step.t_entry), step.t_entry, t_in)
            f_in[walking & fresh] = dr.select(dr.isfinite(step.f_entry), step.f_entry, f_in)
            fresh[walking] = False
            # the ray lies in the exit face (exact weights vanish): the segment ends where
            # it leaves the face's plane, here no further than the entry; the field follows
            # the tetrahedron's gradient
            t_x = dr.select(step.exit_ok, t_x, t_in)
            f_x = dr.select(step.exit_ok, f_x, f_in + (t_x - t_in) * step.slope)
            stuck = walking & (exit_face == 4)  # no face pierced (cannot happen with the perturbation)
            ok, root = _crossing(t_in, f_in, t_x, f_x, tmin, tmax)
            ok &= walking & ~stuck
            # where the end values say there is a crossing, place it by the field itself,
            # within the segment (and the ray's range)
            direct = step.lift / step.slope
            seg_lo = fmax(fmin(t_in, t_x), tmin)
            seg_hi = fmin(fmax(t_in, t_x), tmax)
            root = dr.select(dr.isfinite(direct), fmin(fmax(direct, seg_lo), seg_hi), root)
            forward = sigma > 0
            # forwards the first crossing ends the ray; backwards, the one nearest the origin is kept
            take = ok & (forward | (root < best_t))
            best_t[take] = root
            best_tet[take] = current
            if dr.hint(any_hit, mode="scalar"):
                done = ok
            else:
                done = ok & forward
            active[done] = False
            beyond = dr.select(forward, t_x > tmax, t_x < tmin)
            # the next tetrahedron, if the walk stays in the active region
            code = dr.gather(mi.Int32, data.neighbors, 4 * current + dr.minimum(exit_face, 3), walking & ~stuck)
            nb_active = (code >= 0) & (dr.gather(mi.UInt32, data.active, mi.UInt32(code >> 2),
                                                 walking & (code >= 0)) != 0)
            go_on = walking & ~done & ~stuck & ~beyond & nb_active
            tet[go_on] = code >> 2
            entry[go_on] = mi.UInt32(code & 3)
            t_in[go_on] = t_x
            f_in[go_on] = f_x
            # Leaving the active region. Forwards: query again from the exit point
            # (whose triangle is this tetrahedron's exit face). Backwards: the origin is
            # reached, so a kept crossing is the first one; else resume forwards from
            # the triangle first met from behind.
            left = walking & ~done & ~go_on
            back_end = left & ~forward
            active[back_end & (best_t < dr.inf)] = False
            active[left & forward & beyond] = False
            t_query[left & forward] = dr.select(stuck, t_in + nudge * (1.0 + dr.abs(t_in)), t_x)
            last_code[left & forward] = dr.select(stuck, _NONE, 4 * current + exit_face)
            t_query[back_end] = t_resume
            sigma[left] = 1.0
            tet[left] = -1

        steps += 1
        active &= steps < MAX_STEPS

    return TetHit(best_t, best_tet)


def _faces_away(data: TetData, code, d, active) -> mi.Bool:
    """Does the ray meet this boundary triangle from behind (moving out of its active tetrahedron)?"""
    tet, face = code >> 2, code & 3
    ids = [dr.gather(mi.UInt32, data.tets, 4 * tet + k, active) for k in range(4)]
    normal = mi.Vector3f(0.0)
    for f, (a, b, c) in enumerate(FACES):
        pa, pb, pc = (vertex_position(data, ids[k], active) for k in (a, b, c))
        normal = dr.select(face == f, dr.cross(pb - pa, pc - pa), normal)
    return dr.dot(normal, d) > 0
