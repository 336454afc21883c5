"""Primary visibility of isosurface silhouettes: the boundary term of ``iso_prb_projective``.

A pixel's value is ``I = int k(u - c) L(u) du / K`` over image positions ``u``
(``k`` the reconstruction filter, ``K`` its integral over the sampled domain).
Where the surface seen at ``u`` changes abruptly, at a silhouette of an
isosurface, moving the surface adds the boundary integral

    dI/dtheta += int_silhouette k(u - c) / K * (L_in - L_out) * V dl,

with ``V`` the silhouette's speed along its image-space normal. Mitsuba's
projective sampling cannot find these silhouettes (its ray tracer does not
see the shapes), so they are found in the image:

* **Edge sampling on a shifted lattice.** Each pass traces camera rays on the
  pixel lattice shifted by a uniform random offset. Along every lattice edge
  whose two ends see different things -- another shape, or the same
  isosurface at a clearly different depth (self-occlusion) -- where the
  nearer end sees an isosurface, the crossing is found by bisection (full
  traces). A curve element ``dl`` with unit normal ``n`` meets lattice edges
  ``(|n_x| + |n_y|) dl`` times on average, so weighting a crossing by
  ``1 / (|n_x| + |n_y|)`` makes the sum an unbiased estimate of the
  integral (curves meeting an edge twice, features below a pixel, are missed).
* **Speed by implicit differentiation.** Near a silhouette, ``G(u) = max_t
  sign * (f - iso)`` along the camera ray through ``u`` (the shape's
  :meth:`~mitsuba_trilinear.plugins.base.IsosurfaceShape.silhouette_point`)
  is positive where the ray hits and 0 on the silhouette, so ``V = dG/dtheta /
  |grad_u G|``. By the envelope theorem ``dG/dtheta`` is the derivative of
  ``sign * (f - iso)`` at the fixed maximiser ``x*`` -- held on its plane
  where ``x*`` sits on a crease (cell face, cut, mesh face), which the
  placement moves -- and ``grad_u G`` the field gradient times the motion of
  ``x*`` as ``u`` moves (within that plane).
* **Radiance difference.** One path sample on each side of the crossing.

The derivative is spliced into the AD graph as ``(Gdot - detach(Gdot))``
times detached factors and splatted into an image (Mitsuba's ``render_ad``
contract). Indirect visibility (shadows, reflections of isosurface
silhouettes) is not covered.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from . import common
from ..base import iso_shapes

#: Lattice spacing in pixels.
LATTICE_STEP = 1.0
#: Bisection steps per lattice edge (the crossing to 2**-12 pixel).
BISECTIONS = 12
#: Rounds of bisection: the first on lattice edges, the next on the parts of an edge beside its crossings.
ROUNDS = 2
#: Relative depth difference of two ends on one isosurface that counts as an occlusion edge.
DEPTH_JUMP = 0.02
#: A crossing counts if the ray on its near side is within this many pixels (by G) of the silhouette.
CROSSING_TOLERANCE = 0.01
#: Cameras whose rays the lattice can place (pinhole or parallel: a ray per image point).
CAMERAS = ("PerspectiveCamera", "OrthographicCamera")


class ImageSpace:
    """Camera rays and projection of ``sensor``, in crop pixel coordinates ``u`` (``(0, 0)``:
    the crop window's corner), and the film's filter normalisation."""

    def __init__(self, sensor: mi.Sensor, plugin: str):
        kind = repr(sensor).split("[", 1)[0].strip()
        if kind not in CAMERAS:
            raise ValueError(f"{plugin}: isosurface silhouettes need a perspective or orthographic sensor, "
                             f"got {kind} (thin lens and other sensors are not supported)")
        film = sensor.film()
        self.sensor, self.film = sensor, film
        self.size = mi.ScalarVector2f(film.crop_size())
        border = film.rfilter().border_size() if film.sample_border() else 0
        self.lo = mi.ScalarVector2f(-border)  # the sampled domain: the crop window and its border
        self.span = mi.ScalarVector2i(film.crop_size()) + 2 * border
        # world -> crop pixels (homogeneous): the sensor's projection to [0, 1]^2, scaled
        m = np.array(sensor.projection_transform().matrix @ sensor.world_transform().inverse().matrix).reshape(4, 4)
        m[0] *= self.size.x
        m[1] *= self.size.y
        self.to_pixel = [[float(v) for v in row] for row in m]
        self.norm = self._normalisation()

    def ray(self, u: mi.Point2f, active=True, wavelength=0.0) -> tuple[mi.Ray3f, mi.Spectrum]:
        ray, weight = self.sensor.sample_ray(self.sensor.shutter_open(), wavelength, mi.Point2f(u / self.size),
                                             mi.Point2f(0.5), active)
        return mi.Ray3f(ray), weight

    def jacobian(self, x: mi.Point3f) -> tuple[mi.Vector3f, mi.Vector3f]:
        """Rows of d u / d x (pixels per world unit) at world points ``x``."""
        a = self.to_pixel
        h = [a[r][0] * x.x + a[r][1] * x.y + a[r][2] * x.z + a[r][3] for r in range(4)]
        w = dr.rcp(h[3])
        return tuple(mi.Vector3f(*((a[r][c] - h[r] * w * a[3][c]) * w for c in range(3))) for r in (0, 1))

    def inside(self, u: mi.Point2f) -> mi.Bool:
        hi = self.lo + mi.ScalarVector2f(self.span)
        return (u.x >= self.lo.x) & (u.x <= hi.x) & (u.y >= self.lo.y) & (u.y <= hi.y)

    def _normalisation(self) -> mi.TensorXf:
        """Per pixel ``1 / int_domain k(u - c) du`` (separable filter), as the image's shape."""
        rfilter = self.film.rfilter()
        radius = rfilter.radius()
        xs = np.linspace(-radius, radius, 8001)
        k = np.array(rfilter.eval(mi.Float(xs.astype(np.float32))), dtype=np.float64)
        cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * np.diff(xs))])

        def axis(n: int, lo: float, span: int) -> np.ndarray:
            c = np.arange(n) + 0.5
            return np.interp(lo + span - c, xs, cumulative) - np.interp(lo - c, xs, cumulative)

        w, h = (int(v) for v in self.film.crop_size())
        per_pixel = 1.0 / np.outer(axis(h, self.lo.y, self.span.y), axis(w, self.lo.x, self.span.x))
        channels = self.film.base_channels_count()
        return mi.TensorXf(np.repeat(per_pixel[..., None], channels, axis=2).astype(np.float32))


def _first_hit(scene, shapes, ray, active=True) -> tuple[mi.UInt32, mi.Float]:
    """What ``ray`` sees, and its t: 0 (scene geometry or nothing), or for isosurface ``k``
    ``2 k + 2`` where the ray crosses it downwards (the field falls along the ray),
    ``2 k + 3`` upwards. (The side tells an outer wall from an inner one seen through a
    cut, which may come close in depth.)"""
    hit = common.intersect_preliminary(scene, shapes, ray, active)
    t = dr.select(hit.scene.is_valid(), hit.scene.t, dr.inf)
    seen = mi.UInt32(0)
    for k, (shape, shape_hit) in enumerate(zip(shapes, hit.shapes)):
        mine = hit.winner == k + 1
        o, d = shape._kernel_ray(ray)
        _, gradient = shape._field(shape_hit, dr.fma(d, shape_hit.t, o), mine)
        seen = dr.select(mine, 2 * k + dr.select(dr.dot(gradient, d) > 0, 3, 2), seen)
        t = dr.select(mine, shape_hit.t, t)
    return seen, t


def _lattice(image: ImageSpace, sampler: mi.Sampler, passes: int) -> tuple[mi.Point2f, int, int]:
    """Lattice points of all passes, pass-major, and the lattice width and height. Each pass's
    lattice is shifted by its own uniform offset and reaches one step past the domain on
    the low side, so that its edges cover the domain."""
    h = LATTICE_STEP
    nx, ny = int(np.ceil(image.span.x / h)) + 2, int(np.ceil(image.span.y / h)) + 2
    shift = sampler.next_2d()  # one per pass
    index = dr.arange(mi.UInt32, passes * nx * ny)
    p = index // (nx * ny)
    r = index - p * (nx * ny)
    iy = r // nx
    u = (mi.Point2f(mi.Float(r - iy * nx), mi.Float(iy)) + dr.gather(mi.Point2f, shift, p) - 1.0) * h + image.lo
    return u, nx, ny


def _edges(passes: int, nx: int, ny: int) -> tuple[mi.UInt32, mi.UInt32]:
    """End points (lattice indices) of all horizontal, then all vertical, lattice edges."""
    n_h = passes * (nx - 1) * ny
    e = dr.arange(mi.UInt32, n_h + passes * nx * (ny - 1))
    horizontal = e < n_h
    row = dr.select(horizontal, nx - 1, nx)  # edges per row
    per_pass = dr.select(horizontal, (nx - 1) * ny, nx * (ny - 1))
    local = dr.select(horizontal, e, e - n_h)
    p = local // per_pass
    r = local - p * per_pass
    j = r // row
    a = p * (nx * ny) + j * nx + (r - j * row)
    return a, a + dr.select(horizontal, 1, nx)


def _bisect(image, scene, shapes, u_near, u_far, w_near, t_near, w_far, t_far):
    """Shrink each edge ``[u_near, u_far]`` to its crossing; the near end keeps seeing what it saw
    (the same shape, on the near side of the depth jump when both ends see one shape)."""

    def step(i, u_near, t_near, u_far, w_far, t_far):
        u_mid = 0.5 * (u_near + u_far)
        w_mid, t_mid = _first_hit(scene, shapes, image.ray(u_mid)[0])
        near = (w_mid == w_near) & ((w_near != w_far) | (t_mid < 0.5 * (t_near + t_far)))
        return (i + 1, dr.select(near, u_mid, u_near), dr.select(near, t_mid, t_near), dr.select(near, u_far, u_mid),
                dr.select(near, w_far, w_mid), dr.select(near, t_far, t_mid))

    # (an explicit loop state: its order fixes the kernel, which is then compiled once)
    state = (mi.UInt32(0), mi.Point2f(u_near), mi.Float(t_near), mi.Point2f(u_far), mi.UInt32(w_far), mi.Float(t_far))
    out = dr.while_loop(state, lambda i, *_: i < BISECTIONS, step)[1:]
    dr.eval(out)  # all in one kernel (gathering from each alone would trace the loop anew)
    return out


@dataclass
class _Pairs:
    """Pairs of image points (``a``, ``b``: lattice edges, the two sides of crossings, ...) and
    what each sees (:func:`_first_hit`)."""

    u_a: mi.Point2f
    w_a: mi.UInt32
    t_a: mi.Float
    u_b: mi.Point2f
    w_b: mi.UInt32
    t_b: mi.Float

    def __post_init__(self):
        dr.eval(*vars(self).values())  # together: the fields are gathered from one by one

    def take(self, index: mi.UInt32) -> "_Pairs":
        return _Pairs(*(dr.gather(type(v), v, index) for v in vars(self).values()))

    def join(self, other: "_Pairs") -> "_Pairs":
        """Both sets of pairs, this one's first."""
        n = dr.width(self.u_a)
        lane = dr.arange(mi.UInt32, n + dr.width(other.u_a))
        first, split = lane < dr.opaque(mi.UInt32, n), lane - dr.opaque(mi.UInt32, n)
        return _Pairs(*(dr.select(first, dr.gather(type(x), x, lane, first), dr.gather(type(y), y, split, ~first))
                        for x, y in zip(vars(self).values(), vars(other).values())))


def _crossings(image, scene, shapes, pairs: _Pairs) -> tuple[_Pairs | None, _Pairs | None]:
    """Bisect the pairs whose ends see different things (another shape, or one isosurface at
    clearly different depths) and whose nearer end sees an isosurface. Returns the
    crossings (``a``: the near side) and the rest of those pairs on either side of
    them, which may hold more crossings (two silhouettes within a pixel)."""
    a_near = pairs.t_a <= pairs.t_b
    jump = dr.abs(pairs.t_a - pairs.t_b) > DEPTH_JUMP * dr.minimum(pairs.t_a, pairs.t_b)
    index = dr.compress((dr.select(a_near, pairs.w_a, pairs.w_b) != 0) & ((pairs.w_a != pairs.w_b) | jump))
    if dr.width(index) == 0:
        return None, None
    p, a_near = pairs.take(index), dr.gather(mi.Bool, a_near, index)
    near = (dr.select(a_near, p.u_a, p.u_b), dr.select(a_near, p.w_a, p.w_b), dr.select(a_near, p.t_a, p.t_b))
    far = (dr.select(a_near, p.u_b, p.u_a), dr.select(a_near, p.w_b, p.w_a), dr.select(a_near, p.t_b, p.t_a))
    u_n, t_n, u_f, w_f, t_f = _bisect(image, scene, shapes, near[0], far[0], near[1], near[2], far[1], far[2])
    rest = _Pairs(*near, u_n, near[1], t_n).join(_Pairs(u_f, w_f, t_f, *far))
    return _Pairs(u_n, near[1], t_n, u_f, w_f, t_f), rest


def _perpendicular_inverse(d: mi.Vector3f, px: mi.Vector3f, py: mi.Vector3f) -> tuple[mi.Vector3f, mi.Vector3f]:
    """World displacements perpendicular to ``d`` that move the image point by one pixel in x, in y
    (``[e1 e2] (P [e1 e2])^-1`` with ``P`` the projection's Jacobian)."""
    e1, e2 = mi.coordinate_system(dr.normalize(d))
    a, b, c, e = dr.dot(px, e1), dr.dot(px, e2), dr.dot(py, e1), dr.dot(py, e2)
    inv_det = dr.rcp(a * e - b * c)
    return (e1 * e - e2 * c) * inv_det, (e2 * a - e1 * b) * inv_det


def _speed(shape, ray: mi.Ray3f, hit, image: ImageSpace, active: mi.Bool) -> tuple[mi.Float, mi.Bool]:
    """``Gdot / (|dG/du_x| + |dG/du_y|)`` of the silhouette next to ``ray`` (which hits ``shape``
    at ``hit``): the crossing's weighted normal speed, AD-attached to the shape's parameters
    with primal value 0; and whether the crossing counts."""
    sp = shape.silhouette_point(ray, hit, active)
    x = ray(sp.t)
    mx, my = _perpendicular_inverse(ray.d, *image.jacobian(x))
    mx, my, d = shape.kernel_vector(mx), shape.kernel_vector(my), shape.kernel_vector(ray.d)
    # held on a plane (normal a): x* slides along the ray to stay on it
    along = dr.dot(sp.normal, d)
    held = dr.abs(along) > 1e-6 * dr.norm(d)
    slide = dr.select(held, d / dr.select(held, along, 1.0), 0.0)
    gx = sp.sign * dr.dot(sp.gradient, mx - slide * dr.dot(sp.normal, mx))
    gy = sp.sign * dr.dot(sp.gradient, my - slide * dr.dot(sp.normal, my))
    g_norm = dr.sqrt(gx * gx + gy * gy)
    counts = sp.valid & (g_norm > 0) & dr.isfinite(g_norm) & (dr.abs(sp.value) <= CROSSING_TOLERANCE * g_norm)
    scale = dr.select(counts, LATTICE_STEP * dr.rcp(dr.abs(gx) + dr.abs(gy)), 0.0)
    with dr.resume_grad():
        q = shape._kernel_to_world().inverse() @ x  # x* carried by the placement
        q = q - slide * dr.dot(sp.normal, q - dr.detach(q))
        g, _ = shape._field(sp.hit, q, counts)
        speed = sp.sign * (g - dr.detach(g)) * scale
    return speed, counts


def silhouette_image(integrator, scene: mi.Scene, sensor: mi.Sensor, seed, passes: int) -> mi.TensorXf | None:
    """The boundary term of the isosurfaces' primary silhouettes over ``passes`` lattice passes:
    an image attached to the shapes' parameters (primal 0), or ``None`` if no isosurface
    parameter tracks derivatives."""
    shapes = iso_shapes(scene)
    if not any(shape._moving_params() for shape in shapes):
        return None
    for shape in shapes:  # the silhouette points are searched for next to the hits
        shape.prepare_field_near_surface()
    with dr.suspend_grad():
        image = ImageSpace(sensor, integrator.PLUGIN)
        sampler = mi.load_dict({"type": "independent"})
        # (Opaque numbers, so that new seeds and crossing counts reuse the compiled kernels.)
        seed = int(dr.slice(mi.UInt32(seed))) if not isinstance(seed, int) else seed
        sampler.seed(dr.opaque(mi.UInt32, (seed ^ 0x5EED1A77) & 0xFFFFFFFF), passes)
        u, nx, ny = _lattice(image, sampler, passes)
        winner, t = _first_hit(scene, shapes, image.ray(u)[0])
        dr.eval(winner, t)
        a, b = _edges(passes, nx, ny)
        pairs = _Pairs(dr.gather(mi.Point2f, u, a), dr.gather(mi.UInt32, winner, a), dr.gather(mi.Float, t, a),
                       dr.gather(mi.Point2f, u, b), dr.gather(mi.UInt32, winner, b), dr.gather(mi.Float, t, b))
        found = None
        for _ in range(ROUNDS):
            crossings, pairs = _crossings(image, scene, shapes, pairs)
            if crossings is None:
                break
            found = crossings if found is None else found.join(crossings)
        if found is None:
            return None

        # Each crossing's speed, from the silhouette next to its near side.
        ray = image.ray(found.u_a)[0]
        hit = common.intersect_preliminary(scene, shapes, ray)
        inside = image.inside(0.5 * (found.u_a + found.u_b))
        speed, counted = mi.Float(0.0), mi.Bool(False)
        for k, shape in enumerate(shapes):
            mine = inside & (hit.winner == k + 1) & (found.w_a >> 1 == k + 1)
            speed_k, counts_k = _speed(shape, ray, hit.shapes[k], image, mine)
            with dr.resume_grad():
                speed = dr.select(counts_k, speed_k, speed)
            counted |= counts_k
        dr.eval(speed, counted)
        index = dr.compress(counted)
        n = dr.width(index)
        if n == 0:
            return None
        with dr.resume_grad():
            speed = dr.gather(mi.Float, speed, index)
        u_near, u_far = dr.gather(mi.Point2f, found.u_a, index), dr.gather(mi.Point2f, found.u_b, index)

        # Radiance on both sides: one path each (near sides in lanes [0, n), far sides after),
        # at the same wavelengths.
        sampler.seed(dr.opaque(mi.UInt32, (seed ^ 0x0DD5EED5) & 0xFFFFFFFF), n)
        wavelength = sampler.next_1d() if mi.is_spectral else mi.Float(0.0)
        count = dr.opaque(mi.UInt32, n)
        lane = dr.arange(mi.UInt32, 2 * n)
        first = lane < count
        pair = dr.select(first, lane, lane - count)
        rays, ray_weight = image.ray(dr.select(first, dr.gather(mi.Point2f, u_near, pair), dr.gather(mi.Point2f, u_far, pair)),
                                     wavelength=dr.gather(mi.Float, wavelength, pair))
        sampler.seed(dr.opaque(mi.UInt32, (seed ^ 0x0DD5EED6) & 0xFFFFFFFF), 2 * n)
        radiance, _, _, _ = integrator.sample(dr.ADMode.Primal, scene, sampler, rays, depth=0, active=mi.Bool(True))
        radiance = ray_weight * radiance
        index = dr.arange(mi.UInt32, n)
        delta = dr.gather(mi.Spectrum, radiance, index) - dr.gather(mi.Spectrum, radiance, index + count)

        film = sensor.film()
        film.prepare(integrator.aov_names())
        block = film.create_block(normalize=False)  # the filter's own values: divided by its integral below
        with dr.resume_grad():
            block.put(pos=0.5 * (u_near + u_far) + mi.ScalarVector2f(film.crop_offset()),
                      wavelengths=dr.gather(type(rays.wavelengths), rays.wavelengths, index),
                      value=delta * speed * (1.0 / passes), weight=0.0, alpha=1.0)
            film.put_block(block)
            return film.develop() * image.norm
