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

import drjit as dr
import mitsuba as mi
import numpy as np

from . import common
from ..base import iso_shapes

#: Bisection steps per lattice edge (the crossing to 2**-12 pixel).
BISECTIONS = 12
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
        m = np.array((sensor.projection_transform().matrix @ sensor.world_transform().inverse().matrix))
        m = m.reshape(4, 4) if m.size == 16 else m[..., 0]
        m[0] *= self.size.x
        m[1] *= self.size.y
        self.to_pixel = [[float(v) for v in row] for row in m]
        self.norm = self._normalisation()

    def ray(self, u: mi.Point2f, active=True) -> tuple[mi.Ray3f, mi.Spectrum]:
        ray, weight = self.sensor.sample_ray(self.sensor.shutter_open(), 0.0, mi.Point2f(u / self.size),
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
    """What ``ray`` sees: 0 (scene geometry or nothing) or ``k + 1`` (isosurface ``k``), and its t."""
    hit = common.intersect_preliminary(scene, shapes, ray, active)
    t = dr.select(hit.scene.is_valid(), hit.scene.t, dr.inf)
    for k, shape_hit in enumerate(hit.shapes):
        t = dr.select(hit.winner == k + 1, shape_hit.t, t)
    return hit.winner, t


def _lattice(image: ImageSpace, sampler: mi.Sampler, passes: int) -> tuple[mi.Point2f, int, int]:
    """Lattice points of all passes, pass-major, and the lattice width and height. Each pass's
    lattice is shifted by its own uniform offset and reaches one step past the domain on
    the low side, so that its edges cover the domain."""
    nx, ny = int(image.span.x) + 2, int(image.span.y) + 2
    shift = sampler.next_2d()  # one per pass
    index = dr.arange(mi.UInt32, passes * nx * ny)
    p = index // (nx * ny)
    r = index - p * (nx * ny)
    iy = r // nx
    u = mi.Point2f(mi.Float(r - iy * nx), mi.Float(iy)) + dr.gather(mi.Point2f, shift, p) + (image.lo - 1.0)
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


@dr.syntax
def _bisect(image, scene, shapes, u_near, u_far, w_near, t_near, w_far, t_far):
    """Shrink each edge ``[u_near, u_far]`` to its crossing; the near end keeps seeing what it saw
    (the same shape, on the near side of the depth jump when both ends see one shape)."""
    step = mi.UInt32(0)
    while step < BISECTIONS:
        u_mid = 0.5 * (u_near + u_far)
        w_mid, t_mid = _first_hit(scene, shapes, image.ray(u_mid)[0])
        near = (w_mid == w_near) & ((w_near != w_far) | (t_mid < 0.5 * (t_near + t_far)))
        u_near, t_near = dr.select(near, u_mid, u_near), dr.select(near, t_mid, t_near)
        u_far, t_far, w_far = dr.select(near, u_far, u_mid), dr.select(near, t_far, t_mid), dr.select(near, w_far, w_mid)
        step += 1
    return u_near, u_far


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
    scale = dr.select(counts, dr.rcp(dr.abs(gx) + dr.abs(gy)), 0.0)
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
    with dr.suspend_grad():
        image = ImageSpace(sensor, integrator.PLUGIN)
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(mi.UInt32(seed) ^ 0x5EED1A77, passes)
        u, nx, ny = _lattice(image, sampler, passes)
        winner, t = _first_hit(scene, shapes, image.ray(u)[0])
        a, b = _edges(passes, nx, ny)
        w_a, w_b = dr.gather(mi.UInt32, winner, a), dr.gather(mi.UInt32, winner, b)
        t_a, t_b = dr.gather(mi.Float, t, a), dr.gather(mi.Float, t, b)
        a_near = t_a <= t_b
        w_near = dr.select(a_near, w_a, w_b)
        jump = dr.abs(t_a - t_b) > DEPTH_JUMP * dr.minimum(t_a, t_b)
        chosen = dr.compress((w_near != 0) & ((w_a != w_b) | jump))
        n = dr.width(chosen)
        if n == 0:
            return None
        a, b, a_near = (dr.gather(type(v), v, chosen) for v in (a, b, a_near))
        near, far = dr.select(a_near, a, b), dr.select(a_near, b, a)
        u_near, u_far = _bisect(image, scene, shapes, dr.gather(mi.Point2f, u, near), dr.gather(mi.Point2f, u, far),
                                dr.gather(mi.UInt32, winner, near), dr.gather(mi.Float, t, near),
                                dr.gather(mi.UInt32, winner, far), dr.gather(mi.Float, t, far))
        u_cross = 0.5 * (u_near + u_far)

        # Radiance on both sides: one path each (near ends in lanes [0, n), far ends after).
        lane = dr.arange(mi.UInt32, 2 * n)
        first = lane < n
        ends = dr.select(first, dr.gather(mi.Point2f, u_near, lane, first), dr.gather(mi.Point2f, u_far, lane - n, ~first))
        rays, ray_weight = image.ray(ends)
        sampler.seed(mi.UInt32(seed) ^ 0x0DD5EED5, 2 * n)
        radiance, _, _, _ = integrator.sample(dr.ADMode.Primal, scene, sampler, rays, depth=0, active=mi.Bool(True))
        radiance = ray_weight * radiance
        index = dr.arange(mi.UInt32, n)
        delta = dr.gather(mi.Spectrum, radiance, index) - dr.gather(mi.Spectrum, radiance, index + n)

        ray = image.ray(u_near)[0]
        hit = common.intersect_preliminary(scene, shapes, ray)
        speed, counts = mi.Float(0.0), image.inside(u_cross)
        inside = mi.Bool(counts)
        counted = mi.Bool(False)
        for k, shape in enumerate(shapes):
            mine = inside & (hit.winner == k + 1)
            speed_k, counts_k = _speed(shape, ray, hit.shapes[k], image, mine)
            with dr.resume_grad():
                speed = dr.select(counts_k, speed_k, speed)
            counted |= counts_k

        film = sensor.film()
        film.prepare(integrator.aov_names())
        block = film.create_block(normalize=False)  # the filter's own values: divided by its integral below
        with dr.resume_grad():
            block.put(pos=u_cross + mi.ScalarVector2f(film.crop_offset()), wavelengths=ray.wavelengths,
                      value=delta * speed * (1.0 / passes), weight=0.0, alpha=1.0, active=counted)
            film.put_block(block)
            return film.develop() * image.norm
