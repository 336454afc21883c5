"""Finite differences against AD for rendered images: scenes and the measurement.

A scalar ``theta`` moves one scene parameter along a direction (the iso value,
the samples along a smooth random field, ``to_world`` by a translation, a BSDF
albedo); the loss is a fixed random weighting of the image. The derivative of
the loss at ``theta = 0`` by AD (``mi.render(scene, params)`` and
``dr.forward`` / ``dr.backward``) is compared with a central difference of two
primal renders at ``+-eps`` with the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import drjit as dr
import mitsuba as mi
import numpy as np


def height_field(n: int = 24) -> np.ndarray:
    """``[z, y, x]`` samples of ``z - h(x, y)`` on the unit box: a gently waving sheet
    (no silhouettes seen from above), zero crossing near ``z = 0.5``."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n] / (n - 1)
    return (z - 0.5 - 0.06 * np.sin(2 * np.pi * x) * np.cos(2 * np.pi * y)).astype(np.float32)


def ball(n: int = 24) -> np.ndarray:
    """``[z, y, x]`` distances to the box centre (a sphere of radius ``iso``)."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n] / (n - 1) - 0.5
    return np.sqrt(x**2 + y**2 + z**2).astype(np.float32)


def smooth_direction(shape: tuple, seed: int = 3) -> np.ndarray:
    """A smooth random field of ``shape`` (``[z, y, x]``), max |value| 1: a few low
    Fourier modes with random phases."""
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape
    z, y, x = np.meshgrid(*(np.linspace(0, 1, k) for k in shape), indexing="ij")
    field = np.zeros(shape)
    for _ in range(4):
        k = rng.integers(1, 3, size=3)
        phase = rng.uniform(0, 2 * np.pi, size=3)
        field += np.cos(np.pi * k[0] * x + phase[0]) * np.cos(np.pi * k[1] * y + phase[1]) * np.cos(np.pi * k[2] * z + phase[2])
    return (field / np.abs(field).max()).astype(np.float32)


def _camera(height: float, fov: float, res: int, spp: int, sampler: str = "independent") -> dict:
    """A camera at ``z = height`` above the unit box's centre, looking down at it (box filter)."""
    return {
        "type": "perspective", "fov": fov,
        "to_world": mi.ScalarTransform4f().look_at(origin=[0.5, 0.5, height], target=[0.5, 0.5, 0.5], up=[0, 1, 0]),
        "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
        "sampler": {"type": sampler, "sample_count": spp},
    }


def interior_scene(integrator: dict, res: int = 16, spp: int = 16) -> dict:
    """A camera above the waving sheet, lit by a point light: every pixel sees the sheet's
    interior, and (with ``max_depth`` 2) no visibility changes as the sheet moves."""
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": _camera(2.0, 30, res, spp),
        "sheet": {"type": "trilinear", "data": height_field(), "iso": 0.0, "inside": "below",
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.3]}}},
        # High enough that the waves cast no shadows. No sky: its occlusion by the waves,
        # and waves seen against it by bounced rays, are visibility terms.
        "light": {"type": "point", "position": [0.9, 0.2, 1.6], "intensity": {"type": "rgb", "value": 3.0}},
    }


def silhouette_scene(integrator: dict, res: int = 16, spp: int = 16, sampler: str = "independent") -> dict:
    """A dark ball against a bright background: derivatives are dominated by the silhouette.
    With a ``stratified`` sampler, finite differences of the image (how many samples a
    moving silhouette passes over) are far less noisy than with ``independent`` ones."""
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": _camera(2.2, 40, res, spp, sampler),
        "ball": {"type": "trilinear", "data": ball(), "iso": 0.3, "inside": "below",
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.1, 0.1, 0.1]}}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
    }


@dataclass
class Move:
    """How ``theta`` moves parameter ``key``: ``value(params_at_start, theta)``."""

    key: str
    value: Callable


def iso_move(shape: str) -> Move:
    return Move(f"{shape}.iso", lambda base, theta: base + theta)


def data_move(shape: str, direction: np.ndarray) -> Move:
    d = mi.TensorXf(direction)
    return Move(f"{shape}.data", lambda base, theta: base + theta * d)


def translation_move(shape: str, axis: tuple) -> Move:
    a = mi.Vector3f(*axis)
    return Move(f"{shape}.to_world", lambda base, theta: mi.Transform4f().translate(a * theta) @ base)


def albedo_move(shape: str) -> Move:
    return Move(f"{shape}.bsdf.reflectance.value", lambda base, theta: base + theta)


def _start(params: mi.SceneParameters, key: str):
    value = params[key]
    return type(value)(dr.detach(value))


def loss_weights(res: int, seed: int = 7) -> mi.TensorXf:
    return mi.TensorXf(np.random.default_rng(seed).uniform(0.5, 1.5, size=(res, res, 3)).astype(np.float32))


def directional_derivatives(load: Callable[[], mi.Scene], move: Move, eps: float, spp: int, seed: int = 1,
                            modes=("forward", "backward"), ad_spp: int | None = None) -> dict:
    """``{"fd": ..., "forward": ..., "backward": ...}``: d loss / d theta at 0 by a central
    difference (primal renders of fresh scenes at +-eps, same seed) and by AD (with
    ``ad_spp`` samples per pixel, default ``spp``)."""
    out = {}
    scene = load()
    params = mi.traverse(scene)
    base = _start(params, move.key)
    res = scene.sensors()[0].film().size()[0]
    weights = loss_weights(res)

    def loss_at(theta, samples: int) -> mi.Float:
        params[move.key] = move.value(base, theta)
        params.update()
        return dr.sum(weights * mi.render(scene, params, spp=samples, seed=seed), axis=None).array

    plus, minus = float(loss_at(mi.Float(eps), spp)[0]), float(loss_at(mi.Float(-eps), spp)[0])
    out["fd"] = (plus - minus) / (2 * eps)
    for mode in modes:
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        loss = loss_at(theta, ad_spp or spp)
        if mode == "forward":
            dr.forward(theta)
            out[mode] = float(dr.grad(loss)[0])
        else:
            dr.backward(loss)
            out[mode] = float(dr.grad(theta)[0])
    params[move.key] = base
    params.update()
    return out
