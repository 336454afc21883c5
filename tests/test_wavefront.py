"""Renders through plugins/integrators/wavefront.py: the same bytes run after run and
whatever the thread count, Mitsuba's film weights, and tiles equal to the whole film."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear.plugins.integrators import wavefront as wf
from mitsuba_trilinear.scene import rendering, tiles


def _scene(integrator=None, film=None, sampler="independent", res=(29, 23)):
    vol = mt.data.blobs("cube", n=16)
    return mt.load_dict({
        "type": "scene",
        "integrator": integrator or {"type": "iso_path", "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at([3, 2, 4], [0, 0, 0], [0, 1, 0]),
                   "sampler": {"type": sampler, "sample_count": 4},
                   "film": film or {"type": "hdrfilm", "width": res[0], "height": res[1]}},
        "sky": {"type": "constant"},
        "blobs": {"type": "trilinear", "data": vol.values, "iso": 0.25,
                  "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2),
                  "bsdf": {"type": "diffuse"}},
        "ball": {"type": "sphere", "center": [1.2, 0.8, 0.0], "radius": 0.4, "bsdf": {"type": "roughconductor"}},
    })


def test_same_bytes_run_after_run_and_for_any_thread_count():
    scene = _scene()
    first = np.array(mi.render(scene, spp=4, seed=3))
    assert np.array_equal(first, np.array(mi.render(scene, spp=4, seed=3)))
    threads = dr.thread_count()
    try:
        dr.set_thread_count(1)
        alone = np.array(mi.render(scene, spp=4, seed=3))
    finally:
        dr.set_thread_count(threads)
    assert np.array_equal(first, alone)
    assert not np.array_equal(first, np.array(mi.render(scene, spp=4, seed=4)))


def test_keyed_sampler_draws_what_the_independent_sampler_draws():
    count = 1000
    reference = mi.load_dict({"type": "independent", "seed": 11})
    reference.seed(5, count)
    expected = [np.array(reference.next_1d()) for _ in range(3)]
    keys = np.array([0, 1, 7, 500, 999, 3], dtype=np.uint32)
    keyed = wf.KeyedSampler(11, 4, mi.UInt32(keys))
    keyed.seed(5, len(keys))
    for column in expected:
        np.testing.assert_array_equal(np.array(keyed.next_1d()), column[keys])
    assert wf.base_seed(reference) == 11
    with pytest.raises(ValueError, match="needs the 'independent' sampler, got StratifiedSampler"):
        wf.base_seed(mi.load_dict({"type": "stratified"}))


@pytest.mark.parametrize("film", [
    {"sample_border": True},
    {"pixel_format": "rgba", "rfilter": {"type": "lanczos"}, "crop_offset_x": 3, "crop_width": 12},
    {"pixel_format": "luminance"},
], ids=["sample_border", "lanczos-rgba-crop", "luminance"])
def test_the_image_is_mitsubas_own_render_up_to_the_order_of_additions(film):
    # Mitsuba's C++ render of the same integrator, samples and film: the same camera
    # samples and film semantics, only the order of the film's additions differs.
    scene = _scene(film={"type": "hdrfilm", "width": 21, "height": 15, **film})
    ours = type(scene.integrator())

    class MitsubaFilm(ours):
        render = mi.SamplingIntegrator.render

    props = mi.Properties()
    props["max_depth"] = 4
    mine = np.array(mi.render(scene, spp=4, seed=2))
    theirs = np.array(mi.render(scene, integrator=MitsubaFilm(props), spp=4, seed=2))
    assert mine.shape == theirs.shape
    np.testing.assert_allclose(mine, theirs, rtol=1e-5, atol=2e-6)
    assert not np.array_equal(mine, np.array(mi.render(scene, spp=4, seed=3)))


@pytest.mark.parametrize("rfilter", ["gaussian", "box", "tent", "mitchell"])
def test_film_sums_are_mitsubas_image_block(rfilter):
    # Same samples into Mitsuba's image block and into ours: equal up to the order of additions.
    film = mi.load_dict({"type": "hdrfilm", "width": 19, "height": 13, "rfilter": {"type": rfilter},
                         "crop_offset_x": 3, "crop_offset_y": 2, "crop_width": 13, "crop_height": 9})
    film.prepare([])
    n = 13 * 9 * 8
    rng = np.random.default_rng(1)
    pixel = np.arange(n) // 8
    pos = mi.Point2f(mi.Float((pixel % 13 + 3 + rng.random(n)).astype(np.float32)),
                     mi.Float((pixel // 13 + 2 + rng.random(n)).astype(np.float32)))
    channels = [mi.Float(rng.normal(size=n).astype(np.float32)) for _ in range(3)] + [mi.Float(1.0)]
    block = film.create_block()
    r = wf.reach(film)
    if r == 0:  # Mitsuba's box filter puts a sample at its pixel's corner
        pos = mi.Point2f(dr.floor(pos.x), dr.floor(pos.y))
    block.put(pos, channels)
    ours = np.array(wf._accumulate(film, pos, channels, wf.Window(0, 0, 13, 9), r, wf.Window(0, 0, 13, 9), 8))
    ours = ours.reshape(9, 13, 4)
    np.testing.assert_allclose(ours, np.array(block.tensor()), rtol=1e-5, atol=2e-5)


@pytest.mark.parametrize("case", ["gaussian, crop window, AOVs", "box"])
def test_tiles_equal_the_whole_film_bit_for_bit(case):
    # (the default film and iso_path: tests/test_ray.py and test_render_command_tiles below)
    film = {"type": "hdrfilm", "width": 29, "height": 23}
    integrator = None
    if case == "box":
        film["rfilter"] = {"type": "box"}
    else:
        film.update(crop_offset_x=4, crop_offset_y=3, crop_width=21, crop_height=17)
        integrator = {"type": "iso_aov", "aovs": "dd:depth,nn:sh_normal,c:cell", "img": {"type": "iso_path"}}
    scene = _scene(integrator, film)
    sensor = scene.sensors()[0]
    width, height = (int(v) for v in sensor.film().crop_size())
    whole = np.array(wf.render_block(scene.integrator(), scene, sensor, 9, 3))
    # odd sizes and offsets, so that the windows' lanes fall differently into SIMD packets
    for x, w in ((0, 7), (7, 5), (12, width - 12)):
        for y, h in ((0, 3), (3, height - 3)):
            part = np.array(wf.render_block(scene.integrator(), scene, sensor, 9, 3, wf.Window(x, y, w, h)))
            assert np.array_equal(part, whole[y:y + h, x:x + w]), (case, x, y)
    full = rendering.render_passes(scene, 8, 5, 0)
    banded = rendering.render_passes(scene, 8, 5, 0,
                                     render_pass=tiles.tiled_passes(scene, sensor, tiles.tile_windows(width, height, 4)))
    assert banded.names == full.names and banded.spp == full.spp == 8
    assert np.array_equal(banded.image, full.image)


def test_tile_errors_name_the_problem():
    assert [(w.y, w.height) for w in tiles.tile_windows(10, 7, 3)] == [(0, 2), (2, 3), (5, 2)]
    with pytest.raises(ValueError, match="tiles: 8 tiles need a film at least 8 pixels high, got 7"):
        tiles.tile_windows(10, 7, 8)
    with pytest.raises(ValueError, match="tiles"):
        tiles.tile_windows(10, 7, 0)
    scene = _scene(sampler="stratified")
    with pytest.raises(ValueError, match="needs the 'independent' sampler"):
        tiles.check_tileable(scene, scene.sensors()[0])
    scene = _scene({"type": "iso_prb"})
    with pytest.raises(ValueError, match="integrator 'iso_prb' cannot render tiles"):
        tiles.check_tileable(scene, scene.sensors()[0])
    scene = _scene()
    with pytest.raises(ValueError, match="lies outside the film's crop"):
        wf.render_block(scene.integrator(), scene, scene.sensors()[0], 0, 1, wf.Window(20, 0, 10, 5))


def test_render_command_tiles(tmp_path, capsys):
    from mitsuba_trilinear import cli
    from mitsuba_trilinear.io.images import read_exr
    from tests.helpers.animation import SMALL, copy_scene

    scene = copy_scene(tmp_path / "scene")
    assert cli.main(["render", str(scene), "-o", str(tmp_path / "whole.exr"), *SMALL]) == 0
    assert cli.main(["render", str(scene), "-o", str(tmp_path / "tiled.exr"), "--tiles", "5", *SMALL]) == 0
    whole, tiled = read_exr(tmp_path / "whole.exr"), read_exr(tmp_path / "tiled.exr")
    assert {k: v.tobytes() for k, v in tiled.items()} == {k: v.tobytes() for k, v in whole.items()}
    capsys.readouterr()
    for extra, message in ((["--tiles", "0"], "--tiles: expected an integer >= 1, got 0"),
                           (["--tiles", "25"], "--tiles: 25 tiles need a film at least 25 pixels high, got 24"),
                           (["--ray"], "--ray: render needs --tiles N"),
                           (["--workers", "2"], "--workers: needs --ray")):
        out = tmp_path / "bad.exr"
        assert cli.main(["render", str(scene), "-o", str(out), *SMALL, *extra]) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (extra, err)
        assert not out.exists()
    strat = scene.with_name("stratified.xml")
    strat.write_text(scene.read_text().replace('<sampler type="independent">', '<sampler type="stratified">'))
    assert cli.main(["render", str(strat), "-o", str(tmp_path / "bad.exr"), "--tiles", "2", *SMALL]) != 0
    assert "--tiles: a film window needs the 'independent' sampler, got StratifiedSampler" in capsys.readouterr().err
