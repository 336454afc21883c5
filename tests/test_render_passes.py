"""Rendering in passes (scene.render_passes / render_image), the progress bar, the Image object, and the AOV
grammar behind --aovs."""

from __future__ import annotations

import io

import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear import data
from mitsuba_trilinear.io import images as image
from mitsuba_trilinear.plugins.integrators.aovs import format_aovs, parse_aovs
from mitsuba_trilinear.progress import Progress
from mitsuba_trilinear.scene import (
    MIN_PASSES,
    IsoIntegratorError,
    RenderBar,
    RenderProgress,
    SinglePassNote,
    plan_passes,
    render_passes,
    rendering,
)

T = mi.ScalarTransform4f
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _scene_dict(integrator: dict | None = None, sampler: str = "independent", size: int = 16) -> dict:
    vol = data.blobs("cube", n=16)
    return {
        "type": "scene",
        "integrator": integrator or {"type": "iso_path", "max_depth": 4},
        "sensor": {
            "type": "perspective",
            "to_world": T().look_at([3, 2, 4], [0, 0, 0], [0, 1, 0]),
            "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
            "sampler": {"type": sampler, "sample_count": 4},
        },
        "sky": {"type": "constant"},
        "blobs": {"type": "trilinear", "data": vol.values, "iso": 0.25,
                  "to_world": T().translate([-1, -1, -1]).scale(2), "bsdf": {"type": "roughplastic"}},
    }


@pytest.fixture(scope="module")
def tiny():
    return mt.load_dict(_scene_dict())


# --------------------------------------------------------------------------
# splitting into passes
# --------------------------------------------------------------------------


def test_plan_passes_examples():
    assert plan_passes(64) == (4, 16)
    assert plan_passes(100) == (5, 20)  # 16..19 do not divide 100
    assert plan_passes(17) == (1, 17)  # a prime: one sample per pass
    assert plan_passes(8) == (1, 8)  # fewer than 16 samples: one per pass
    assert plan_passes(1) == (1, 1)
    assert plan_passes(4096) == (256, 16)
    assert plan_passes(64, independent=False) == (64, 1)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="spp"):
            plan_passes(bad)


def test_plan_passes_rule_by_brute_force():
    for spp in range(1, 301):
        per_pass, passes = plan_passes(spp)
        assert per_pass * passes == spp
        assert passes >= min(spp, MIN_PASSES)
        larger = [k for k in range(per_pass + 1, spp + 1) if spp % k == 0 and spp // k >= min(spp, MIN_PASSES)]
        assert larger == [], (spp, per_pass)


# --------------------------------------------------------------------------
# render_passes
# --------------------------------------------------------------------------


def test_progress_is_reported_before_and_after_every_pass(tiny):
    seen: list[RenderProgress] = []
    before = tiny.sensors()[0].sampler().sample_count()
    result = render_passes(tiny, spp=32, progress=seen.append)
    assert [p.passes_done for p in seen] == list(range(17))
    assert [p.spp_done for p in seen] == list(range(0, 33, 2))
    assert all(p.passes == 16 and p.spp == 32 for p in seen)
    elapsed = [p.elapsed_s for p in seen]
    assert elapsed == sorted(elapsed) and elapsed[-1] > 0
    # no estimate until a pass after the first (which compiles) is timed
    assert seen[0].eta_s is None and seen[1].eta_s is None
    assert all(p.eta_s is not None and p.eta_s >= 0 for p in seen[2:]) and seen[-1].eta_s == 0
    assert (result.spp, result.passes, result.interrupted) == (32, 16, False)
    assert result.names == ["R", "G", "B"] and result.image.shape == (16, 16, 3)
    assert result.seconds >= elapsed[-1]
    # the passes set spp on the sensor's sampler; its own count comes back
    assert tiny.sensors()[0].sampler().sample_count() == before
    assert render_passes(tiny).spp == before


def _rms(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) ** 2)))


def test_averaged_passes_match_one_render_within_noise(tiny):
    passes = render_passes(tiny, spp=64, seed=3).image
    one = np.array(mt.render(tiny, spp=64, seed=1))
    other = np.array(mt.render(tiny, spp=64, seed=2))
    noise = _rms(one, other)  # two independent 64 spp renders
    assert noise > 1e-3  # the scene is noisy enough for the comparison to mean something
    # a mean of 16 passes of 4 spp is a 64 spp estimate: as far from a 64 spp
    # render as another one is (a sum, or 16 copies of one seed, would be far off)
    assert _rms(passes, one) < 1.4 * noise
    assert abs(passes.mean() - one.mean()) < 0.05 * one.mean()
    # one pass is exactly mi.render with the seed given
    np.testing.assert_array_equal(render_passes(tiny, spp=1, seed=7).image, np.array(mt.render(tiny, spp=1, seed=7)))


def _interrupt_on_call(monkeypatch, call: int, wrapped: bool = False) -> list[int]:
    calls: list[int] = []
    real = mi.render

    def render(*args, **kwargs):
        calls.append(kwargs.get("seed"))
        if len(calls) == call:
            if wrapped:  # what drjit.custom makes of Ctrl-C inside the integrator
                try:
                    raise KeyboardInterrupt
                except KeyboardInterrupt as exc:
                    raise RuntimeError("drjit.custom(...): error while performing a custom operation") from exc
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(mi, "render", render)
    return calls


def test_interrupt_propagates_by_default(tiny, monkeypatch):
    calls = _interrupt_on_call(monkeypatch, 2)
    before = tiny.sensors()[0].sampler().sample_count()
    with pytest.raises(KeyboardInterrupt):
        render_passes(tiny, spp=32)
    assert len(calls) == 2
    assert tiny.sensors()[0].sampler().sample_count() == before


@pytest.mark.parametrize("wrapped", [False, True])
def test_keep_partial_returns_the_passes_done(tiny, monkeypatch, wrapped):
    calls = _interrupt_on_call(monkeypatch, 4, wrapped)
    result = render_passes(tiny, spp=32, keep_partial=True)
    assert (result.spp, result.passes, result.interrupted) == (6, 3, True)
    assert len(set(calls)) == 4  # every pass has its own seed
    monkeypatch.undo()
    expected = np.mean([np.array(mt.render(tiny, spp=2, seed=s)) for s in calls[:3]], axis=0)
    np.testing.assert_allclose(result.image, expected, rtol=1e-5, atol=1e-6)


def test_keep_partial_without_a_finished_pass_still_raises(tiny, monkeypatch):
    _interrupt_on_call(monkeypatch, 1)
    with pytest.raises(KeyboardInterrupt):
        render_passes(tiny, spp=32, keep_partial=True)


def test_other_samplers_render_one_pass_with_a_note():
    stratified = mt.load_dict(_scene_dict(sampler="stratified"))
    seen = []
    with pytest.warns(SinglePassNote, match="one pass"):
        result = render_passes(stratified, spp=16, progress=seen.append)
    assert (result.spp, result.passes) == (16, 1)
    assert [p.passes_done for p in seen] == [0, 1]


def test_aov_only_integrator_gets_its_channel_names():
    aov = mt.load_dict(_scene_dict({"type": "iso_aov", "aovs": "dd:depth,cc:cell"}))
    result = render_passes(aov, spp=2)
    assert result.names == ["dd.T", "cc.I"] and result.image.shape == (16, 16, 2)
    depth, cell = result.image[..., 0], result.image[..., 1]
    assert (cell >= 0).any() and (depth[cell >= 0] > 0).all()


def test_refusals_and_bad_arguments(tiny):
    vol = data.blobs("cube", n=8)
    plain = mi.load_dict({**_scene_dict({"type": "path"}),
                          "blobs": {"type": "trilinear", "data": mi.TensorXf(vol.values), "iso": 0.25}})
    with pytest.raises(IsoIntegratorError, match="'path'"):
        render_passes(plain, spp=1)
    with pytest.raises(IsoIntegratorError):
        mt.render_image(plain, spp=1)
    for kwargs, message in [({"spp": 0}, "spp"), ({"seed": -1}, "seed"), ({"seed": 2**32}, "seed"),
                            ({"sensor": 3}, "sensor: index 3")]:
        with pytest.raises(ValueError, match=message):
            render_passes(tiny, **kwargs)


# --------------------------------------------------------------------------
# render_image and Image
# --------------------------------------------------------------------------


def test_render_image_displays_and_writes(tiny, tmp_path):
    img = mt.render_image(tiny, spp=8, seed=2, note="x")
    assert isinstance(img, image.Image) and img.shape == (16, 16)
    assert list(img.channels) == ["R", "G", "B"]
    meta = img.metadata
    assert (meta["spp"], meta["passes"], meta["seed"], meta["note"], meta["iso"]) == ("8", "8", "2", "x", "0.25")
    assert "interrupted" not in meta
    assert img.rgb.shape == (16, 16, 3) and img.rgb.mean() > 0

    png = img._repr_png_()
    assert png.startswith(PNG_SIGNATURE)
    (tmp_path / "shown.png").write_bytes(png)
    np.testing.assert_array_equal(image.read_png(tmp_path / "shown.png"), image.tonemap(img.rgb))
    img.exposure = 2.0
    assert img._repr_png_() != png

    exr, preview = img.write(tmp_path / "out" / "a.exr")
    back = image.read_exr(exr)
    for name in "RGB":
        np.testing.assert_array_equal(back[name], img.channels[name])
    assert image.read_exr_header(exr)["passes"] == "8"
    np.testing.assert_array_equal(image.read_png(preview), image.tonemap(img.rgb, 2.0))
    assert "16x16" in repr(img) and "8 spp" in repr(img)
    # the one-shot render keeps returning a tensor
    assert isinstance(mt.render(tiny, spp=1), mi.TensorXf)


def test_render_image_progress_true_draws_a_bar(tiny, capsys):
    mt.render_image(tiny, spp=2, progress=True)
    err = capsys.readouterr().err
    # the first report, then the other 2 passes, then the closing redraw: one line, ended
    assert err.count("\r") >= 3 and "2/2 passes, 2/2 spp" in err and "done" in err
    assert err.endswith("\n") and err.count("\n") == 1


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _frames(stream: io.StringIO) -> list[str]:
    return [f.rstrip() for f in stream.getvalue().split("\r")[1:]]


def test_render_bar_shows_passes_spp_time_and_eta():
    stream = _Terminal()
    with RenderBar(stream) as bar:
        bar(RenderProgress(0, 4, 0, 64, 0.0, None))
        bar(RenderProgress(2, 4, 32, 64, 75.0, 75.0))
        bar(RenderProgress(4, 4, 64, 64, 4000.0, 0.0))
    frames = _frames(stream)
    assert frames[0].startswith("rendering [") and frames[0].endswith("] 0/4 passes, 0/64 spp, 00:00, ETA --")
    assert frames[1].endswith("] 2/4 passes, 32/64 spp, 01:15, ETA 01:15")
    assert frames[-1].endswith("] 4/4 passes, 64/64 spp, 1:06:40, done")
    assert stream.getvalue().endswith("\n") and stream.getvalue().count("\n") == 1


def test_progress_draws_only_where_asked():
    # show=None: a bar on a terminal only; show=True: anywhere; show=False: never
    for stream, show, drawn in [(_Terminal(), None, True), (io.StringIO(), None, False),
                                (io.StringIO(), True, True), (_Terminal(), False, False)]:
        with Progress("work", "steps", 2, stream=stream, show=show) as bar:
            bar.step("a")
            bar.step("b")
        text = stream.getvalue()
        assert ("2/2 steps" in text and "\r" in text) if drawn else text == "", (show, text)
    # lines=True: one plain line per step where no bar is drawn (a log), none with show=False
    log = io.StringIO()
    with Progress("bench", "steps", 2, stream=log, lines=True) as bar:
        bar.step("a")
        bar.step("b")
    first, second = log.getvalue().splitlines()
    assert first.startswith("bench: 1/2 steps, 00:00, a") and second.startswith("bench: 2/2 steps, ")
    assert "\r" not in log.getvalue()
    quiet = io.StringIO()
    Progress("bench", "steps", 1, stream=quiet, show=False, lines=True).step("a")
    assert quiet.getvalue() == ""


# --------------------------------------------------------------------------
# the one AOV grammar (iso_aov's 'aovs', --aovs, load_file_with(aovs=...))
# --------------------------------------------------------------------------


def test_aov_grammar_names_and_errors():
    assert parse_aovs("depth,position,normal,cell") == [("depth", "depth"), ("position", "position"),
                                                        ("normal", "sh_normal"), ("cell", "cell")]
    assert parse_aovs(" dd:depth  albedo,nn:normal ") == [("dd", "depth"), ("albedo", "albedo"), ("nn", "sh_normal")]
    assert format_aovs(parse_aovs("depth,normal")) == "depth:depth,normal:sh_normal"
    assert parse_aovs("") == []
    for bad, message in [("foo", "--aovs: unknown AOV type 'foo' in entry 'foo'; known types: "),
                         ("depth,dd:depth,depth", "--aovs: AOV name 'depth' is used twice"),
                         ("", "--aovs: expected AOV entries"), ("a.b:depth", "the name must be letters"),
                         ("a:b:c", "invalid AOV entry 'a:b:c'"), (":uv", "invalid AOV entry ':uv'")]:
        with pytest.raises(ValueError, match=message):
            parse_aovs(bad, "--aovs", required=True)


def test_seeds_of_passes_differ_and_start_at_the_seed(tiny, monkeypatch):
    calls = _interrupt_on_call(monkeypatch, 0)  # never interrupts
    render_passes(tiny, spp=16, seed=5)
    assert calls[0] == 5 and len(set(calls)) == 16
    first = list(calls)
    calls.clear()
    render_passes(tiny, spp=16, seed=6)
    assert not set(first) & set(calls)  # neighbouring seeds share no pass
    assert rendering._SEED_STRIDE % 2 == 1
