"""Bad input through the command line: each case is one error line naming the problem, a
non-zero exit status and no output file (issue 5's list)."""

from __future__ import annotations

import numpy as np
import pytest

from mitsuba_trilinear import cli
from tests.helpers.dicom import ct_slice

SCENE = """<scene version="3.0.0">
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="8"/></film></sensor>
    <shape type="trilinear">{source}<float name="iso" value="{iso}"/></shape>
</scene>"""


def _two_series(folder):
    folder.mkdir()
    pixels = np.zeros((4, 4), np.int16)
    for k, series in enumerate(["1.2.3", "1.2.3", "4.5.6"]):
        ct_slice(folder / f"s{k}.dcm", float(k), pixels, series=series)


@pytest.fixture
def files(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.random((8, 8, 8)).astype(np.float32)
    np.save(tmp_path / "good.npy", v)
    (tmp_path / "trunc.npy").write_bytes((tmp_path / "good.npy").read_bytes()[:300])
    v.tofile(tmp_path / "v.raw")
    np.save(tmp_path / "nan.npy", np.full((4, 4, 4), np.nan, np.float32))
    np.save(tmp_path / "const.npy", np.ones((4, 4, 4), np.float32))
    return tmp_path


CASES = {
    "truncated": ('<string name="filename" value="trunc.npy"/>', 0.5, r"trunc.npy: truncated: its header claims shape \(8, 8, 8\)"),
    "raw dims": ('<string name="filename" value="v.raw"/><string name="dims" value="9, 8, 8"/>'
                 '<string name="dtype" value="float32"/>', 0.5, r"v.raw: 2048 bytes, expected 2304 for 9x8x8 float32"),
    "all NaN": ('<string name="filename" value="nan.npy"/>', 0.5, r"nan.npy: no finite samples"),
    "constant": ('<string name="filename" value="const.npy"/>', 1.0, r"const.npy: constant volume"),
    "iso outside": ('<string name="filename" value="good.npy"/>', 5.0,
                    r"good.npy: iso value 5 is outside the data range \[.*\]: the surface is empty"),
    "missing file": ('<string name="filename" value="nope.npy"/>', 0.5, r"nope.npy: no such file"),
    "two series": ('<string name="filename" value="series"/>', 0.5, r"series: holds 2 DICOM series"),
    "unknown format": ('<string name="filename" value="good.txt"/>', 0.5, r"good.txt: unsupported volume format"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_render_bad_input_is_one_line_and_no_file(case, files, capsys):
    source, iso, message = CASES[case]
    if case == "two series":
        _two_series(files / "series")
    scene = files / "scene.xml"
    scene.write_text(SCENE.format(source=source, iso=iso))
    out = files / "out.exr"
    status = cli.main(["render", str(scene), "-o", str(out), "--spp", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status != 0
    assert len(err) == 1 and err[0].startswith("mitsuba-trilinear: error: "), err
    assert __import__("re").search(message, err[0]), err[0]
    assert "Traceback" not in err[0]
    assert not out.exists() and not out.with_suffix(".png").exists()
    assert [p.name for p in files.iterdir() if p.name.startswith(".out") or p.name.startswith("out")] == []


@pytest.mark.parametrize("case", ["truncated", "missing file", "two series"])
def test_info_bad_input_is_one_line(case, files, capsys):
    if case == "two series":
        _two_series(files / "series")
    name = {"truncated": "trunc.npy", "all NaN": "nan.npy", "missing file": "nope.npy", "two series": "series"}[case]
    status = cli.main(["info", str(files / name)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status != 0 and len(err) == 1 and err[0].startswith("mitsuba-trilinear: error: "), err
    assert name in err[0]


def test_info_describes_an_all_nan_volume(files, capsys):
    """``info`` is for looking at files, so an all-NaN volume is described, not refused."""
    assert cli.main(["info", str(files / "nan.npy")]) == 0
    out = capsys.readouterr().out
    assert "non-finite  64 samples" in out and "suggested   none: no finite samples" in out


def test_render_missing_scene_and_debug_traceback(files, capsys):
    assert cli.main(["render", str(files / "none.xml"), "-o", str(files / "o.exr")]) != 0
    assert "none.xml: no such scene file" in capsys.readouterr().err
    (files / "scene.xml").write_text(SCENE.format(source='<string name="filename" value="trunc.npy"/>', iso=0.5))
    assert cli.main(["--debug", "render", str(files / "scene.xml"), "-o", str(files / "o.exr")]) != 0
    assert "Traceback" in capsys.readouterr().err
