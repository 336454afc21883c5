"""Resources: memory over repeated work, renders killed outright, a full disk and an
unwritable output folder.

What is guaranteed: repeated ``set_iso`` / intersections, renders and rebuilds hold no
more memory once warmed up; a command killed with SIGKILL leaves no output file (at
most a hidden temporary, removed by the next write into that folder); a write that
fails (a full disk, a folder that cannot be written) is one line
``mitsuba-trilinear: error: PATH: ...`` naming the output, exit status 1, and leaves
no file behind.
"""

from __future__ import annotations

import errno
import json
import os
import pathlib
import pty
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mitsuba_trilinear import cli
from mitsuba_trilinear.io import atomic
from mitsuba_trilinear.io.images import read_exr

from tests.helpers.animation import copy_scene
from tests.helpers.isolated import child_env, run_isolated

PREFIX = "mitsuba-trilinear: error: "

# -- memory ------------------------------------------------------------------------
#
# Each loop is warmed up (kernels compiled, recordings made, caches filled), then run
# N more times; what the process holds after minus what it held before is its growth:
#   rss      resident memory, MiB (glibc told to map large blocks on their own, so that
#            a freed block leaves the process: MALLOC_MMAP_THRESHOLD_);
#   heap     what malloc has handed out and not had back, MiB (glibc's mallinfo2): numpy
#            buffers, drjit's host arrays (its cache of freed blocks flushed), C++ objects.
#            Not tracemalloc: on CPython 3.11 its hook races with allocations of threads
#            that have no Python thread state -- drjit's thread that releases imported
#            numpy arrays is one -- and crashed this child (SIGSEGV, 2 runs in some 90);
#   jit      live drjit variables (dr.whos);
#   objects  objects the cycle collector tracks.
# The volume is 96^3 float32: 3.4 MiB on the host and 6.8 MiB of stored bricks, so that
# keeping one volume per iteration -- the leak a rebuild could have -- grows rss and
# heap by over 40 MiB in 12 iterations (the control loop measures 127 MiB). A set_iso
# that kept its per-iso data (cell bits and brick words: two drjit arrays and some
# 70 KiB of numpy arrays) would add 200 jit variables and 7 MiB of heap in
# 100 iterations.
# Measured (2 cores, llvm_ad_rgb): rss <= 1.6 MiB (17.6 MiB once without the glibc
# setting), heap <= 0.8 MiB (0.5-0.7 MiB for rebuilds), jit <= 12 (made once: 400
# iterations add no more), objects <= 15.
BOUNDS = {"rss": 16.0, "heap": 3.0, "jit": 16, "objects": 50}

MEMORY = """
    import ctypes
    import gc
    import json
    import os
    import re

    import drjit as dr
    import mitsuba as mi
    import numpy as np

    import mitsuba_trilinear as mt
    from mitsuba_trilinear.grid import samples
    from tests.helpers.scenes import blob_scene

    libc = ctypes.CDLL(None)
    trim = getattr(libc, "malloc_trim", None)  # glibc: give freed heap pages back

    class MallInfo2(ctypes.Structure):  # glibc's struct mallinfo2
        _fields_ = [(name, ctypes.c_size_t) for name in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                     "uordblks", "fordblks", "keepcost")]

    libc.mallinfo2.restype = MallInfo2

    def held():
        gc.collect()
        dr.flush_malloc_cache()  # drjit keeps freed blocks for reuse
        if trim is not None:
            trim(0)
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        heap = libc.mallinfo2()
        jit = len(re.findall(r"^\\s+\\d+\\s+(?:LLVM|CUDA)\\s", dr.whos(True), re.M))
        return {"rss": rss / 2**20, "heap": (heap.uordblks + heap.hblkhd) / 2**20, "jit": jit,
                "objects": len(gc.get_objects())}

    def growth(body, n, warmup=4):
        for k in range(warmup):
            body(k)
        before = held()
        for k in range(n):
            body(k)
        after = held()
        return {key: after[key] - before[key] for key in before}

    values = mt.data.blobs("cube", n=96).values
    rng = np.random.default_rng(0)
    o = rng.normal(size=(4000, 3)) * 3
    d = rng.uniform(-1, 1, (4000, 3)) - o / 3
    ISOS = (0.2, 0.3, 0.45, 0.6)
    CUT = ((0.5, 0.5, 0.5), (1.0, 0.0, 0.0))

    surf = mt.Isosurface(values, 0.3, spacing=1 / 95)

    def set_iso(k):
        surf.set_iso(ISOS[k % 4])
        surf.set_clip(plane=CUT if k % 2 else None)
        surf.intersect(o, d)

    scene = blob_scene({"type": "trilinear", "data": values, "iso": 0.3})
    params = mi.traverse(scene)

    def render(k):
        params["blob.iso"] = ISOS[k % 4]
        params.update()
        mt.render(scene, spp=1, seed=k)

    def rebuild(k):  # a new array each time: a new Volume, a new device store
        fresh = values.copy()
        mt.Isosurface(fresh, 0.3, spacing=1 / 95).intersect(o, d)
        mt.render(blob_scene({"type": "trilinear", "data": fresh, "iso": 0.3}), spp=1)

    kept = []

    def leak(k):  # the control: a loop that does keep one volume per iteration
        kept.append(mt.Isosurface(values.copy(), 0.3, spacing=1 / 95))

    result = {"set_iso": growth(set_iso, 100, warmup=8), "render": growth(render, 10),
              "rebuild": growth(rebuild, 12)}
    result["stores"] = len(samples._SHARED._values)  # volumes with a device store: surf's and scene's
    result["leak"] = growth(leak, 12)
    print(json.dumps(result))
"""


@pytest.fixture(scope="module")
def memory():
    out = run_isolated(MEMORY, timeout=400, env={"MALLOC_MMAP_THRESHOLD_": "131072"})
    return json.loads(out.splitlines()[-1])


def _within_bounds(grown: dict) -> list[str]:
    return [f"{k} grew by {grown[k]:.3g} (bound {bound})" for k, bound in BOUNDS.items() if grown[k] > bound]


@pytest.mark.slow
@pytest.mark.parametrize("loop", ["set_iso", "render", "rebuild"])
def test_repeated_work_holds_no_more_memory(memory, loop):
    assert _within_bounds(memory[loop]) == [], memory[loop]


@pytest.mark.slow
def test_rebuilt_volumes_leave_no_device_store_behind(memory):
    assert memory["stores"] == 2, memory


@pytest.mark.slow
def test_the_measures_see_a_leak_of_one_volume_per_iteration(memory):
    """The control: keeping one volume per iteration breaks every bound many times over."""
    leak = memory["leak"]
    assert leak["rss"] > 4 * BOUNDS["rss"] and leak["heap"] > 4 * BOUNDS["heap"], leak
    assert leak["jit"] > 4 * BOUNDS["jit"] and leak["objects"] > 4 * BOUNDS["objects"], leak


# -- the command in a child process ---------------------------------------------------

# Runs a command (argv[3:]) with a limit, set before exec so that the test process
# itself (which has drjit's threads) never forks with a hook:
#   fsize N  a full disk: writing past N bytes fails with EFBIG (SIGXFSZ ignored);
#   nodac    root without the capabilities that let it write into any folder (exit 75
#            where it cannot drop them);
#   none     no limit.
LIMITED = """
import ctypes, os, resource, signal, sys
mode, value = sys.argv[1], sys.argv[2]
if mode == "fsize":
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(value), int(value)))
elif mode == "nodac":
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, out of the bounding set
        if prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            sys.exit(75)
os.execv(sys.executable, [sys.executable, *sys.argv[3:]])
"""
NO_LIMIT = ("none", "0")


def _command(*args, limit=NO_LIMIT) -> list[str]:
    return [sys.executable, "-c", LIMITED, *limit, "-m", "mitsuba_trilinear.cli", *map(str, args)]


def _run(*args, limit=NO_LIMIT, cwd=None, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run(_command(*args, limit=limit), capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env=child_env(PYTHONDONTWRITEBYTECODE="1"))


def _entries(folder: Path) -> list[str]:
    """Every name in ``folder``, hidden ones included."""
    return sorted(os.listdir(folder)) if folder.exists() else []


def _one_line_error(run, *names) -> str:
    assert run.returncode == 1, (run.returncode, run.stderr)
    lines = run.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX), run.stderr
    for name in names:
        assert str(name) in lines[0], (name, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return copy_scene(tmp_path_factory.mktemp("scene"))


SMALL = ("--res", "16", "--spp", "1", "--quiet")


# -- SIGKILL ---------------------------------------------------------------------------

def _watch_pty() -> tuple[int, int]:
    """A pseudo-terminal of 120 columns (the progress bar draws only on a terminal)."""
    import fcntl
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
    return master, slave


@pytest.mark.slow
def test_sigkill_during_the_render_leaves_no_file(scene, tmp_path):
    out = tmp_path / "out" / "cube.exr"
    master, slave = _watch_pty()
    child = subprocess.Popen(_command("render", scene, "-o", out, "--res", "96", "--spp", "1024"),
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave,
                             env=child_env(PYTHONDONTWRITEBYTECODE="1"))
    os.close(slave)
    shown = b""
    try:
        deadline = time.monotonic() + 180
        # the bar after the first of 16 passes: the scene is loaded and rendering
        while not re.search(rb" [1-9]\d*/1024 spp", shown) and time.monotonic() < deadline:
            if select.select([master], [], [], 1.0)[0]:
                shown += os.read(master, 4096)
        assert child.poll() is None, f"the render ended before it could be killed: {shown[-300:]!r}"
        assert re.search(rb" [1-9]\d*/1024 spp", shown), shown[-300:]
        child.send_signal(signal.SIGKILL)
        assert child.wait(30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
        os.close(master)
    assert _entries(out.parent) == []


@pytest.mark.slow
def test_sigkill_during_the_write_leaves_only_hidden_temporaries_that_the_next_write_removes(scene, tmp_path):
    out = tmp_path / "out" / "cube.exr"
    # 1024^2 pixels and 12 channels: a 28 MB EXR, written (compressed) for about a second
    child = subprocess.Popen(_command("render", scene, "-o", out, "--res", "1024", "--spp", "1", "--quiet",
                                      "--aovs", "depth,position,normal,cell"),
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             env=child_env(PYTHONDONTWRITEBYTECODE="1"))
    try:
        deadline = time.monotonic() + 180

        def writing() -> bool:  # bytes in a temporary: not the empty probe of ensure_writable
            try:
                return any(p.stat().st_size > 0 for p in out.parent.iterdir())
            except OSError:  # the folder not there yet, or a probe removed meanwhile
                return False

        while not writing() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.001)
        child.send_signal(signal.SIGKILL)
        assert child.wait(30) == -signal.SIGKILL, child.stderr.read()
    finally:
        if child.poll() is None:
            child.kill()
        child.stderr.close()
    left = _entries(out.parent)
    assert left, "killed before it began to write"
    assert "cube.exr" not in left and "cube.png" not in left
    for name in left:  # hidden, and marked as the dead writer's
        assert name.startswith(".") and atomic.temporary_owner(name) == (atomic.HOST, child.pid), name

    rerun = _run("render", scene, "-o", out, *SMALL)
    assert rerun.returncode == 0, rerun.stderr
    assert _entries(out.parent) == ["cube.exr", "cube.png"]  # the leftovers are gone
    assert read_exr(out)["R"].shape == (16, 16)


def test_sweep_removes_only_dead_writers_temporaries(tmp_path):
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(gone.stdout)  # a process that has ended
    names = {
        "dead": f".cube.exr.{atomic.HOST}~{dead}~abc_12.part.exr",
        "live": f".cube.exr.{atomic.HOST}~{os.getppid()}~abc_12.part.exr",
        "mine": f".cube.exr.{atomic.HOST}~{os.getpid()}~abc_12.part.exr",
        "other host": f".cube.exr.{atomic.HOST}x~{dead}~abc_12.part.exr",
        "not ours": ".cube.abc123.exr",
        "output": "cube.exr",
    }
    for name in names.values():
        (tmp_path / name).write_bytes(b"x")
    assert atomic.sweep_temporaries(tmp_path) == [tmp_path / names["dead"]]
    assert _entries(tmp_path) == sorted(v for k, v in names.items() if k != "dead")


# -- a full disk -------------------------------------------------------------------------

@pytest.mark.slow
def test_full_disk_render_is_one_line_and_leaves_no_file(scene, tmp_path):
    control = _run("render", scene, "-o", tmp_path / "control" / "cube.exr", *SMALL)  # also compiles the kernels
    assert control.returncode == 0, control.stderr
    size = (tmp_path / "control" / "cube.exr").stat().st_size
    out = tmp_path / "out" / "cube.exr"
    run = _run("render", scene, "-o", out, *SMALL, limit=("fsize", str(size // 2)))  # the EXR gets half-way
    line = _one_line_error(run, out)
    assert "File too large" in line
    assert _entries(out.parent) == []


@pytest.mark.slow
def test_full_disk_animate_frames_and_video_are_one_line_and_leave_no_file(scene, tmp_path):
    control = tmp_path / "control"
    first = _run("animate", scene, "-o", control, "--turntable", "2", *SMALL, "--video", control / "turn.mp4")
    assert first.returncode == 0, first.stderr
    frames = _entries(control)
    assert frames == ["frame_0000.exr", "frame_0000.png", "frame_0001.exr", "frame_0001.png", "turn.mp4"]
    size = (control / "frame_0000.exr").stat().st_size

    out = tmp_path / "frames"
    run = _run("animate", scene, "-o", out, "--turntable", "2", *SMALL, limit=("fsize", str(size // 2)))
    _one_line_error(run, out / "frame_0000.exr")
    assert _entries(out) == []

    # the frames are there (--resume renders none): only the video is written, and cut off.
    # Regression: imageio-ffmpeg does not look at ffmpeg's exit, and the cut-off video was
    # renamed into place and reported as written.
    video = control / "turn.mp4"
    video_size = video.stat().st_size
    video.unlink()
    run = _run("animate", scene, "-o", control, "--turntable", "2", *SMALL, "--resume", "--video", video,
               limit=("fsize", str(video_size // 2)))
    _one_line_error(run, video)
    assert _entries(control) == frames[:4]


def _half_then_enospc(monkeypatch) -> list[Path]:
    """``Path.write_bytes`` writes half its data, then fails as a full disk does."""
    tried = []
    real = pathlib.Path.write_bytes

    def write_bytes(self, data):
        tried.append(self)
        real(self, bytes(data)[: len(data) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pathlib.Path, "write_bytes", write_bytes)
    return tried


def test_enospc_while_writing_names_the_output_and_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "out" / "results.json"
    tried = _half_then_enospc(monkeypatch)
    with pytest.raises(OSError) as caught:
        atomic.atomic_write_bytes(target, b"{}" * 1000)
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(target)
    assert tried and tried[0] != target  # it wrote to a temporary file
    assert _entries(target.parent) == []


def test_enospc_on_the_png_in_render_and_animate_is_one_line(scene, tmp_path, monkeypatch, capsys):
    _half_then_enospc(monkeypatch)
    out = tmp_path / "out" / "cube.exr"
    rc = cli.main(["render", str(scene), "-o", str(out), *SMALL])
    err = capsys.readouterr().err
    assert rc == 1 and err.splitlines() == [f"{PREFIX}{out.with_suffix('.png')}: No space left on device"]
    assert _entries(out.parent) == []

    frames = tmp_path / "frames"
    rc = cli.main(["animate", str(scene), "-o", str(frames), "--turntable", "2", *SMALL])
    err = capsys.readouterr().err
    assert rc == 1 and err.splitlines() == [f"{PREFIX}{frames / 'frame_0000.png'}: No space left on device"]
    assert _entries(frames) == []


def test_enospc_on_the_bench_results_is_one_line(tmp_path, monkeypatch, capsys):
    _half_then_enospc(monkeypatch)
    out = tmp_path / "bench"
    rc = cli.main(["bench", "--out", str(out), "--volumes", "random8", "--methods", "interval:depth=8",
                   "--families", "inside", "--baselines", "none", "--rays", "200", "--rounds", "1"])
    messages = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("bench: ")]  # progress
    assert rc == 1 and messages == [f"{PREFIX}{out / 'results.json'}: No space left on device"]
    assert _entries(out) == []


# -- an output folder that cannot be written ---------------------------------------------

@pytest.fixture
def unwritable(tmp_path) -> tuple[Path, tuple[str, str]]:
    """A folder the command cannot write, and the limit it runs under: a folder made
    read-only (for root, with the capabilities that pass over that dropped), or, where
    root cannot drop them, /sys, which no one can write."""
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o500)
    candidates = [(folder, NO_LIMIT)] if os.geteuid() != 0 else [(folder, ("nodac", "0")), (Path("/sys"), NO_LIMIT)]
    probe = "import sys, tempfile; tempfile.mkstemp(dir=sys.argv[1])"
    try:
        for candidate, limit in candidates:
            tried = subprocess.run([sys.executable, "-c", LIMITED, *limit, "-c", probe, str(candidate)],
                                   capture_output=True, text=True, timeout=60)
            if tried.returncode == 1 and "PermissionError" in tried.stderr:
                yield candidate, limit
                return
        pytest.fail(f"no folder this test can make unwritable: {tried.stderr[-500:]}")
    finally:
        folder.chmod(0o700)


@pytest.mark.slow
def test_unwritable_folder_render_and_animate_are_one_line_and_leave_no_file(scene, unwritable):
    folder, limit = unwritable
    before = _entries(folder)
    out = folder / "mitsuba_trilinear_test.exr"
    run = _run("render", scene, "-o", out, *SMALL, limit=limit)
    assert "Permission denied" in _one_line_error(run, out)
    run = _run("animate", scene, "-o", folder, "--turntable", "2", *SMALL, limit=limit)
    _one_line_error(run, folder / "frame_0000.exr")
    assert _entries(folder) == before


def test_output_below_a_regular_file_is_one_line(scene, tmp_path, capsys):
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    out = blocker / "cube.exr"
    rc = cli.main(["render", str(scene), "-o", str(out), *SMALL])
    err = capsys.readouterr().err.splitlines()
    assert rc == 1 and len(err) == 1 and err[0].startswith(f"{PREFIX}{out}: cannot make its folder"), err
    assert blocker.read_text() == "not a folder" and _entries(tmp_path) == ["file.txt"]


def test_an_output_that_cannot_be_written_fails_before_rendering(scene, tmp_path, capsys, monkeypatch):
    from mitsuba_trilinear.cli import animate, render

    def never(*args, **kwargs):
        raise AssertionError("rendered although the output cannot be written")

    monkeypatch.setattr(render, "render_image", never)
    monkeypatch.setattr(animate, "render_frame", never)
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    for argv, out in ((["render", str(scene), "-o", str(blocker / "cube.exr"), *SMALL], blocker / "cube.exr"),
                      (["animate", str(scene), "-o", str(blocker / "frames"), "--turntable", "2", *SMALL],
                       blocker / "frames")):
        assert cli.main(argv) == 1
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"{PREFIX}{out}"), err
    assert _entries(tmp_path) == ["file.txt"]


# -- how atomic writes name what failed ----------------------------------------------------

def test_a_writer_error_naming_the_temporary_file_names_the_output(tmp_path):
    target = tmp_path / "cube.exr"

    def exr_like(tmp):  # OpenEXR's message names the file it was given
        tmp.write_bytes(b"half")
        raise RuntimeError(f'Failed to write pixel data to image file "{tmp}". File too large.')

    with pytest.raises(OSError, match=re.escape(f'image file "{target}". File too large.')):
        atomic.atomic_write(target, exr_like)
    assert _entries(tmp_path) == []


def test_an_error_about_another_file_is_left_as_it_is(tmp_path):
    source = tmp_path / "absent.png"

    def reads_a_source(tmp):
        source.read_bytes()

    with pytest.raises(FileNotFoundError) as caught:
        atomic.atomic_write(tmp_path / "video.mp4", reads_a_source)
    assert caught.value.filename == str(source)
    assert _entries(tmp_path) == []


def test_a_set_of_outputs_is_published_whole_or_not_at_all(tmp_path):
    """Bench results (json, markdown, charts) are one set: a writer failing after the
    others have written leaves the old files as they were, and no temporaries."""
    (tmp_path / "results.json").write_bytes(b"old json")

    def chart_fails(tmp):
        tmp.write_bytes(b"half a png")
        raise RuntimeError("matplotlib broke")

    with pytest.raises(RuntimeError, match="matplotlib broke"):
        atomic.atomic_write_all({tmp_path / "results.json": b"new json", tmp_path / "results.md": b"new md",
                                 tmp_path / "chart.png": chart_fails})
    assert _entries(tmp_path) == ["results.json"] and (tmp_path / "results.json").read_bytes() == b"old json"
    written = atomic.atomic_write_all({tmp_path / "results.json": b"new json",
                                       tmp_path / "chart.png": lambda tmp: tmp.write_bytes(b"png")})
    assert written == [tmp_path / "results.json", tmp_path / "chart.png"]
    assert _entries(tmp_path) == ["chart.png", "results.json"] and (tmp_path / "chart.png").read_bytes() == b"png"


def test_ensure_writable_checks_before_the_work_and_leaves_nothing(tmp_path):
    target = tmp_path / "new" / "cube.exr"
    atomic.ensure_writable(target)
    assert _entries(target.parent) == []  # the folder is made, the probe removed
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(OSError) as caught:
        atomic.ensure_writable(blocker / "cube.exr")
    assert caught.value.filename == str(blocker / "cube.exr") and "cannot make its folder" in caught.value.strerror


def test_written_files_get_the_umask_mode(tmp_path):
    mask = os.umask(0o027)
    try:
        atomic.atomic_write_bytes(tmp_path / "a.json", b"{}")
    finally:
        os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
