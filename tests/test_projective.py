"""Visibility derivatives (issue 11): ``iso_prb_projective`` against finite differences where
silhouettes move, its exact identities (partition of unity, forward = backward), its
primal, and what it refuses."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from tests.helpers import derivatives as dv

RES = 24
#: Finite differences of silhouettes count the samples a moving edge passes over: many
#: stratified samples keep that count's noise near 1 %; the AD side needs far fewer.
FD_SPP, AD_SPP = 256, 32


def _ball(integrator: str = "iso_prb_projective", **shape) -> mi.Scene:
    d = dv.silhouette_scene({"type": integrator, "max_depth": 2}, res=RES, spp=16, sampler="stratified")
    d["ball"].update(shape)
    return mt.load_dict(d)


def _tet_ball(**shape) -> mi.Scene:
    n = 16
    d = dv.silhouette_scene({"type": "iso_prb_projective", "max_depth": 2}, res=RES, spp=16, sampler="stratified")
    d["ball"] = {"type": "tetrahedral", "mesh": mt.cube_grid_tets(dv.ball(n), spacing=1 / (n - 1)), "iso": 0.3,
                 "inside": "below", "bsdf": d["ball"]["bsdf"], **shape}
    return mt.load_dict(d)


def _check(r: dict, tol: float = 0.05) -> None:
    for mode in ("forward", "backward"):
        assert abs(r[mode] - r["fd"]) <= tol * abs(r["fd"]), (mode, r)


# Steps that move the silhouette by about 0.2 pixel (the translation's z part, towards the
# camera, is what changes the loss; its sideways parts mostly cancel).
MOVES = {
    "iso": (dv.iso_move("ball"), 1e-2),
    "data": (dv.data_move("ball", 0.5 + 0.5 * dv.smooth_direction((24, 24, 24), seed=4)), 1e-2),
    "to_world": (dv.translation_move("ball", (0.3, 0.2, 1.0)), 5e-2),
    "albedo": (dv.albedo_move("ball"), 1e-2),
}


@pytest.mark.parametrize("name", list(MOVES))
def test_silhouette_derivatives_match_finite_differences(name):
    # A dark ball against a bright sky: the moving silhouette dominates the derivative.
    move, eps = MOVES[name]
    r = dv.directional_derivatives(_ball, move, eps, spp=FD_SPP, ad_spp=AD_SPP)
    assert abs(r["fd"]) > 100.0
    _check(r)


def test_iso_prb_misses_the_silhouette_term():
    move, eps = MOVES["iso"]
    r = dv.directional_derivatives(lambda: _ball("iso_prb"), move, eps, spp=FD_SPP, ad_spp=AD_SPP, modes=("forward",))
    assert abs(r["forward"] - r["fd"]) > 0.3 * abs(r["fd"]), r


@pytest.mark.parametrize("cut", [{"clip_point": [0.5, 0.5, 0.55], "clip_normal": [0, 0, 1]},
                                 {"clip_min": [0.55, 0.55, 0.3], "clip_max": [1.0, 1.0, 0.9]}], ids=["plane", "box"])
def test_cut_silhouettes(cut):
    # Cut open towards the camera (the rim, where rays start inside the ball, bounds what is
    # seen of the inner wall) or notched by a box (the silhouette runs along its faces).
    r = dv.directional_derivatives(lambda: _ball(**cut), dv.translation_move("ball", (0.3, 0.2, 1.0)), 5e-2,
                                   spp=FD_SPP, ad_spp=AD_SPP)
    _check(r)


def test_tetrahedral_silhouettes():
    # The same ball as a tet mesh, cut open: faceted, so its rim holds a sliver of outer wall
    # between the inner wall and the sky (two silhouettes within a pixel).
    cut = {"clip_point": [0.5, 0.5, 0.55], "clip_normal": [0, 0, 1]}
    r = dv.directional_derivatives(lambda: _tet_ball(**cut), dv.Move("ball.iso", lambda base, theta: base + theta),
                                   1e-2, spp=FD_SPP, ad_spp=AD_SPP)
    _check(r)


def _gradient_image(scene, key: str, value) -> np.ndarray:
    params = mi.traverse(scene)
    base = type(params[key])(dr.detach(params[key]))
    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    params[key] = value(base, theta)
    params.update()
    image = mi.render(scene, params, spp=8, seed=2)
    dr.forward(theta)
    return np.array(dr.grad(image))


@pytest.mark.parametrize("kind", ["trilinear", "tetrahedral"])
def test_partition_of_unity(kind):
    # Raising every sample by theta moves the surface exactly as lowering the iso value does.
    scene = _ball() if kind == "trilinear" else _tet_ball()
    key = "ball.data" if kind == "trilinear" else "ball.values"
    ones = mi.TensorXf(np.ones((24, 24, 24), np.float32)) if kind == "trilinear" else 1.0
    by_samples = _gradient_image(scene, key, lambda base, theta: base + theta * ones)
    by_iso = _gradient_image(scene, "ball.iso", lambda base, theta: base - theta)
    assert np.abs(by_iso).sum() > 100.0
    assert np.allclose(by_samples, by_iso, rtol=1e-4, atol=1e-4 * np.abs(by_iso).max())


def test_forward_and_backward_agree():
    # Adjoint test over every sample and the iso value: <backward gradient, v> = forward along v.
    scene = _ball()
    params = mi.traverse(scene)
    weights = dv.loss_weights(RES)
    rng = np.random.default_rng(5)
    v_data, v_iso = rng.normal(size=(24, 24, 24)).astype(np.float32), 0.7
    data, iso = mi.TensorXf(dr.detach(params["ball.data"])), mi.Float(dr.detach(params["ball.iso"]))

    def loss(d, i):
        params["ball.data"], params["ball.iso"] = d, i
        params.update()
        return dr.sum(weights * mi.render(scene, params, spp=8, seed=3), axis=None)

    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    forward = loss(data + theta * mi.TensorXf(v_data), iso + theta * v_iso)
    dr.forward(theta)
    forward = float(dr.grad(forward).array[0])

    d, i = mi.TensorXf(data), mi.Float(iso)
    dr.enable_grad(d, i)
    dr.backward(loss(d, i))
    backward = float(np.sum(np.array(dr.grad(d)) * v_data) + np.array(dr.grad(i))[0] * v_iso)
    assert abs(forward) > 10.0
    assert abs(backward - forward) <= 1e-3 * abs(forward), (forward, backward)


def test_primal_is_iso_path():
    path, projective = (mt.load_dict(dv.silhouette_scene({"type": kind, "max_depth": 3}, res=RES))
                        for kind in ("iso_path", "iso_prb_projective"))
    a, b = (np.array(mi.render(s, spp=8, seed=3)) for s in (path, projective))
    assert a.mean() > 0.1
    assert np.abs(a - b).max() <= 1e-5 * max(1.0, np.abs(a).max())


def test_thin_lens_is_refused():
    d = dv.silhouette_scene({"type": "iso_prb_projective"}, res=8)
    d["sensor"].update({"type": "thinlens", "aperture_radius": 0.01, "focus_distance": 1.7})
    scene = mt.load_dict(d)
    params = mi.traverse(scene)
    dr.enable_grad(params["ball.iso"])
    params.update()
    with pytest.raises(ValueError, match="perspective or orthographic"):
        mi.render(scene, params, spp=1)
