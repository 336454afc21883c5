"""External baselines traced by Mitsuba itself, on the same rays as the methods.

* ``sdfgrid``: Mitsuba's built-in SDF-grid shape, fed ``values - iso`` as its
  grid (``mi.TensorXf`` ``[z, y, x, 1]``; object space ``[0, 1]^3`` is the
  grid box, placed by ``translate(offset) @ scale(extent)`` like the
  ``trilinear`` shape). It also interpolates trilinearly, so the reference
  surface is the same.
* ``mesh``: a marching-cubes mesh (``skimage.measure.marching_cubes``, the
  Lewiner variant, or ``lorensen`` for the classic case table) of the samples
  at the iso value, vertices mapped to world space, loaded as an ``mi.Mesh``
  and intersected by Mitsuba/Embree. It approximates the trilinear surface by
  triangles (and may join or split it differently in ambiguous cells).

Both are intersected with ``scene.ray_intersect_preliminary``. A baseline's
``setup_s`` is extraction plus scene build (BVH); ``memory_bytes`` is what it
holds beyond one float32 copy of the samples: 0 for ``sdfgrid`` (its grid
*is* that copy, but it must be rebuilt for each iso value), vertex and index
buffers for the mesh (Embree's BVH is not counted).
"""

from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi
import numpy as np

T = mi.ScalarTransform4f


class BaselineUnavailable(RuntimeError):
    pass


class Baseline:
    """A Mitsuba scene with one shape; ``trace`` runs ``ray_intersect_preliminary``."""

    name = "baseline"

    def __init__(self, scene, setup_s: float, memory_bytes: int, info: dict):
        self.scene = scene
        self.setup_s = setup_s
        self.memory_bytes = memory_bytes
        self.info = info

    @staticmethod
    def make_rays(o, d, tmin, tmax):
        """Mitsuba rays (no tmin in Mitsuba 3: the origin is moved to ``o + tmin d``)."""
        o = np.asarray(o, np.float64)
        d = np.asarray(d, np.float64)
        tmin = np.broadcast_to(np.asarray(tmin, np.float64), (o.shape[0],))
        tmax = np.broadcast_to(np.asarray(tmax, np.float64), (o.shape[0],))
        shift = np.where(np.isfinite(tmin), tmin, 0.0)
        start = (o + shift[:, None] * d).astype(np.float32)
        span = np.minimum(tmax - shift, np.finfo(np.float32).max).astype(np.float32)
        d32 = d.astype(np.float32)
        ray = mi.Ray3f(
            mi.Point3f(*(mi.Float(start[:, a]) for a in range(3))),
            mi.Vector3f(*(mi.Float(d32[:, a]) for a in range(3))),
        )
        ray.maxt = mi.Float(span)
        return ray, shift

    def trace(self, ray, coherent: bool = False):
        pi = self.scene.ray_intersect_preliminary(ray, coherent=coherent)
        return pi, (pi.t, pi.prim_index, pi.prim_uv)

    @staticmethod
    def hit_t(pi, shift) -> np.ndarray:
        t = np.array(pi.t, dtype=np.float64)
        t = np.where(np.isfinite(t) & (t < 1e30), t + shift, np.inf)
        return t


def _to_world(vol) -> mi.ScalarTransform4f:
    nz, ny, nx = vol.values.shape
    extent = (np.array([nx, ny, nz]) - 1) * np.asarray(vol.spacing, dtype=np.float64)
    return T().translate([float(x) for x in vol.offset]) @ T().scale([float(x) for x in extent])


def sdfgrid(vol) -> Baseline:
    grid = (vol.values.astype(np.float64) - float(np.float32(vol.iso))).astype(np.float32)
    start = time.perf_counter()
    scene = mi.load_dict({
        "type": "scene",
        "sdf": {"type": "sdfgrid", "grid": mi.TensorXf(grid[..., None]), "to_world": _to_world(vol)},
    })
    dr.eval()
    dr.sync_thread()
    setup = time.perf_counter() - start
    b = Baseline(scene, setup, 0, {})
    b.name = "sdfgrid"
    return b


def mesh(vol, variant: str = "lewiner") -> Baseline:
    try:
        from skimage import measure
    except ImportError:
        raise BaselineUnavailable("scikit-image is not installed (pip install \"mitsuba-trilinear[bench]\")") from None
    values = np.where(np.isfinite(vol.values), vol.values, -np.inf if vol.iso > 0 else np.inf)
    start = time.perf_counter()
    try:
        verts, faces, _, _ = measure.marching_cubes(values.astype(np.float32), float(vol.iso), method=variant)
    except (ValueError, RuntimeError) as exc:
        raise BaselineUnavailable(f"marching cubes found no surface ({exc})") from None
    extract = time.perf_counter() - start
    world = np.asarray(vol.offset) + verts[:, ::-1].astype(np.float64) * np.asarray(vol.spacing)
    world = np.ascontiguousarray(world, dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.uint32)
    m = mi.Mesh("marching_cubes", world.shape[0], faces.shape[0])
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(world.ravel())
    params["faces"] = mi.UInt32(faces.ravel())
    params.update()
    start = time.perf_counter()
    scene = mi.load_dict({"type": "scene", "mesh": m})
    dr.eval()
    dr.sync_thread()
    build = time.perf_counter() - start
    b = Baseline(scene, extract + build, int(world.nbytes + faces.nbytes),
                 {"extract_s": extract, "build_s": build, "triangles": int(faces.shape[0]),
                  "vertices": int(world.shape[0])})
    b.name = "mesh" if variant == "lewiner" else f"mesh_{variant}"
    return b


#: name -> factory(volume) -> Baseline
BASELINES = {
    "sdfgrid": sdfgrid,
    "mesh": lambda vol: mesh(vol, "lewiner"),
    "mesh_lorensen": lambda vol: mesh(vol, "lorensen"),
}
