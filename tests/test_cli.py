"""The ``mitsuba-trilinear`` command: render, demo, errors, and the EXR / PNG it writes."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")
mt = pytest.importorskip("mitsuba_trilinear")

from mitsuba_trilinear import cli, data  # noqa: E402
from mitsuba_trilinear.examples import demo  # noqa: E402
from mitsuba_trilinear.io import images as image  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"
PREFIX = "mitsuba-trilinear: "


@pytest.fixture
def scene_dir(tmp_path):
    """A copy of scenes/blobs_cube.xml with its data, plus variants of it, in ``tmp_path/scenes``."""
    target = tmp_path / "scenes"
    (target / "data").mkdir(parents=True)
    shutil.copy(SCENES / "blobs_cube.xml", target)
    shutil.copy(SCENES / "data" / "blobs_cube.npy", target / "data")
    text = (target / "blobs_cube.xml").read_text()
    variants = {
        "path.xml": text.replace('<integrator type="iso_path">', '<integrator type="path">'),
        "ptracer.xml": text.replace('<integrator type="iso_path">', '<integrator type="ptracer">'),
        "missing_volume.xml": text.replace("data/blobs_cube.npy", "data/absent.npy"),
        "broken.xml": text.replace("</scene>", ""),
        "nofilm.xml": re.sub(r"<film .*?</film>", "", text, flags=re.S),
        "nosensor.xml": re.sub(r"<sensor .*?</sensor>", "", text, flags=re.S),
        "aov.xml": text.replace('<integrator type="iso_path">',
                                '<integrator type="iso_aov"><string name="aovs" value="dd:depth"/><integrator type="iso_path">', 1)
                       .replace("</integrator>", "</integrator></integrator>", 1),
        "included_integrator.xml": re.sub(r'<integrator type="iso_path">.*?</integrator>',
                                          '<include filename="integrator.xml"/>', text, flags=re.S),
    }
    for name, content in variants.items():
        assert content != text
        (target / name).write_text(content)
    (target / "integrator.xml").write_text('<scene version="3.0.0"><integrator type="iso_path"/></scene>')
    return target


def _run(capsys, *args) -> tuple[int, str, str]:
    rc = cli.main([str(a) for a in args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*")) if folder.exists() else []


SMALL = ("--spp", "2", "-D", "res=16")


def test_render_writes_exr_with_metadata_and_png(scene_dir, tmp_path, capsys):
    out = tmp_path / "out" / "cube.exr"
    rc, stdout, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", out, *SMALL, "-D", "iso=0.35")
    assert rc == 0, stderr
    assert stderr == ""
    assert _files(out.parent) == ["cube.exr", "cube.png"]  # nothing else (no temporary files)
    assert str(out) in stdout

    channels = image.read_exr(out)
    assert set(channels) == {"R", "G", "B", "A"}
    for plane in channels.values():
        assert plane.shape == (16, 16) and plane.dtype == np.float32 and np.all(np.isfinite(plane))
    assert channels["A"].min() > 0.99  # every pixel sees the floor or the sky
    rgb = np.stack([channels[c] for c in "RGB"], axis=-1)
    # the orange blobs make red clearly exceed blue somewhere
    assert (rgb[..., 0] - rgb[..., 2]).max() > 0.1

    header = image.read_exr_header(out)
    assert header["iso"] == "0.35"
    assert header["spp"] == "2"
    assert header["passes"] == "2" and "interrupted" not in header
    assert header["method"] == "interval"
    assert header["normals"] == "smooth"
    assert header["integrator"] == "iso_path"
    assert header["mitsuba_trilinear_version"] == mt.__version__
    assert header["parameters"] == "res=16 iso=0.35"
    assert float(header["render_time_s"]) > 0

    png = image.read_png(out.with_suffix(".png"))
    assert png.shape == (16, 16, 3) and png.dtype == np.uint8
    np.testing.assert_array_equal(png, image.tonemap(rgb))


def test_define_changes_the_scene(scene_dir, tmp_path, capsys):
    outs = {}
    for iso in (0.6, 0.2):
        outs[iso] = tmp_path / f"iso{iso}.exr"
        rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", outs[iso], *SMALL, "-D", f"iso={iso}")
        assert rc == 0, stderr
    a, b = (image.read_exr(outs[iso])["R"] for iso in (0.6, 0.2))
    assert np.abs(a - b).max() > 0.05  # bigger blobs at the lower iso value
    assert image.read_exr_header(outs[0.2])["iso"] == "0.2"
    rc, _, _ = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", tmp_path / "r12.exr", "--spp", "1", "-D", "res=12")
    assert rc == 0 and image.read_exr(tmp_path / "r12.exr")["R"].shape == (12, 12)


def test_render_maps_path_integrator_with_one_line_notice(scene_dir, tmp_path, capsys):
    out = tmp_path / "p.exr"
    rc, _, stderr = _run(capsys, "render", scene_dir / "path.xml", "-o", out, *SMALL)
    assert rc == 0
    assert stderr.splitlines() == [
        PREFIX + "note: integrator 'path' replaced by 'iso_path' with the same parameters, "
        "because Mitsuba's 'path' cannot see trilinear isosurfaces"
    ]
    assert image.read_exr_header(out)["integrator"] == "iso_path"


FAILURES = {
    "missing scene": (["render", "{dir}/nope.xml", "-o", "{out}"], "nope.xml: no such scene file"),
    "bad -D value": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "-D", "iso=abc"], 'could not parse floating point value "abc"'),
    "-D without =": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "-D", "iso"], "expected name=value"),
    "unused -D": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "-D", "isso=0.3"], "unused parameters"),
    "non-finite iso": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "-D", "iso=inf"], "'iso': expected a finite number"),
    "missing volume": (["render", "{dir}/missing_volume.xml", "-o", "{out}"], "absent.npy: no such file"),
    "broken xml": (["render", "{dir}/broken.xml", "-o", "{out}"], "not well-formed XML"),
    "ptracer": (["render", "{dir}/ptracer.xml", "-o", "{out}"], "integrator 'ptracer'"),
    "unknown variant": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--variant", "llvm_ad_nope"], "unknown Mitsuba variant 'llvm_ad_nope'"),
    "bad spp": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--spp", "0"], "--spp: expected an integer >= 1, got 0"),
    "not exr": (["render", "{dir}/blobs_cube.xml", "-o", "{outdir}/x.png"], "must be an .exr file"),
    "no command": ([], "missing command"),
    "unknown option": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--fast"], "unrecognized arguments: --fast"),
    "unknown --iso shape": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--iso", "nope=0.3"],
                            "--iso: no trilinear shape 'nope'; the scene's trilinear shapes: blobs"),
    "bad --iso": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--iso", "blobs=abc"], "--iso: expected VALUE or NAME=VALUE"),
    "infinite --iso": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--iso", "inf"], "--iso: expected a finite number"),
    "bad --res": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--res", "0x5"], "--res: expected W or WxH"),
    "bad --res text": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--res", "big"], "--res: expected W or WxH"),
    "--res without film": (["render", "{dir}/nofilm.xml", "-o", "{out}", "--res", "8"], "the first <sensor> has no <film>"),
    "--res without sensor": (["render", "{dir}/nosensor.xml", "-o", "{out}", "--res", "8"], "the scene file has no <sensor>"),
    "unknown --aovs": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--aovs", "depth,foo"], "--aovs: unknown AOV type 'foo' in entry 'foo'; known types: "),
    "empty --aovs": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--aovs", ","], "--aovs: expected AOV entries"),
    "repeated --aovs": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--aovs", "depth,depth"], "--aovs: AOV name 'depth' is used twice"),
    "--aovs, integrator included": (["render", "{dir}/included_integrator.xml", "-o", "{out}", "--aovs", "depth"],
                                    "cannot add AOVs: the scene file has no <integrator> (it may be in an included file)"),
    "negative seed": (["render", "{dir}/blobs_cube.xml", "-o", "{out}", "--spp", "1", "-D", "res=8", "--seed", "-1"],
                      "seed: expected an integer in [0, 4294967295], got -1"),
}


#: The cases that the command line alone decides: usage errors, exit status 2 (the others: 1).
USAGE_FAILURES = {"-D without =", "bad spp", "not exr", "no command", "unknown option", "bad --iso", "infinite --iso",
                  "bad --res", "bad --res text", "unknown --aovs", "empty --aovs", "repeated --aovs", "negative seed"}


@pytest.mark.parametrize("case", list(FAILURES))
def test_failures_print_one_line_and_leave_no_file(case, scene_dir, tmp_path, capsys):
    args, expected = FAILURES[case]
    outdir = tmp_path / "out"
    fill = {"dir": scene_dir, "out": outdir / "x.exr", "outdir": outdir}
    rc, stdout, stderr = _run(capsys, *[a.format(**fill) for a in args])
    assert rc == (2 if case in USAGE_FAILURES else 1)
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(PREFIX + "error: ")
    assert expected in lines[0]
    assert "Traceback" not in stderr
    assert _files(outdir) == []


def _readme_status_rows() -> dict[int, str]:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    return {int(m.group(1)): m.group(2) for m in re.finditer(r"^\| (\d+) \| (.*) \|$", text, flags=re.M)}


def test_readme_exit_status_table_is_what_the_command_does(scene_dir, tmp_path, capsys):
    from mitsuba_trilinear.cli.common import BAD_INPUT, INTERRUPTED, USAGE

    rows = _readme_status_rows()
    assert sorted(rows) == sorted({0, BAD_INPUT, USAGE, INTERRUPTED})
    # the usage row's option examples, run: each is refused with status 2 before the scene loads
    examples = re.findall(r"`(--[a-z]+ [^`]+)`", rows[USAGE])
    assert len(examples) >= 4, examples
    for example in examples:
        rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", tmp_path / "out" / "x.exr",
                             *example.split())
        assert rc == USAGE, (example, stderr)
        assert stderr.startswith(PREFIX + "error: ") and stderr.count("\n") == 1, stderr
    assert not (tmp_path / "out").exists()


def test_failed_png_write_leaves_neither_file(scene_dir, tmp_path, capsys, monkeypatch):
    from mitsuba_trilinear.io.atomic import atomic_path

    def broken_png(path, *args, **kwargs):  # fails half-way, like a full disk
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"partial")
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(image, "write_png", broken_png)
    out = tmp_path / "out" / "x.exr"
    rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", out, *SMALL)
    assert rc == 1 and stderr.startswith(PREFIX + "error: ") and "No space left" in stderr
    assert _files(out.parent) == []


def test_debug_shows_traceback(scene_dir, tmp_path, capsys):
    rc, _, stderr = _run(capsys, "--debug", "render", scene_dir / "missing_volume.xml", "-o", tmp_path / "x.exr")
    assert rc == 1
    assert "Traceback" in stderr
    assert stderr.splitlines()[-1].startswith(PREFIX + "error: ")


def test_console_script_entry_point_and_exit_status(tmp_path):
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["scripts"]["mitsuba-trilinear"] == "mitsuba_trilinear.cli:main"
    # a separate process shows the real exit status and stderr
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-m", "mitsuba_trilinear.cli", "render", str(tmp_path / "none.xml"), "-o", str(tmp_path / "o.exr")],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [f"{PREFIX}error: {tmp_path / 'none.xml'}: no such scene file"]
    assert _files(tmp_path) == []


def test_demo_writes_every_paper_image(tmp_path, capsys):
    out = tmp_path / "demo"
    rc, stdout, stderr = _run(capsys, "demo", "--out", out, "--res", "12", "--spp", "1")
    assert rc == 0, stderr
    expected = [demo.output_stem(a, iso) for a in demo.ARRANGEMENTS for iso in data.BLOB_ISO_VALUES[a]]
    assert len(expected) == 6
    from mitsuba_trilinear.data import scans as datasets

    scan = ["ct_stent.exr", "ct_stent.png"] if datasets.available("stent") else []
    assert _files(out) == sorted([f"{s}.exr" for s in expected] + [f"{s}.png" for s in expected]
                                 + ["contact_sheet.png"] + scan)
    assert f"{len(expected)} images" in stdout and "contact sheet" in stdout
    assert "blobs_cube_iso0.6.exr" in _files(out) and "blobs_tetrahedron_iso0.15.png" in _files(out)
    for stem in expected:
        assert str(out / f"{stem}.exr") in stdout
    header = image.read_exr_header(out / "blobs_tetrahedron_iso0.25.exr")
    assert header["iso"] == "0.25" and header["spp"] == "1" and header["normals"] == "smooth"
    assert image.read_exr(out / "blobs_cube_iso0.15.exr")["R"].shape == (12, 12)
    # the three iso values give three different images
    reds = [image.read_exr(out / f"blobs_cube_iso{iso:g}.exr")["R"] for iso in data.BLOB_ISO_VALUES["cube"]]
    assert np.abs(reds[0] - reds[1]).max() > 1e-3 and np.abs(reds[1] - reds[2]).max() > 1e-3


# --------------------------------------------------------------------------
# image.py on its own
# --------------------------------------------------------------------------


def test_exr_round_trip_keeps_names_values_and_metadata(tmp_path):
    rng = np.random.default_rng(5)
    pixels = rng.normal(size=(5, 7, 5)).astype(np.float32)
    names = ["R", "G", "B", "dd.T", "nn.X"]
    path = image.write_exr(tmp_path / "a.exr", pixels, names, metadata={"iso": 0.5, "note": "x y"})
    back = image.read_exr(path)
    assert sorted(back) == sorted(names)
    for i, name in enumerate(names):
        np.testing.assert_array_equal(back[name], pixels[:, :, i])
    header = image.read_exr_header(path)
    assert header["iso"] == "0.5" and header["note"] == "x y"
    with pytest.raises(ValueError, match="reserved"):
        image.write_exr(tmp_path / "b.exr", pixels, names, metadata={"channels": "no"})
    with pytest.raises(ValueError, match="5 channels but 2 names"):
        image.write_exr(tmp_path / "b.exr", pixels, ["R", "G"])
    assert _files(tmp_path) == ["a.exr"]


def test_tonemap_is_clipped_srgb():
    linear = np.array([0.0, 0.0031308, 0.2, 1.0, 4.0, -1.0, np.nan])
    assert image.tonemap(linear).tolist() == [0, 10, 124, 255, 255, 0, 0]
    assert image.tonemap(np.array([0.5]), exposure=1.0).tolist() == [255]


def test_unusable_backend_is_one_line_error(scene_dir, tmp_path, capsys):
    import drjit as dr

    if dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("a CUDA device is usable here")
    out = tmp_path / "out" / "x.exr"
    rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", out, "--variant", "cuda_ad_rgb")
    assert rc == 1
    (line,) = stderr.splitlines()
    assert line.startswith(PREFIX + "error: cannot start Mitsuba variant 'cuda_ad_rgb'")
    assert _files(out.parent) == []
    assert mi.variant() == "llvm_ad_rgb"  # the failed switch left the variant as it was


# --------------------------------------------------------------------------
# render: passes, progress, Ctrl-C, --iso, --res, --aovs, empty surfaces
# --------------------------------------------------------------------------


def test_iso_override_both_forms(scene_dir, tmp_path, capsys):
    scene = scene_dir / "blobs_cube.xml"
    outs = {name: tmp_path / f"{name}.exr" for name in ("define", "all", "named", "order")}
    for name, extra in [("define", ["-D", "iso=0.2"]), ("all", ["--iso", "0.2"]), ("named", ["--iso", "blobs=0.2"]),
                        ("order", ["--iso", "blobs=0.5", "--iso", "0.3", "--iso", "blobs=0.2"])]:
        rc, _, stderr = _run(capsys, "render", scene, "-o", outs[name], *SMALL, *extra)
        assert rc == 0, stderr
        assert image.read_exr_header(outs[name])["iso"] == "0.2"
    reference = image.read_exr(outs["define"])
    for name in ("all", "named", "order"):  # the same picture as the scene's own iso parameter
        np.testing.assert_allclose(image.read_exr(outs[name])["R"], reference["R"], atol=1e-6)
    default = tmp_path / "default.exr"
    assert _run(capsys, "render", scene, "-o", default, *SMALL)[0] == 0
    assert np.abs(image.read_exr(default)["R"] - reference["R"]).max() > 0.05


def test_res_sets_the_film_size(scene_dir, tmp_path, capsys):
    out = tmp_path / "wide.exr"
    # -D res=16 is then unused by the scene; that is no error
    rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", out, *SMALL, "--res", "24x16")
    assert rc == 0, stderr
    assert {plane.shape for plane in image.read_exr(out).values()} == {(16, 24)}
    assert image.read_png(out.with_suffix(".png")).shape == (16, 24, 3)
    square = tmp_path / "square.exr"
    assert _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", square, "--spp", "1", "--res", "10")[0] == 0
    assert image.read_exr(square)["R"].shape == (10, 10)


def test_aovs_add_channels_with_plausible_values(scene_dir, tmp_path, capsys):
    out = tmp_path / "aov.exr"
    rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", out, *SMALL, "--aovs", "depth,normal,cell")
    assert rc == 0, stderr
    channels = image.read_exr(out)
    assert set(channels) == {"R", "G", "B", "A", "depth.T", "normal.X", "normal.Y", "normal.Z", "cell.I"}
    assert image.read_exr_header(out)["integrator"] == "iso_aov"
    cell, depth = channels["cell.I"], channels["depth.T"]
    on_surface = cell >= 0
    assert 0 < on_surface.sum() < cell.size  # blobs and floor both in view
    assert np.all(depth[on_surface] > 0)
    # the camera is about 5.7 from the origin and the blobs lie within [-1, 1]^3
    # (the scene's gaussian filter blends floor depths into silhouette pixels)
    assert 4.0 < np.median(depth[on_surface]) < 7.5
    normal = np.stack([channels[f"normal.{c}"] for c in "XYZ"], axis=-1)
    lengths = np.linalg.norm(normal[on_surface], axis=-1)
    assert np.median(lengths) > 0.9  # unit normals (a filter may blend a few at silhouettes)
    # the colour is the wrapped integrator's: the same as without --aovs
    plain = tmp_path / "plain.exr"
    assert _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", plain, *SMALL)[0] == 0
    np.testing.assert_allclose(channels["R"], image.read_exr(plain)["R"], atol=1e-5)


def test_aovs_join_an_existing_iso_aov(scene_dir, tmp_path, capsys):
    out = tmp_path / "more.exr"
    rc, _, stderr = _run(capsys, "render", scene_dir / "aov.xml", "-o", out, *SMALL, "--aovs", "position")
    assert rc == 0, stderr
    assert set(image.read_exr(out)) == {"R", "G", "B", "A", "dd.T", "position.X", "position.Y", "position.Z"}


def _interrupt_second_pass(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = mi.render

    def render(*args, **kwargs):
        calls.append(kwargs.get("spp"))
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C during the second pass
        return real(*args, **kwargs)

    monkeypatch.setattr(mi, "render", render)
    return calls


def test_ctrl_c_writes_nothing_by_default(scene_dir, tmp_path, capsys, monkeypatch):
    calls = _interrupt_second_pass(monkeypatch)
    out = tmp_path / "out" / "x.exr"
    rc, stdout, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", out, "--spp", "32", "-D", "res=16")
    assert rc == 130 and len(calls) == 2
    assert stderr.splitlines() == [PREFIX + "error: interrupted; no file written (--keep-partial writes the passes done)"]
    assert stdout == "" and _files(out.parent) == []


def test_ctrl_c_with_keep_partial_writes_the_passes_done(scene_dir, tmp_path, capsys, monkeypatch):
    calls = _interrupt_second_pass(monkeypatch)
    out = tmp_path / "out" / "x.exr"
    rc, stdout, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", out, "--spp", "32", "-D", "res=16",
                              "--keep-partial")
    assert rc == 130 and calls == [2, 2]
    assert stderr.splitlines() == [PREFIX + f"error: interrupted after 1 pass; {out} holds their 2 spp"]
    assert "interrupted" in stdout and _files(out.parent) == ["x.exr", "x.png"]
    header = image.read_exr_header(out)
    assert (header["spp"], header["passes"], header["interrupted"]) == ("2", "1", "true")
    assert np.all(np.isfinite(image.read_exr(out)["R"]))


def test_progress_bar_on_a_terminal_only(scene_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", tmp_path / "a.exr", "--spp", "16", "-D", "res=8")
    assert rc == 0
    # a redraw per report (before the first pass and after each of the 16), one line in all
    assert stderr.count("\r") >= 17 and "16/16 passes, 16/16 spp" in stderr and "ETA" in stderr
    assert stderr.endswith("\n") and stderr.count("\n") == 1
    rc, _, stderr = _run(capsys, "render", scene_dir / "blobs_cube.xml", "-o", tmp_path / "b.exr", "--spp", "4", "-D", "res=8",
                         "--quiet")
    assert rc == 0 and stderr == ""


def test_empty_surface_is_an_error_unless_allowed(scene_dir, tmp_path, capsys):
    scene = scene_dir / "blobs_cube.xml"
    out = tmp_path / "out" / "x.exr"
    for extra in (["--iso", "5"], ["-D", "iso=5"], ["--iso", "0.3", "--iso", "blobs=-1"]):
        rc, _, stderr = _run(capsys, "render", scene, "-o", out, *SMALL, *extra)
        assert rc == 1, extra
        (line,) = stderr.splitlines()
        assert line.startswith(PREFIX + "error: ") and "outside the data range" in line and "--allow-empty" in line
        assert _files(out.parent) == []
    rc, _, stderr = _run(capsys, "render", scene, "-o", out, *SMALL, "--iso", "5", "--allow-empty")
    assert rc == 0
    (line,) = stderr.splitlines()
    assert line.startswith(PREFIX + "note: ") and "outside the data range" in line
    # an empty surface at load that --iso replaces is no problem
    rc, _, stderr = _run(capsys, "render", scene, "-o", out, *SMALL, "-D", "iso=5", "--iso", "0.3")
    assert rc == 0 and stderr == ""
    assert image.read_exr_header(out)["iso"] == "0.3"
