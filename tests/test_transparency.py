"""Transparent outer isosurfaces over opaque inner ones (a skin over bone), rendered by iso_path,
against the same scene built from Mitsuba's own spheres and rendered by Mitsuba's path tracer."""

from __future__ import annotations

import numpy as np
import pytest

import mitsuba as mi
import mitsuba_trilinear as mt

RES, SPP = 40, 64
OUTER, INNER = 0.8, 0.45


def _radius_volume(n: int = 48) -> mt.Volume:
    x = np.linspace(-1, 1, n)
    z, y, xx = np.meshgrid(x, x, x, indexing="ij")
    return mt.Volume(np.sqrt(xx**2 + y**2 + z**2), spacing=2 / (n - 1), offset=(-1, -1, -1))


def _scene(skin_bsdf: dict, spheres: str, integrator: str) -> dict:
    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": {"type": integrator, "max_depth": 12},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at(origin=[0, 0.6, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": SPP}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}},
        "light": {"type": "rectangle", "to_world": T().translate([1.5, 3, 2]).look_at([0, 0, 0], [-1.5, -3, -2], [0, 1, 0]),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 8.0}}},
        # a checkerboard behind the ball shows where refraction bends the rays
        "back": {"type": "rectangle", "to_world": T().translate([0, 0, -2]).scale(3),
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "checkerboard",
                                                            "to_uv": mi.ScalarTransform3f().scale(6)}}},
    }
    bone = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.2, 0.1]}}
    if spheres == "mitsuba":
        scene["skin"] = {"type": "sphere", "radius": OUTER, "bsdf": skin_bsdf}
        scene["bone"] = {"type": "sphere", "radius": INNER, "bsdf": bone}
    else:
        vol = _radius_volume()  # one Volume object: both shapes share its samples
        for name, iso, bsdf in (("skin", OUTER, skin_bsdf), ("bone", INNER, bone)):
            scene[name] = {"type": "trilinear", "data": vol, "iso": iso, "inside": "below", "normals": "smooth",
                           "bsdf": bsdf}
    return scene


def _render(scene: dict) -> np.ndarray:
    return np.array(mt.render(mt.load_dict(scene), seed=3))[..., :3]


@pytest.mark.slow
@pytest.mark.parametrize("skin", [{"type": "dielectric", "int_ior": 1.4},
                                  {"type": "thindielectric", "int_ior": 1.5}], ids=["dielectric", "thindielectric"])
def test_transparent_skin_over_opaque_bone_matches_mitsuba_spheres(skin):
    ours = _render(_scene(skin, "trilinear", "iso_path"))
    ref = _render(_scene(skin, "mitsuba", "path"))
    opaque = _render(_scene({"type": "diffuse"}, "mitsuba", "path"))  # what a wrong (opaque) skin looks like
    no_skin = _render(_scene({"type": "null"}, "mitsuba", "path"))  # ... and a skin that is not there
    # Compared in 4x4-pixel blocks, where Monte Carlo noise averages out (same seed, so the
    # sample streams largely coincide): ours must be far closer to Mitsuba's spheres than the
    # images of the obvious mistakes are.
    def blocks(img):
        return img.reshape(RES // 4, 4, RES // 4, 4, 3).mean(axis=(1, 3))

    def err(img):
        return np.abs(blocks(img) - blocks(ref)).mean()

    assert err(ours) < 0.15 * err(opaque)
    assert err(ours) < 0.3 * err(no_skin)
    rel = np.abs(blocks(ours) - blocks(ref)) / (blocks(ref) + 0.05)
    assert np.median(rel) < 0.02 and np.percentile(rel, 95) < 0.1
