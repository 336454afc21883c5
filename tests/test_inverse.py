"""The inverse-rendering example, reduced (``mitsuba-trilinear inverse --quick``)."""

from __future__ import annotations

import json

import numpy as np

from mitsuba_trilinear.cli.main import main
from mitsuba_trilinear.examples import inverse
from mitsuba_trilinear.io.images import read_png


def test_quick_run_recovers_and_writes_its_outputs(tmp_path, capsys):
    assert main(["inverse", "--quick", "--out", str(tmp_path)]) == 0
    log = json.loads((tmp_path / "inverse.json").read_text())
    iso, data = log["iso"], log["data"]
    # the iso value moves from its start towards the target, and the images agree better
    assert abs(iso["final"]["iso"] - inverse.TARGET_ISO) < 0.6 * abs(inverse.START_ISO - inverse.TARGET_ISO)
    assert iso["loss"][-1] < 0.8 * iso["loss"][0]
    # the samples: the image loss falls
    assert data["loss"][-1] < data["loss"][0]
    assert data["final"]["rms"] < data["error"][0]["rms"] * 1.05
    for name in ("loss.png", "iso_views.png", "data_views.png"):
        assert read_png(tmp_path / name).ndim == 3
    sheet = read_png(tmp_path / "iso_views.png")
    quick = inverse.Settings.quick()
    assert sheet.shape[1] == quick.views * quick.res  # a column per view
    out = capsys.readouterr().out
    assert f"iso  {quick.iterations['iso']}:" in out and "wrote" in out


def test_bad_options_are_one_line_errors(tmp_path, capsys):
    # usage errors: exit status 2
    assert main(["inverse", "--out", str(tmp_path), "--problems", "shape"]) == 2
    assert "--problems: expected iso and/or data" in capsys.readouterr().err
    assert main(["inverse", "--out", str(tmp_path), "--integrator", "path"]) == 2
    assert "--integrator: expected iso_prb or iso_prb_projective" in capsys.readouterr().err
    assert main(["inverse", "--out", str(tmp_path), "--variant", "llvm_rgb"]) == 2
    assert "--variant: inverse rendering needs an AD variant" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_volume_error_measures():
    target = inverse.target_volume(8)
    same = inverse.volume_error(target, inverse.TARGET_ISO, target)
    assert same == {"iso_error": 0.0, "wrong_side": 0.0, "rms": 0.0}
    shifted = inverse.volume_error(target + 0.1, inverse.TARGET_ISO, target)
    assert np.isclose(shifted["rms"], 0.1) and 0 < shifted["wrong_side"] < 1
