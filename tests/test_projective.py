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
FD_SPP, AD_SPP = 256, 64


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


@pytest.mark.parametrize("name", ["iso", "to_world"])
def test_silhouettes_of_a_large_sparse_scan_read_its_stored_bricks(name, monkeypatch):
    # A scan too large to store every brick or to offer its samples as a parameter: the
    # silhouette search reads the stored records (the bricks next to the surface are kept
    # for it), not a float32 copy of every sample, and the derivative stays right.
    from mitsuba_trilinear.grid import accel, samples
    from mitsuba_trilinear.plugins import trilinear
    from mitsuba_trilinear.plugins.base import iso_shapes

    monkeypatch.setattr(samples, "ALL_BRICKS_SAMPLES", 1000)
    monkeypatch.setattr(trilinear, "DATA_PARAM_SAMPLES", 1000)
    scenes = []

    def load():
        scenes.append(_ball())
        return scenes[-1]

    move, eps = MOVES[name]
    r = dv.directional_derivatives(load, move, eps, spp=FD_SPP, ad_spp=AD_SPP)
    assert abs(r["fd"]) > 100.0
    _check(r)
    shape = iso_shapes(scenes[0])[0]
    surf = shape.isosurface
    assert "data" not in shape._params  # no copy of the samples was made
    assert surf.occupied_bricks < surf.stored_bricks < np.prod(accel.brick_shape(surf.volume.resolution, 4))


def test_iso_prb_misses_the_silhouette_term():
    move, eps = MOVES["iso"]
    r = dv.directional_derivatives(lambda: _ball("iso_prb"), move, eps, spp=FD_SPP, ad_spp=AD_SPP, modes=("forward",))
    assert abs(r["forward"] - r["fd"]) > 0.3 * abs(r["fd"]), r


@pytest.mark.parametrize("kind, cut", [
    ("trilinear", {"clip_min": [0.55, 0.55, 0.3], "clip_max": [1.0, 1.0, 0.9]}),
    ("tetrahedral", {"clip_point": [0.5, 0.5, 0.55], "clip_normal": [0, 0, 1]}),
], ids=["trilinear-box", "tetrahedral-plane"])
def test_cut_silhouettes(kind, cut):
    # Notched by a box (the silhouette runs along its faces), or cut open towards the camera:
    # the rim, where rays start inside the ball, bounds what is seen of the inner wall, and
    # the faceted tet ball holds a sliver of outer wall there (two silhouettes in a pixel).
    load = (lambda: _ball(**cut)) if kind == "trilinear" else (lambda: _tet_ball(**cut))
    r = dv.directional_derivatives(load, dv.translation_move("ball", (0.3, 0.2, 1.0)), 5e-2,
                                   spp=FD_SPP, ad_spp=AD_SPP)
    _check(r)


def test_mitsuba_shape_behind_an_isosurface():
    # Mitsuba's own silhouette term for a sphere that the ball partly hides: the hidden part
    # must not count (the sensor's view is tested against the isosurface too).
    def load():
        d = dv.silhouette_scene({"type": "iso_prb_projective", "max_depth": 2, "sppi": 0}, res=RES, spp=16,
                                sampler="stratified")
        d["sphere"] = {"type": "sphere", "to_world": mi.ScalarTransform4f().translate([0.75, 0.6, 0.1]).scale(0.2),
                       "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.2, 0.2]}}}
        return mt.load_dict(d)

    r = dv.directional_derivatives(load, dv.translation_move("sphere", (1.0, 0.5, 0.0)), 2e-2,
                                   spp=FD_SPP, ad_spp=AD_SPP)
    assert abs(r["fd"]) > 100.0
    _check(r, tol=0.1)  # Mitsuba's silhouette samples are noisier than the lattice


def test_exact_identities():
    # Forward along (every sample + theta, iso + theta) leaves the field minus iso unchanged:
    # a zero image (the trilinear weights sum to 1), interior and silhouette terms alike.
    # And the adjoint test over all samples and the iso value: <backward gradient, v> is
    # the forward derivative along v (same seed, same samples).
    scene = _ball()
    params = mi.traverse(scene)
    weights = dv.loss_weights(RES)
    data, iso = mi.TensorXf(dr.detach(params["ball.data"])), mi.Float(dr.detach(params["ball.iso"]))

    def render(d, i):
        params["ball.data"], params["ball.iso"] = d, i
        params.update()
        return mi.render(scene, params, spp=16, seed=3)

    def forward(v_data: np.ndarray, v_iso: float) -> mi.TensorXf:
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        image = render(data + theta * mi.TensorXf(v_data), iso + theta * dr.opaque(mi.Float, v_iso))
        dr.forward(theta)
        return dr.grad(image)

    ones = np.ones((24, 24, 24), np.float32)
    by_iso = np.array(forward(0 * ones, 1.0))
    assert np.abs(by_iso).sum() > 100.0
    assert np.abs(np.array(forward(ones, 1.0))).max() <= 1e-4 * np.abs(by_iso).max()

    v_data, v_iso = np.random.default_rng(5).normal(size=(24, 24, 24)).astype(np.float32), 0.7
    along = float(dr.sum(weights * forward(v_data, v_iso), axis=None).array[0])
    d, i = mi.TensorXf(data), mi.Float(iso)
    dr.enable_grad(d, i)
    dr.backward(dr.sum(weights * render(d, i), axis=None))
    adjoint = float(np.sum(np.array(dr.grad(d)) * v_data) + np.array(dr.grad(i))[0] * v_iso)
    assert abs(along) > 10.0
    assert abs(adjoint - along) <= 1e-3 * abs(along), (along, adjoint)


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
    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    params["ball.iso"] = dr.detach(params["ball.iso"]) + theta
    params.update()
    image = mi.render(scene, params, spp=1)  # noqa: F841 (kept: it holds the AD graph)
    with pytest.raises(ValueError, match="perspective or orthographic"):
        dr.forward(theta)
