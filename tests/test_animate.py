"""``mitsuba-trilinear animate``: turntable, iso sweep and time series frames, resume, Ctrl-C, video, bad input.

Frames are 24x24 at 4 spp of scenes/blobs_cube.xml. The identity checks compare
pixels exactly (renders give the same bytes run after run, see tests/test_wavefront.py).
"""

from __future__ import annotations

import io
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")
mt = pytest.importorskip("mitsuba_trilinear")

from mitsuba_trilinear import cli  # noqa: E402
from mitsuba_trilinear.cli import animate  # noqa: E402
from mitsuba_trilinear.io.images import read_exr, read_exr_header  # noqa: E402
from mitsuba_trilinear.plugins.trilinear import TrilinearShape  # noqa: E402
from mitsuba_trilinear.scene import load_file_with  # noqa: E402
from mitsuba_trilinear.scene.animation import Animator, turntable_plan  # noqa: E402
from tests.helpers.animation import ROOT, SMALL, copy_scene, files, pixels, run_cli  # noqa: E402

#: The camera of scenes/blobs_cube.xml (its lookat) and its shapes' bounding box.
ORIGIN = np.array([3.0, 2.2, 4.2])
BBOX = (np.array([-20.0, -1.0, -20.0]), np.array([20.0, 4.0, 20.0]))


@pytest.fixture(scope="module")
def turntable(tmp_path_factory):
    """A 4-frame turntable: (scene path, output folder) shared by the tests that only read it."""
    root = tmp_path_factory.mktemp("turntable")
    scene = copy_scene(root / "scene")
    out = root / "frames"
    assert cli.main(["animate", str(scene), "-o", str(out), "--turntable", "4", *SMALL]) == 0
    return scene, out


def test_turntable_frames_follow_the_analytic_orbit(turntable):
    scene, out = turntable
    assert files(out) == [f"frame_{k:04d}.{ext}" for k in range(4) for ext in ("exr", "png")]
    centre = (BBOX[0] + BBOX[1]) / 2
    images = []
    for k in range(4):
        header = read_exr_header(out / f"frame_{k:04d}.exr")
        theta = 2 * math.pi * k / 4
        # right-handed rotation about +y (the scene's up) through the bounding-box centre
        d = ORIGIN - centre
        expected = centre + np.array([d[0] * math.cos(theta) + d[2] * math.sin(theta), d[1],
                                      -d[0] * math.sin(theta) + d[2] * math.cos(theta)])
        got = np.array([float(v) for v in header["camera_origin"].split(",")])
        np.testing.assert_allclose(got, expected, atol=1e-5)
        assert header["frame"] == str(k) and header["frames"] == "4" and header["seed"] == str(k)
        assert float(header["turntable_angle_deg"]) == 90.0 * k
        images.append(read_exr(out / f"frame_{k:04d}.exr")["R"])
    assert all(np.abs(images[0] - im).mean() > 1e-3 for im in images[1:])  # the views differ

    # the view direction turns with the camera, distance and elevation stay
    loaded = load_file_with(scene, {}, film_size=(24, 24))
    animator = Animator(loaded)
    np.testing.assert_array_equal(animator.axis, [0, 1, 0])
    base = animator.base_to_world
    for frame in turntable_plan(4).frames:
        m = animator.camera_to_world(frame.angle)
        c, s = math.cos(math.radians(frame.angle)), math.sin(math.radians(frame.angle))
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        np.testing.assert_allclose(m[:3, :3], rot @ base[:3, :3], atol=1e-6)
    # a full turn comes back to the start
    np.testing.assert_allclose(animator.camera_to_world(360.0), base, atol=1e-6)


def test_a_frame_alone_equals_that_frame_of_the_full_run(turntable, tmp_path, capsys):
    scene, out = turntable
    alone = tmp_path / "alone"
    rc, stdout, _ = run_cli(capsys, "animate", scene, "-o", alone, "--turntable", "4", "--frame", "2", *SMALL)
    assert rc == 0 and "wrote 1 frame to" in stdout
    assert files(alone) == ["frame_0002.exr", "frame_0002.png"]
    assert pixels(alone / "frame_0002.exr") == pixels(out / "frame_0002.exr")

    # --seed S: frame k uses S + k
    rc, _, _ = run_cli(capsys, "animate", scene, "-o", tmp_path / "seeded", "--turntable", "4", "--frame", "1",
                       "--seed", "5", *SMALL)
    assert rc == 0 and read_exr_header(tmp_path / "seeded" / "frame_0001.exr")["seed"] == "6"


def test_iso_sweep_frames_are_the_render_command_at_each_value(tmp_path, capsys):
    scene = copy_scene(tmp_path / "scene")
    out = tmp_path / "sweep"
    rc, _, _ = run_cli(capsys, "animate", scene, "-o", out, "--iso-sweep", "blobs=0.3:0.6:4", *SMALL)
    assert rc == 0
    values = np.linspace(0.3, 0.6, 4)
    for k, iso in enumerate(values):
        header = read_exr_header(out / f"frame_{k:04d}.exr")
        assert header["iso_shapes"] == "blobs" and float(header["iso"]) == pytest.approx(iso, abs=5e-6)
        assert header["animation"] == "iso-sweep blobs=0.3:0.6:4" and header["seed"] == str(k)
    # frame 2 is `render --iso v --seed 2`: the sweep changes only the iso value
    rc, _, _ = run_cli(capsys, "render", scene, "-o", tmp_path / "single.exr", "--iso", repr(float(values[2])),
                       "--seed", "2", *SMALL)
    assert rc == 0
    assert pixels(tmp_path / "single.exr") == pixels(out / "frame_0002.exr")
    # without a name the sweep sets every isosurface shape
    rc, _, _ = run_cli(capsys, "animate", scene, "-o", tmp_path / "all", "--iso-sweep", "0.3:0.6:4", "--frame", "3",
                       *SMALL)
    header = read_exr_header(tmp_path / "all" / "frame_0003.exr")
    assert rc == 0 and header["iso"] == "0.6" and header["animated_value"] == "0.6"


def test_resume_renders_only_missing_and_partial_frames(turntable, tmp_path, capsys):
    scene, full = turntable
    out = tmp_path / "frames"
    shutil.copytree(full, out)
    for name in ("frame_0002.exr", "frame_0002.png"):
        (out / name).unlink()
    (out / "frame_0003.exr").write_bytes((full / "frame_0003.exr").read_bytes()[:500])  # a cut-off file
    (out / ".frame_0001.abc123.exr").write_bytes(b"half")  # an atomic write's leftover: never a frame
    before = {n: (out / n).stat().st_mtime_ns for n in ("frame_0000.exr", "frame_0001.exr")}
    rc, stdout, _ = run_cli(capsys, "animate", scene, "-o", out, "--turntable", "4", "--resume", *SMALL)
    assert rc == 0 and "wrote 2 frames" in stdout and "2 already there" in stdout
    assert {n: (out / n).stat().st_mtime_ns for n in before} == before
    for k in range(4):
        assert pixels(out / f"frame_{k:04d}.exr") == pixels(full / f"frame_{k:04d}.exr")

    # frames of another animation are not taken for this one's
    rc, _, err = run_cli(capsys, "animate", scene, "-o", out, "--turntable", "8", "--resume", *SMALL)
    assert rc == 1 and "--resume" in err and "another animation" in err and err.count("\n") == 1


def test_ctrl_c_keeps_only_finished_frames(tmp_path, capsys, monkeypatch):
    scene = copy_scene(tmp_path / "scene")
    out = tmp_path / "frames"
    real = animate.render_frame
    calls = []

    def interrupted_third(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(animate, "render_frame", interrupted_third)
    rc, _, err = run_cli(capsys, "animate", scene, "-o", out, "--turntable", "4", *SMALL)
    assert rc == 130 and "interrupted" in err and "2 frames" in err and err.count("\n") == 1
    assert files(out) == ["frame_0000.exr", "frame_0000.png", "frame_0001.exr", "frame_0001.png"]


def test_sigint_in_a_real_process_exits_130_with_complete_frames(tmp_path):
    scene = copy_scene(tmp_path / "scene")
    out = tmp_path / "frames"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    command = [sys.executable, "-m", "mitsuba_trilinear.cli", "animate", str(scene), "-o", str(out),
               "--turntable", "200", "--res", "24", "--spp", "64", "--quiet"]
    # a child of a non-interactive shell may inherit an ignored SIGINT: restore the default
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (out / "frame_0001.exr").exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "interrupted" in err and "--resume" in err
    names = files(out)
    frames = [n for n in names if n.endswith(".exr")]
    assert 2 <= len(frames) < 200 and names == sorted(n for f in frames for n in (f, f[:-4] + ".png"))
    for name in frames:  # every frame left is whole
        assert read_exr(out / name)["R"].shape == (24, 24)


def test_video_of_the_frames(turntable, tmp_path, capsys):
    from mitsuba_trilinear.io.video import video_frame_count

    scene, full = turntable
    out = tmp_path / "frames"
    shutil.copytree(full, out)
    video = tmp_path / "turn.mp4"
    rc, stdout, _ = run_cli(capsys, "animate", scene, "-o", out, "--turntable", "4", "--resume", "--video", video, *SMALL)
    assert rc == 0 and f"wrote {video}" in stdout
    assert video.stat().st_size > 0 and video_frame_count(video) == 4
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".turn")]  # no temporary file left


def test_video_without_imageio_ffmpeg_names_the_extra(tmp_path, capsys, monkeypatch):
    scene = copy_scene(tmp_path / "scene")
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails
    rc, _, err = run_cli(capsys, "animate", scene, "-o", tmp_path / "f", "--turntable", "2", "--video", tmp_path / "v.mp4",
                         *SMALL)
    assert rc == 1 and '--video' in err and 'pip install ".[video]"' in err and err.count("\n") == 1
    assert not (tmp_path / "f").exists() and not (tmp_path / "v.mp4").exists()


@pytest.fixture
def fake_series(monkeypatch):
    """Trilinear shapes as a 3-volume series whose volume k has iso value ISOS[k] (until real series land)."""
    isos = [0.3, 0.45, 0.6]
    monkeypatch.setattr(TrilinearShape, "frame_count", len(isos), raising=False)
    monkeypatch.setattr(TrilinearShape, "set_frame", lambda self, k: self.set_iso(isos[k]), raising=False)
    return isos


def test_time_series_plays_every_volume(tmp_path, capsys, fake_series):
    scene = copy_scene(tmp_path / "scene")
    out = tmp_path / "series"
    rc, _, _ = run_cli(capsys, "animate", scene, "-o", out, "--time-series", *SMALL)
    assert rc == 0
    for k, iso in enumerate(fake_series):
        header = read_exr_header(out / f"frame_{k:04d}.exr")
        assert header["series_frame"] == str(k) and header["frames"] == "3"
        assert float(header["iso"]) == pytest.approx(iso)
    rc, _, err = run_cli(capsys, "animate", scene, "-o", tmp_path / "x", "--time-series", "--frame", "3", *SMALL)
    assert rc == 1 and "--frame 3" in err and "[0, 2]" in err and not (tmp_path / "x").exists()


def _has_series() -> bool:
    return hasattr(TrilinearShape, "set_frame")


@pytest.mark.xfail(not _has_series(), reason="time series (issue 12 part 3) not merged yet", strict=True)
def test_time_series_of_a_4d_nifti_equals_each_volume_rendered_alone(tmp_path, capsys):
    nib = pytest.importorskip("nibabel")
    scene = copy_scene(tmp_path / "scene")
    blobs = np.load(ROOT / "scenes" / "data" / "blobs_cube.npy")  # [z, y, x]
    volumes = [blobs * s for s in (1.0, 0.8, 0.6)]
    series = np.stack([v.transpose(2, 1, 0) for v in volumes], axis=-1).astype(np.float32)  # NIfTI: x, y, z, t
    nib.save(nib.Nifti1Image(series, np.eye(4)), scene.parent / "data" / "series.nii.gz")
    for k, v in enumerate(volumes):
        nib.save(nib.Nifti1Image(v.transpose(2, 1, 0).astype(np.float32), np.eye(4)),
                 scene.parent / "data" / f"volume{k}.nii.gz")
    text = scene.read_text()
    # the unit placement, as for the .npy: only the file changes
    (scene.parent / "series.xml").write_text(text.replace(
        '<string name="filename" value="data/blobs_cube.npy"/>',
        '<string name="filename" value="data/series.nii.gz"/><string name="placement" value="unit"/>'))
    rc, _, err = run_cli(capsys, "animate", scene.parent / "series.xml", "-o", tmp_path / "frames", "--time-series",
                         "-D", "iso=0.3", *SMALL)
    assert rc == 0, err
    for k in range(3):
        single = scene.parent / f"single{k}.xml"
        single.write_text(text.replace(
            '<string name="filename" value="data/blobs_cube.npy"/>',
            f'<string name="filename" value="data/volume{k}.nii.gz"/><string name="placement" value="unit"/>'))
        rc, _, _ = run_cli(capsys, "render", single, "-o", tmp_path / f"single{k}.exr", "-D", "iso=0.3",
                           "--seed", str(k), *SMALL)
        assert rc == 0
        assert pixels(tmp_path / f"single{k}.exr") == pixels(tmp_path / "frames" / f"frame_{k:04d}.exr")


BAD = {
    "turntable 0": (["--turntable", "0"], "--turntable: expected an integer >= 1, got 0"),
    "turntable negative": (["--turntable", "-3"], "--turntable: expected an integer >= 1, got -3"),
    "empty sweep": (["--iso-sweep", "1:1:0"], "--iso-sweep"),
    "reversed sweep": (["--iso-sweep", "0.6:0.3:4"], "reversed"),
    "one frame, two values": (["--iso-sweep", "0.3:0.6:1"], "expected N >= 2"),
    "sweep syntax": (["--iso-sweep", "0.3:0.6"], "expected [NAME=]START:STOP:N"),
    "sweeps of two lengths": (["--iso-sweep", "0.3:0.6:4", "--iso-sweep", "blobs=0.3:0.5:3"], "one N"),
    "unknown shape": (["--iso-sweep", "nope=0.3:0.6:4"], "--iso-sweep: no isosurface shape 'nope'"),
    "empty surface": (["--iso-sweep", "0.3:5:3"], "--allow-empty"),
    "no series": (["--time-series"], "--time-series: the scene has no isosurface shape with more than one volume"),
    "frame outside": (["--turntable", "4", "--frame", "4"], "--frame 4: expected a frame index in [0, 3]"),
    "negative frame": (["--turntable", "4", "--frame", "-1"], "--frame -1"),
    "no mode": ([], "one of the arguments --turntable --iso-sweep --time-series is required"),
    "two modes": (["--turntable", "4", "--time-series"], "not allowed with argument"),
    "seed too large": (["--turntable", "4", "--seed", str(2**32 - 2)], "--seed"),
    "workers without ray": (["--turntable", "4", "--workers", "2"], "--workers: needs --ray"),
    "no workers": (["--turntable", "4", "--ray", "--workers", "0"], "--workers: expected an integer >= 1, got 0"),
    "negative retries": (["--turntable", "4", "--ray", "--retries", "-1"], "--retries: expected an integer >= 0"),
    "video of missing frames": (["--turntable", "4", "--frame", "1", "--video", "v.mp4"], "--video: needs every frame"),
    "video suffix": (["--turntable", "4", "--video", "out.gif"], "--video out.gif: expected an .mp4 file"),
    "unreachable ray": (["--turntable", "4", "--ray", "127.0.0.1:1"], "--ray 127.0.0.1:1: no Ray cluster reachable"),
}


#: Decided by the command line alone: usage errors, exit status 2 (the others need the scene, files or Ray: 1).
USAGE = {"turntable 0", "turntable negative", "empty sweep", "reversed sweep", "one frame, two values", "sweep syntax",
         "sweeps of two lengths", "frame outside", "negative frame", "no mode", "two modes", "seed too large",
         "workers without ray", "no workers", "negative retries", "video suffix"}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_and_writes_nothing(case, tmp_path, capsys):
    scene = copy_scene(tmp_path / "scene")
    extra, message = BAD[case]
    out = tmp_path / "frames"
    rc, stdout, err = run_cli(capsys, "animate", scene, "-o", out, *extra, *SMALL)
    assert rc == (2 if case in USAGE else 1), (stdout, err)
    assert err.count("\n") == 1 and err.startswith("mitsuba-trilinear: error: "), err
    assert message in err, err
    assert not out.exists()
    assert files(tmp_path) == ["scene"]


def test_progress_bar_counts_frames():
    stream = io.StringIO()
    with animate._FrameBar(2, show=True, stream=stream) as bar:
        for frame in turntable_plan(2).frames:
            bar.frame_done(frame)
    text = stream.getvalue()
    assert "animating" in text and "2/2 frames" in text and "frame 1 (180 deg)" in text


def test_help_lists_animate(capsys):
    rc, stdout, _ = run_cli(capsys, "--help")
    assert rc == 0 and re.search(r"\banimate\b", stdout)


# --------------------------------------------------------------------------
# The example series: scenes/blobs_series.xml and its committed frames
# --------------------------------------------------------------------------

SERIES_SCENE = ROOT / "scenes" / "blobs_series.xml"
SERIES_FILES = sorted((ROOT / "scenes" / "data" / "blobs_merge").glob("frame_*.npy"))


def test_committed_series_equals_its_generator():
    fresh = mt.data.blobs_merging(32, 20)
    assert [p.name for p in SERIES_FILES] == [f"frame_{k:02d}.npy" for k in range(20)]
    for path, volume in zip(SERIES_FILES, fresh):
        committed = np.load(path, allow_pickle=False)
        assert committed.dtype == np.float16 and committed.shape == (32, 32, 32)
        # float16 rounding (half an ulp, 2^-11 relative), and numpy's exp differing in the last bits
        # across CPUs may round to the neighbouring float16: one ulp; 2^-24 is the smallest subnormal
        np.testing.assert_allclose(committed.astype(np.float32), volume.values, rtol=2.0**-10, atol=2.0**-24)
    assert (volume.spacing, volume.offset) == ((2 / 31,) * 3, (-1.0,) * 3)


def test_series_merges_four_blobs_into_one_body_inside_the_grid():
    ndimage = pytest.importorskip("scipy.ndimage")
    series = mt.data.blobs_merging(32, 20)
    iso = 0.25
    counts = [ndimage.label(v.values > iso)[1] for v in series]
    assert counts[0] == 4 and counts[-1] == 1 and counts == sorted(counts, reverse=True)
    for v in series:  # no frame's surface is cut by the grid box (the scene's default iso and a bit below)
        faces = [v.values[0], v.values[-1], v.values[:, 0], v.values[:, -1], v.values[:, :, 0], v.values[:, :, -1]]
        assert max(f.max() for f in faces) < 0.2
    # the centres: the tetrahedron's, spread 1.4x at the start and 0.55x at the end, a quarter turn about +y
    tet = mt.data.BLOB_CENTRES["tetrahedron"]
    np.testing.assert_allclose(mt.data.merging_centres(0.0), 1.4 * tet, atol=1e-12)
    np.testing.assert_allclose(mt.data.merging_centres(1.0), 0.55 * tet[:, [2, 1, 0]] * [1, 1, -1], atol=1e-12)
    with pytest.raises(ValueError, match=r"t: expected a time in \[0, 1\], got 1.5"):
        mt.data.merging_centres(1.5)
    with pytest.raises(ValueError, match="frames"):
        mt.data.blobs_merging(8, 1)


def test_write_blobs_merging(tmp_path):
    paths = mt.data.write_blobs_merging(tmp_path / "frames", n=6, frames=3)
    assert [p.name for p in paths] == ["frame_00.npy", "frame_01.npy", "frame_02.npy"]
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [p.name for p in paths]  # no temporary files
    for path, volume in zip(paths, mt.data.blobs_merging(6, 3)):
        np.testing.assert_array_equal(np.load(path), volume.values.astype(np.float16))


def test_series_scene_loads_every_committed_frame():
    scene = mt.load_file(SERIES_SCENE, res=8)
    (shape,) = mt.iso_shapes(scene)
    assert (shape.frame_count, shape.frame, shape.iso) == (20, 0, 0.25)
    assert mi.traverse(scene)["blobs.frame"] == 0
    last = mt.load_file(SERIES_SCENE, res=8, frame=19)
    (shape,) = mt.iso_shapes(last)
    assert shape.frame == 19
    np.testing.assert_array_equal(shape.series.frame(19).values, np.load(SERIES_FILES[19]).astype(np.float32))


def test_animate_the_series_scene_equals_single_renders_of_its_frames(tmp_path, capsys):
    small = ["--res", "16", "--spp", "2", "--quiet"]
    out = tmp_path / "series"
    rc, _, err = run_cli(capsys, "animate", SERIES_SCENE, "-o", out, "--time-series", *small)
    assert rc == 0, err
    assert files(out) == [f"frame_{k:04d}.{ext}" for k in range(20) for ext in ("exr", "png")]
    for k in (0, 19):
        header = read_exr_header(out / f"frame_{k:04d}.exr")
        assert (header["series_frame"], header["frames"], header["seed"]) == (str(k), "20", str(k))
        single = tmp_path / f"single{k}.exr"
        rc, _, err = run_cli(capsys, "render", SERIES_SCENE, "-o", single, "-D", f"frame={k}", "--seed", str(k), *small)
        assert rc == 0, err
        assert pixels(single) == pixels(out / f"frame_{k:04d}.exr")
    assert pixels(out / "frame_0000.exr") != pixels(out / "frame_0019.exr")


def test_a_frame_outside_a_count_the_scene_set_is_not_a_usage_error():
    """--frame is checked against the plan: a count from the command line alone (turntable,
    iso sweep) makes a bad index a usage error; one the scene set (a series' length, the
    topology changes of a sweep) does not (``Plan.from_scene``)."""
    from types import SimpleNamespace

    from mitsuba_trilinear.cli.animate import _chosen
    from mitsuba_trilinear.cli.common import CliError, UsageError
    from mitsuba_trilinear.scene.animation import (Sweep, iso_sweep_plan, time_series_plan,
                                                   topology_sweep_plan, turntable_plan)

    change = SimpleNamespace(value=0.4, below=float(np.nextafter(np.float32(0.4), np.float32(0))),
                             above=float(np.nextafter(np.float32(0.4), np.float32(1))))
    plans = {"turntable": (turntable_plan(4), UsageError),
             "iso sweep": (iso_sweep_plan([Sweep(None, 0.3, 0.6, 4)]), UsageError),
             "time series": (time_series_plan(3), CliError),
             "at changes": (topology_sweep_plan(Sweep(None, 0.3, 0.6, 8), [change]), CliError)}
    for name, (plan, error) in plans.items():
        assert [f.index for f in _chosen(SimpleNamespace(frame=[1]), plan)] == [1], name
        with pytest.raises(CliError, match=rf"--frame {len(plan)}: expected a frame index") as caught:
            _chosen(SimpleNamespace(frame=[len(plan)]), plan)
        assert type(caught.value) is error, name
