"""The ``iso_path``, ``iso_direct`` and ``iso_aov`` integrators.

* Without isosurfaces they must reproduce Mitsuba's ``path``, ``direct`` and
  ``aov`` (Cornell box): radiance within Monte Carlo noise, AOVs to float
  precision.
* With isosurfaces, a render must match a render of a fine marching-cubes
  mesh of the same trilinear interpolant (away from silhouettes), with our
  integrators and, for the mesh, with Mitsuba's ``path``.
* Several trilinear shapes in one scene must combine by nearest hit.
* Rays spawned from an isosurface must not re-hit it (no acne): checked
  directly on a sphere-like isosurface and by a white furnace.

Monte Carlo comparisons render several independent images per estimator and
compare block means with a z-test whose variance is measured from those
images (Bonferroni-corrected threshold), never a fixed tolerance.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear import data
from mitsuba_trilinear.plugins.integrators import common
from mitsuba_trilinear.plugins.integrators.aovs import AOV_TYPES, parse_aovs
from mitsuba_trilinear.plugins.base import iso_shapes
from mitsuba_trilinear.grid.reference import reference_crossings

T = mi.ScalarTransform4f

#: Family-wise false-alarm probability of one statistical comparison.
ALPHA = 1e-3


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def _cornell(integrator: dict, res: int = 48) -> mi.Scene:
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=res, height=res, rfilter={"type": "box"})
    d["integrator"] = integrator
    return mi.load_dict(d)


def _renders(scene, integrator=None, spp=16, seeds=range(8)) -> np.ndarray:
    """Independent renders stacked as (K, H, W, C)."""
    kw = {} if integrator is None else {"integrator": integrator}
    return np.stack([np.array(mi.render(scene, spp=spp, seed=s, **kw)) for s in seeds])


def _z_scores(a: np.ndarray, b: np.ndarray, mask=None, block: int = 8):
    """z-scores of the difference of two estimators (K renders each; ``b`` may be a number).

    Returns ``(z_blocks, z_global)``: per block of ``block x block`` pixels
    (masked pixels only; blocks with < 1/4 of their pixels are skipped) and
    for the mean over all masked pixels, per channel. The variance of each
    pixel's mean is measured from the spread of the K renders.
    """
    ma, va = a.mean(0), a.var(0, ddof=1) / len(a)
    if np.isscalar(b):  # an exact expected value
        mb, vb = np.full_like(ma, b), np.zeros_like(va)
    else:
        mb, vb = b.mean(0), b.var(0, ddof=1) / len(b)
    h, w, _ = ma.shape
    mask = np.ones((h, w), bool) if mask is None else mask

    def z(sel):
        n = sel.sum()
        diff = ma[sel].mean(0) - mb[sel].mean(0)
        var = (va[sel].sum(0) + vb[sel].sum(0)) / n**2
        # Deterministic pixels (zero variance) may still differ by rounding.
        var += (1e-5 * np.maximum(np.abs(ma[sel]).mean(0), np.abs(mb[sel]).mean(0))) ** 2 + 1e-20
        return diff / np.sqrt(var)

    blocks = []
    for y in range(0, h, block):
        for x in range(0, w, block):
            sel = np.zeros_like(mask)
            sel[y : y + block, x : x + block] = mask[y : y + block, x : x + block]
            if sel.sum() >= block * block / 4:
                blocks.append(z(sel))
    return np.array(blocks), z(mask)


def _z_limit(n_tests: int) -> float:
    return NormalDist().inv_cdf(1 - ALPHA / (2 * n_tests))


def assert_same_radiance(a, b, mask=None, block=8, power_scale=1.03):
    """Assert two stacks of renders estimate the same image; return the z-limit.

    Also checks the comparison's power: scaling ``b`` by ``power_scale``
    must be detected, so a pass means "equal to within a few percent at
    most", not "too noisy to tell".
    """
    zb, zg = _z_scores(a, b, mask, block)
    limit = _z_limit(zb.size + zg.size)
    worst = np.abs(zb).max()
    assert worst < limit and np.abs(zg).max() < limit, (
        f"estimators differ: max block |z| = {worst:.2f}, global z = {zg}, limit {limit:.2f}"
    )
    zb_s, zg_s = _z_scores(a, b * power_scale, mask, block)
    assert max(np.abs(zb_s).max(), np.abs(zg_s).max()) > limit, "comparison too noisy to be meaningful"
    return limit


def _aov(scene, aovs: str, spp=4, seed=0, **nested) -> np.ndarray:
    integrator = mi.load_dict({"type": "iso_aov", "aovs": aovs, **nested})
    return np.array(mi.render(scene, integrator=integrator, spp=spp, seed=seed))


def _placement(vol: mt.Volume) -> mi.ScalarTransform4f:
    return T().translate(list(vol.offset)).scale(list(vol.extent))


def _trilinear(vol: mt.Volume, iso: float, bsdf: dict, to_world=None) -> dict:
    return {
        "type": "trilinear",
        "data": mi.TensorXf(vol.values),
        "iso": iso,
        "to_world": _placement(vol) if to_world is None else to_world,
        "bsdf": bsdf,
    }


def _upsample_trilinear(values: np.ndarray, factor: int) -> np.ndarray:
    """Samples of the trilinear interpolant on a grid ``factor`` times finer."""
    v = values.astype(np.float64)
    for axis in range(3):
        n = v.shape[axis]
        u = np.linspace(0.0, n - 1, factor * (n - 1) + 1)
        i0 = np.minimum(np.floor(u).astype(np.int64), n - 2)
        shape = [1, 1, 1]
        shape[axis] = -1
        f = (u - i0).reshape(shape)
        v = np.take(v, i0, axis=axis) * (1 - f) + np.take(v, i0 + 1, axis=axis) * f
    return v


def _marching_cubes_mesh(vol: mt.Volume, iso: float, bsdf: dict, factor=3, to_world=None) -> mi.Mesh:
    """Flat-shaded triangle mesh of the isosurface of ``vol``'s trilinear interpolant.

    Faces are oriented like the trilinear shape's default normals (away from
    values above ``iso``). ``to_world`` (optional) is applied after placing
    the grid at ``vol.offset`` / ``vol.spacing``.
    """
    from skimage.measure import marching_cubes

    fine = _upsample_trilinear(vol.values, factor)
    verts, faces, _, _ = marching_cubes(fine, iso)  # verts in fine (z, y, x) index units
    spacing = np.array(vol.spacing) / factor
    p = np.array(vol.offset) + verts[:, ::-1] * spacing
    # Orient: face normals should point down the field gradient.
    tri = p[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    grad = np.stack(np.gradient(fine), -1)[..., ::-1] / spacing  # (x, y, z) components
    idx = np.round(verts[faces].mean(1)).astype(np.int64)
    g = grad[idx[:, 0], idx[:, 1], idx[:, 2]]
    agree = np.einsum("ij,ij->i", fn, -g) > 0
    if agree.mean() < 0.5:
        faces = faces[:, ::-1]
        agree = ~agree
    assert agree.mean() > 0.99, "marching cubes gave inconsistently oriented faces"
    if to_world is not None:
        m = np.array(to_world.matrix, dtype=np.float64)
        p = p @ m[:3, :3].T + m[:3, 3]

    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    mesh = mi.Mesh("marching_cubes", len(p), len(faces), props, has_vertex_normals=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(p.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    params.update()
    return mesh


def _interior_mask(*depths: np.ndarray, jump: float = 0.1) -> np.ndarray:
    """Pixels away from depth discontinuities (silhouettes) in every depth image.

    A pixel is kept when its depth is close to all 8 neighbours' (relative
    ``jump``) in each image and both agree on coverage; the result is eroded
    by one more pixel.
    """
    keep = np.ones(depths[0].shape, bool)
    for d in depths:
        pad = np.pad(d, 1, mode="edge")
        h, w = d.shape
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                nb = pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
                keep &= np.abs(nb - d) <= jump * np.maximum(d, 1e-3)
        keep &= d > 0
    pad = np.pad(keep, 1, constant_values=False)
    h, w = keep.shape
    out = keep.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out &= pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
    return out


CHECKER_FLOOR = {
    "type": "diffuse",
    "reflectance": {
        "type": "checkerboard",
        "color0": {"type": "rgb", "value": 0.2},
        "color1": {"type": "rgb", "value": 0.8},
        "to_uv": T().scale([8, 8, 1]),
    },
}


def _blob_stage(obj: dict | mi.Object, integrator: dict, res: int = 64, floor=None) -> mi.Scene:
    """A lit stage: floor, area light, dim environment, and ``obj``."""
    return mi.load_dict({
        "type": "scene",
        "integrator": integrator,
        "sensor": {
            "type": "perspective",
            "fov": 35,
            "to_world": T().look_at(origin=[3.5, 2.5, 4.5], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        },
        "light": {
            "type": "rectangle",
            "to_world": T().translate([0.5, 3, 0.3]).rotate([1, 0, 0], 90),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 8.0}},
        },
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.2}},
        "floor": {
            "type": "rectangle",
            "to_world": T().translate([0, -1.2, 0]).rotate([1, 0, 0], -90).scale(4),
            "bsdf": floor or {"type": "diffuse"},
        },
        "obj": obj,
    })


RED = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.3, 0.2]}}
GREEN = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.2, 0.6, 0.3]}}


@pytest.fixture(scope="module")
def blobs48():
    return data.blobs("cube", n=48)


# ---------------------------------------------------------------------------
# (a) No isosurfaces: Mitsuba's own integrators are the reference
# ---------------------------------------------------------------------------


def test_registered_and_documented():
    for name in ("iso_path", "iso_direct", "iso_aov"):
        kw = {"aovs": "dd:depth"} if name == "iso_aov" else {}
        integrator = mi.load_dict({"type": name, **kw})
        assert isinstance(integrator, mi.SamplingIntegrator)
        doc = type(integrator).__doc__
        assert f":monosp:`{name}`" in doc and "pluginparameters" in doc


def test_iso_path_replays_path_sample_for_sample():
    """Same seed, same sample consumption as Mitsuba's ``path``: identical images."""
    for params in ({}, {"max_depth": 2}, {"max_depth": 1}, {"hide_emitters": True}, {"max_depth": 4, "rr_depth": 1}):
        scene = _cornell({"type": "path", **params})
        ours = mi.load_dict({"type": "iso_path", **params})
        a = np.array(mi.render(scene, spp=8, seed=3))
        b = np.array(mi.render(scene, integrator=ours, spp=8, seed=3))
        assert np.abs(a).mean() > 0.01
        assert np.abs(a - b).mean() < 1e-5 * np.abs(a).mean() + 1e-7, params
        assert np.percentile(np.abs(a - b), 99.9) < 1e-3, params


@pytest.mark.parametrize("params", [{}, {"max_depth": 3}, {"hide_emitters": True}])
def test_iso_path_matches_path_statistically(params):
    scene = _cornell({"type": "path", **params})
    ours = mi.load_dict({"type": "iso_path", **params})
    a = _renders(scene, spp=16, seeds=range(8))
    b = _renders(scene, ours, spp=16, seeds=range(100, 108))
    assert_same_radiance(a, b)


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"emitter_samples": 2, "bsdf_samples": 3},
        {"shading_samples": 2},
        {"emitter_samples": 0},
        {"bsdf_samples": 0},
        {"hide_emitters": True},
    ],
)
def test_iso_direct_matches_direct(params):
    scene = _cornell({"type": "direct", **params})
    ours = mi.load_dict({"type": "iso_direct", **params})
    spp = 256 if params.get("emitter_samples") == 0 else 8  # BSDF sampling alone is noisy
    a = _renders(scene, spp=spp, seeds=range(8))
    b = _renders(scene, ours, spp=spp, seeds=range(100, 108))
    assert_same_radiance(a, b)


def test_iso_direct_averages_delta_light_samples():
    """Point light: more emitter samples, same image (Mitsuba's direct sums them instead)."""
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=32, height=32, rfilter={"type": "box"})
    del d["light"]
    d["lamp"] = {"type": "point", "position": [0, 0.5, 0], "intensity": {"type": "rgb", "value": 2.0}}
    scene = mi.load_dict(d)
    imgs = [
        np.array(mi.render(scene, integrator=mi.load_dict({"type": "iso_direct", "emitter_samples": n}), spp=4, seed=0))
        for n in (1, 4)
    ]
    ref = np.array(mi.render(scene, integrator=mi.load_dict({"type": "direct"}), spp=4, seed=0))
    assert imgs[0].mean() > 0.05
    np.testing.assert_allclose(imgs[0], ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(imgs[1], imgs[0], rtol=1e-4, atol=1e-5)


ALL_MITSUBA_AOVS = ",".join(f"a{i}:{k}" for i, k in enumerate(AOV_TYPES) if k != "cell")


def test_iso_aov_matches_aov():
    scene = _cornell({"type": "aov", "aovs": ALL_MITSUBA_AOVS})
    ref = np.array(mi.render(scene, spp=4, seed=1))
    ours = _aov(scene, ALL_MITSUBA_AOVS, spp=4, seed=1)
    assert ours.shape == ref.shape
    assert np.isfinite(ref).mean() > 0.5
    # Samples with NaN channels (uv partials off the surfaces) make their pixels NaN in
    # our film; Mitsuba's atomic film leaves some of them out. Everywhere else: equal.
    assert np.all(np.isnan(ours[np.isnan(ref)]))
    finite = np.isfinite(ours)
    assert finite.mean() > 0.5
    np.testing.assert_allclose(ours[finite], ref[finite], rtol=1e-5, atol=1e-5)
    assert scene.integrator().aov_names() == mi.load_dict({"type": "iso_aov", "aovs": ALL_MITSUBA_AOVS}).aov_names()
    # No isosurface in the scene: the cell channel is -1 everywhere.
    cells = _aov(scene, "cc:cell,dd:depth", spp=1)
    assert (cells[..., 1] > 0).mean() > 0.9
    np.testing.assert_array_equal(cells[..., 0], -1.0)


def test_iso_aov_nested_integrators():
    scene = _cornell({"type": "aov", "aovs": "dd:depth,nn:sh_normal", "img": {"type": "path"}})
    ref = np.array(mi.render(scene, spp=8, seed=2))
    ours = _aov(scene, "dd:depth,nn:sh_normal", spp=8, seed=2, img={"type": "iso_path"})
    assert ours.shape == ref.shape == (48, 48, 7)
    # Color channels come first; Mitsuba renders the nested path in its own
    # pass with the same seed, we sample it inline, so the samples agree.
    np.testing.assert_allclose(ours, ref, rtol=1e-3, atol=1e-3)
    # A second nested integrator adds <name>.R/G/B/A channels after the first one's.
    integrator = mi.load_dict({
        "type": "iso_aov", "aovs": "dd:depth", "img": {"type": "iso_path"}, "direct": {"type": "iso_direct"},
    })
    assert integrator.aov_names() == ["direct.R", "direct.G", "direct.B", "direct.A", "dd.T"]
    both = np.array(mi.render(scene, integrator=integrator, spp=8, seed=2))
    assert both.shape == (48, 48, 3 + 4 + 1)
    np.testing.assert_allclose(both[..., 7], ref[..., 3], rtol=1e-5, atol=1e-5)
    direct = np.array(mi.render(scene, integrator=mi.load_dict({"type": "iso_direct"}), spp=8, seed=2))
    assert np.abs(both[..., 3:6] - direct).mean() < 0.1 * direct.mean()  # same estimator, other samples
    alpha, depth = both[..., 6], both[..., 7]
    assert alpha.min() >= 0 and alpha.max() <= 1 and (alpha == 1).mean() > 0.8
    np.testing.assert_array_equal(alpha > 0, depth > 0)  # alpha: did the ray hit anything


# ---------------------------------------------------------------------------
# (b) Isosurfaces against marching-cubes meshes of the same interpolant
# ---------------------------------------------------------------------------


def test_isosurface_matches_marching_cubes_mesh(blobs48):
    iso = 0.35
    iso_scene = _blob_stage(_trilinear(blobs48, iso, RED), {"type": "iso_path", "max_depth": 5})
    mesh_scene = _blob_stage(_marching_cubes_mesh(blobs48, iso, RED), {"type": "iso_path", "max_depth": 5})

    # Geometry: same camera samples see the same surface (depth, normal).
    aovs = "dd:depth,nn:sh_normal,cc:cell"
    a_iso, a_mesh = _aov(iso_scene, aovs, spp=1), _aov(mesh_scene, aovs, spp=1)
    on_blob = (a_iso[..., 4] >= 0) & _interior_mask(a_iso[..., 0], a_mesh[..., 0])
    assert on_blob.sum() > 150
    assert np.percentile(np.abs(a_iso[..., 0] - a_mesh[..., 0])[on_blob], 99) < 2e-3
    cos = np.einsum("...i,...i", a_iso[..., 1:4], a_mesh[..., 1:4])[on_blob]
    assert np.median(cos) > math.cos(math.radians(1.0))  # outward like the mesh

    # Radiance away from silhouettes (blobs, floor, shadows).
    d_iso, d_mesh = _aov(iso_scene, "dd:depth", spp=16)[..., 0], _aov(mesh_scene, "dd:depth", spp=16)[..., 0]
    mask = _interior_mask(d_iso, d_mesh)
    assert mask.mean() > 0.3
    img_iso = _renders(iso_scene, spp=32, seeds=range(6))
    img_mesh = _renders(mesh_scene, spp=32, seeds=range(100, 106))
    assert_same_radiance(img_iso, img_mesh, mask)
    # Ties the mesh render to Mitsuba's own path tracer (all pixels).
    img_path = _renders(mesh_scene, mi.load_dict({"type": "path", "max_depth": 5}), spp=32, seeds=range(200, 206))
    assert_same_radiance(img_mesh, img_path)


def test_iso_direct_isosurface_matches_mesh(blobs48):
    iso = 0.6
    iso_scene = _blob_stage(_trilinear(blobs48, iso, RED), {"type": "iso_direct"})
    mesh_scene = _blob_stage(_marching_cubes_mesh(blobs48, iso, RED), {"type": "iso_direct"})
    d_iso, d_mesh = _aov(iso_scene, "dd:depth", spp=16)[..., 0], _aov(mesh_scene, "dd:depth", spp=16)[..., 0]
    mask = _interior_mask(d_iso, d_mesh)
    assert np.percentile(np.abs(d_iso - d_mesh)[mask], 99) < 2e-3
    img_iso = _renders(iso_scene, spp=16, seeds=range(6))
    img_mesh = _renders(mesh_scene, spp=16, seeds=range(100, 106))
    assert_same_radiance(img_iso, img_mesh, mask)
    # Mesh with Mitsuba's direct integrator.
    img_direct = _renders(mesh_scene, mi.load_dict({"type": "direct"}), spp=16, seeds=range(200, 206))
    assert_same_radiance(img_mesh, img_direct)


def test_glass_isosurface_matches_glass_mesh(blobs48):
    """Refraction: rays enter, travel inside and leave the isosurface (checkerboard behind)."""
    glass = {"type": "dielectric", "int_ior": 1.5}
    integrator = {"type": "iso_path", "max_depth": 8}
    iso_scene = _blob_stage(_trilinear(blobs48, 0.35, glass), integrator, floor=CHECKER_FLOOR)
    mesh_scene = _blob_stage(_marching_cubes_mesh(blobs48, 0.35, glass), integrator, floor=CHECKER_FLOOR)
    d_iso, d_mesh = _aov(iso_scene, "dd:depth", spp=16)[..., 0], _aov(mesh_scene, "dd:depth", spp=16)[..., 0]
    mask = _interior_mask(d_iso, d_mesh)
    img_iso = _renders(iso_scene, spp=64, seeds=range(6))
    img_mesh = _renders(mesh_scene, spp=64, seeds=range(100, 106))
    assert_same_radiance(img_iso, img_mesh, mask)


def test_white_furnace_no_self_intersection(blobs48):
    """A white diffuse isosurface in a uniform environment renders the environment.

    Every path eventually escapes to the environment, so the expected
    radiance is exactly 1 on the surface. Rays that re-hit their own
    isosurface at t ~ 0 (shadow acne, back-side hits of the one-sided
    diffuse BSDF) or inward-facing normals would make it darker.
    """
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "iso_path"},
        "sensor": {
            "type": "perspective", "fov": 40,
            "to_world": T().look_at(origin=[3, 2, 4], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 48, "height": 48, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        },
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "blob": _trilinear(blobs48, 0.35, {"type": "diffuse", "reflectance": {"type": "rgb", "value": 1.0}}),
    })
    on_iso = _aov(scene, "cc:cell", spp=4)[..., 0] >= 0
    assert on_iso.mean() > 0.1
    imgs = _renders(scene, spp=16, seeds=range(4))
    assert_same_radiance(imgs, 1.0, on_iso)


def _sphere_volume(n=24, radius=0.6):
    axis = np.linspace(-1, 1, n)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return mt.Volume(radius - np.sqrt(x**2 + y**2 + z**2), spacing=2 / (n - 1), offset=(-1, -1, -1))


def _rays(o, d) -> mi.Ray3f:
    return mi.Ray3f(_vec(mi.Point3f, o), _vec(mi.Vector3f, d))


def _vec(cls, a: np.ndarray):
    """(N, 3) numpy array -> drjit 3-vector of type ``cls``."""
    return cls(*(mi.Float(np.ascontiguousarray(a[:, i])) for i in range(3)))


def test_spawned_rays_do_not_rehit_their_isosurface():
    """Secondary rays from hits on a sphere-like isosurface: no hit at t ~ 0."""
    vol = _sphere_volume()
    scene = mi.load_dict({"type": "scene", "s": _trilinear(vol, 0.0, {"type": "diffuse"})})
    shapes = iso_shapes(scene)
    assert len(shapes) == 1
    rng = np.random.default_rng(5)
    n = 4000
    o = rng.normal(size=(n, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    target = rng.uniform(-0.4, 0.4, size=(n, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    si, on_iso = common.intersect(scene, shapes, _rays(o, d))
    hit = np.array(on_iso)
    assert hit.mean() > 0.9
    n_world = np.array(si.n).T
    p = np.array(si.p).T
    np.testing.assert_allclose(np.linalg.norm(p[hit], axis=1), 0.6, atol=5e-3)

    # Random directions on either side of the surface, down to grazing ones
    # (relative to the radial direction; the trilinear normal is close to it).
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    radial = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-6)  # p = 0 on misses
    cos = np.einsum("ij,ij->i", w, radial)
    same_side = np.sign(np.einsum("ij,ij->i", w, n_world)) == np.sign(cos)
    keep = hit & same_side & (np.abs(cos) > 0.05)
    ray = si.spawn_ray(_vec(mi.Vector3f, w))
    si2, _ = common.intersect(scene, shapes, ray, mi.Bool(keep))
    t2 = np.array(si2.t)
    out, inward = keep & (cos > 0), keep & (cos < 0)
    assert out.sum() > 1000 and inward.sum() > 1000
    # Independent float64 reference along the very same (offset) rays.
    ref = reference_crossings(vol.values, 0.0, np.array(ray.o).T, np.array(ray.d).T, vol.spacing, vol.offset)
    expected = ref.t_first
    assert not np.isfinite(expected[out]).any()  # leaving a convex surface: nothing to hit
    assert np.isfinite(expected[inward]).all() and expected[inward].min() > 1e-2  # the far side
    np.testing.assert_array_equal(np.isfinite(t2[keep]), np.isfinite(expected[keep]))
    np.testing.assert_allclose(t2[inward], expected[inward], rtol=1e-4, atol=1e-5)
    # Shadow rays towards points outside are unoccluded ...
    far = _vec(mi.Point3f, p + 2 * n_world + 0.5 * w)
    occluded = np.array(common.ray_test(scene, shapes, si.spawn_ray_to(far), mi.Bool(hit)))
    assert not occluded[hit].any()
    # ... and towards the opposite side of the sphere they are blocked.
    opposite = _vec(mi.Point3f, -2 * p)
    occluded = np.array(common.ray_test(scene, shapes, si.spawn_ray_to(opposite), mi.Bool(hit)))
    assert occluded[hit].all()


# ---------------------------------------------------------------------------
# (c) Several trilinear shapes in one scene
# ---------------------------------------------------------------------------


def _two_shape_parts(blobs48):
    """Cube blobs (iso 0.6, red) interleaved with tetrahedron blobs (iso 0.35, green)."""
    tet = data.blobs("tetrahedron", n=40)
    return {
        "a": _trilinear(blobs48, 0.6, RED, SHIFT_A @ _placement(blobs48)),
        "b": _trilinear(tet, 0.35, GREEN, SHIFT_B @ _placement(tet)),
    }


SHIFT_A, SHIFT_B = T().translate([-0.3, 0, 0]), T().translate([0.2, 0, 0])


def test_two_isosurfaces_combine_by_nearest_hit(blobs48):
    parts = _two_shape_parts(blobs48)

    def stage(objs):
        d = {"type": "scene", "integrator": {"type": "iso_path"}, "sensor": {
            "type": "perspective", "fov": 45,
            "to_world": T().look_at(origin=[1.5, 1.5, 5.5], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 80, "height": 80, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        }, "floor": {"type": "rectangle", "to_world": T().translate([0, -1.3, 0]).rotate([1, 0, 0], -90).scale(5)}}
        d.update(objs)
        return mi.load_dict(d)

    both = stage(parts)
    only_a, only_b = stage({"a": parts["a"]}), stage({"b": parts["b"]})
    assert len(iso_shapes(both)) == 2
    aovs = "dd:depth,cc:cell,aa:albedo,ss:shape_index"
    # spp=1: each pixel is one camera ray, the same ray in every scene.
    r, ra, rb = (_aov(s, aovs, spp=1, seed=4) for s in (both, only_a, only_b))
    da = np.where(ra[..., 1] >= 0, ra[..., 0], np.inf)
    db = np.where(rb[..., 1] >= 0, rb[..., 0], np.inf)
    a_wins, b_wins = da < db, db < da
    assert a_wins.sum() > 100 and b_wins.sum() > 100
    # The shapes overlap on screen: somewhere each one hides the other.
    assert (a_wins & np.isfinite(db)).sum() > 15 and (b_wins & np.isfinite(da)).sum() > 15
    np.testing.assert_allclose(r[..., 0][a_wins], da[a_wins], rtol=1e-5)
    np.testing.assert_allclose(r[..., 0][b_wins], db[b_wins], rtol=1e-5)
    np.testing.assert_array_equal(r[..., 1][a_wins], ra[..., 1][a_wins])
    np.testing.assert_array_equal(r[..., 1][b_wins], rb[..., 1][b_wins])
    for wins, bsdf in ((a_wins, RED), (b_wins, GREEN)):
        albedo = np.broadcast_to(bsdf["reflectance"]["value"], (wins.sum(), 3))
        np.testing.assert_allclose(r[..., 2:5][wins], albedo, rtol=1e-5)
    ids_a, ids_b = np.unique(r[..., 5][a_wins]), np.unique(r[..., 5][b_wins])
    assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a[0] != ids_b[0]
    # Floor pixels (neither shape in front) keep the floor's depth.
    floor = ~np.isfinite(da) & ~np.isfinite(db) & (ra[..., 0] > 0)
    np.testing.assert_allclose(r[..., 0][floor], ra[..., 0][floor], rtol=1e-6)

    # Radiance (shadows cast between the shapes included) against meshes.
    tet = data.blobs("tetrahedron", n=40)
    meshes = {
        "a": _marching_cubes_mesh(blobs48, 0.6, RED, to_world=SHIFT_A),
        "b": _marching_cubes_mesh(tet, 0.35, GREEN, to_world=SHIFT_B),
    }
    light = {"light": {"type": "point", "position": [1.0, 4.0, 2.0], "intensity": {"type": "rgb", "value": 30.0}},
             "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}}}
    iso_scene, mesh_scene = stage({**parts, **light}), stage({**meshes, **light})
    d1, d2 = _aov(iso_scene, "dd:depth", spp=16)[..., 0], _aov(mesh_scene, "dd:depth", spp=16)[..., 0]
    mask = _interior_mask(d1, d2)
    integrator = mi.load_dict({"type": "iso_path", "max_depth": 4})
    img_iso = _renders(iso_scene, integrator, spp=16, seeds=range(6))
    img_mesh = _renders(mesh_scene, integrator, spp=16, seeds=range(100, 106))
    assert_same_radiance(img_iso, img_mesh, mask)


# ---------------------------------------------------------------------------
# (d) Parameters and errors
# ---------------------------------------------------------------------------


def test_parse_aovs():
    assert parse_aovs("dd:depth, nn:sh_normal,cc:cell") == [("dd", "depth"), ("nn", "sh_normal"), ("cc", "cell")]
    assert parse_aovs("") == []
    names = mi.load_dict({"type": "iso_aov", "aovs": "dd:depth,pp:position,cc:cell,aa:albedo"}).aov_names()
    assert names == ["dd.T", "pp.X", "pp.Y", "pp.Z", "cc.I", "aa.R", "aa.G", "aa.B"]
    # the grammar of --aovs too: a bare type names its channels after itself, 'normal' is sh_normal
    names = mi.load_dict({"type": "iso_aov", "aovs": "depth,normal nn:normal"}).aov_names()
    assert names == ["depth.T", "normal.X", "normal.Y", "normal.Z", "nn.X", "nn.Y", "nn.Z"]


@pytest.mark.parametrize(
    "aovs, message",
    [
        ("dd:depth,nn:norm", r"iso_aov parameter 'aovs': unknown AOV type 'norm' in entry 'nn:norm'"),
        ("dd:depth,depth:", r"invalid AOV entry 'depth:'"),
        ("dd:depth,:uv", r"invalid AOV entry ':uv'"),
        ("a:b:c", r"invalid AOV entry 'a:b:c'"),
        ("dd:depth,dd:uv", r"AOV name 'dd' is used twice"),
        ("dd:depth,depth:uv,depth", r"AOV name 'depth' is used twice"),
        ("d-d:depth", r"AOV entry 'd-d:depth': the name must be letters, digits and '_'"),
    ],
)
def test_bad_aovs_string(aovs, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict({"type": "iso_aov", "aovs": aovs})


@pytest.mark.parametrize(
    "plugin, params, message",
    [
        ("iso_path", {"max_depth": -2}, r"'max_depth': expected an integer >= -1, got -2"),
        ("iso_path", {"rr_depth": 0}, r"'rr_depth': expected an integer >= 1"),
        ("iso_path", {"max_depth": 2.5}, r"'max_depth': expected an integer >= -1, got 2.5"),
        ("iso_path", {"hide_emitters": 1}, r"hide_emitters.*wrong type \(expected boolean"),
        ("iso_path", {"max_dpth": 3}, r"unknown parameter\(s\) 'max_dpth'"),
        ("iso_direct", {"shading_samples": 2, "bsdf_samples": 1}, r"'shading_samples' cannot be combined"),
        ("iso_direct", {"emitter_samples": 0, "bsdf_samples": 0}, r"at least one emitter or BSDF sample"),
        ("iso_direct", {"emitter_samples": -1}, r"'emitter_samples': expected an integer >= 0"),
        ("iso_aov", {}, r"nothing to output"),
        ("iso_aov", {"aovs": "dd:depth", "m": {"type": "diffuse"}}, r"nested object 'm' must be a sampling integrator"),
    ],
)
def test_bad_parameters(plugin, params, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict({"type": plugin, **params})


def test_max_depth_zero_renders_black():
    scene = _cornell({"type": "iso_path", "max_depth": 0})
    img = np.array(mi.render(scene, spp=2))
    np.testing.assert_array_equal(img, 0.0)
