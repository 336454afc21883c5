"""Volume summaries and iso suggestions (mitsuba_trilinear.analysis.summary, ``mitsuba-trilinear info``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear import cli
from mitsuba_trilinear.analysis.summary import describe, suggest_iso_values


def test_otsu_thresholds_separate_the_modes(rng):
    v = np.concatenate([rng.normal(-1000, 30, 50000), rng.normal(40, 20, 30000), rng.normal(700, 80, 8000)])
    low, high = suggest_iso_values(v)
    assert -1000 + 3 * 30 < low < 40 - 3 * 20 and 40 + 3 * 20 < high < 700 - 3 * 80
    (one,) = suggest_iso_values(np.concatenate([rng.normal(0, 1, 5000), rng.normal(10, 1, 5000)]), classes=2)
    assert 3 < one < 7
    assert suggest_iso_values(np.full(100, 3.0)) == [] and suggest_iso_values([np.nan, np.inf]) == []
    with_nan = np.concatenate([v, [np.nan] * 1000])
    assert suggest_iso_values(with_nan) == [low, high]


@pytest.mark.parametrize("kwargs, message", [
    ({"classes": 4}, "classes: expected 2 or 3, got 4"),
    ({"bins": 4}, "bins: expected an integer >= 8, got 4"),
])
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        suggest_iso_values(np.arange(10.0), **kwargs)


def test_describe_blobs_suggests_a_surface():
    vol = mt.data.blobs("cube", 33)
    values = vol.values.copy()
    values[0, 0, :3] = np.nan
    info = describe(mt.Volume(values, vol.spacing, vol.offset))
    assert info["resolution_xyz"] == [33, 33, 33] and info["non_finite"] == 3
    assert info["min"] < info["suggested_iso"][0]["iso"] < info["suggested_iso"][1]["iso"] < info["max"]
    # each suggestion gives a real surface
    for s in info["suggested_iso"]:
        assert 0 < s["above_fraction"] < 1
        hits = mt.Isosurface(vol, s["iso"]).intersect([[0.5, 0.5, 3.0]], [[0, 0, -1.0]])
        assert hits.hit.all()


def test_cli_info_text_json_and_raw(tmp_path, capsys):
    values = (np.random.default_rng(4).random((4, 5, 6)) * 1000).astype("<u2")
    raw = tmp_path / "scan.raw"
    raw.write_bytes(values.tobytes())
    assert cli.main(["info", str(raw), "--dims", "6,5,4", "--dtype", "uint16"]) == 0
    out = capsys.readouterr().out
    assert "samples     6 x 5 x 4 (x, y, z)" in out and "suggested   iso" in out
    assert cli.main(["info", str(raw), "--dims", "6,5,4", "--dtype", "uint16", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["max"] == float(values.max()) and len(info["suggested_iso"]) == 2


@pytest.mark.parametrize("argv, expect, status", [
    (["info", "{dir}/missing.npy"], "missing.npy: no such file", 1),
    (["info", "{dir}/scan.raw"], "scan.raw: raw data needs dims=(nx, ny, nz) and dtype=", 1),
    (["info", "{dir}/scan.raw", "--dims", "6,5"], "dims: expected three integers 'nx, ny, nz', got '6,5'", 2),
])
def test_cli_info_errors_are_one_line(tmp_path, capsys, argv, expect, status):
    (tmp_path / "scan.raw").write_bytes(bytes(240))
    assert cli.main([a.format(dir=tmp_path) for a in argv]) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err


def test_info_shows_oblique_axes_and_recorded_placement(capsys):
    nib = pytest.importorskip("nibabel")
    from pathlib import Path

    path = Path(nib.__file__).parent / "tests" / "data" / "example4d.nii.gz"
    if not path.is_file():
        pytest.skip("this nibabel wheel ships no test data")
    from mitsuba_trilinear.analysis.summary import describe, format_description

    text = format_description(describe(mt.load_volume(path, volume=0)))
    assert "axes        oblique: x, y, z along (-1, " in text
    assert "placement   recorded in the file" in text
    plain = format_description(describe(mt.Volume(np.arange(8.0).reshape(2, 2, 2))))
    assert "axes" not in plain and "placement   not recorded" in plain
