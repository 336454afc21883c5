"""``animate --ray`` and ``render --tiles --ray``: frames rendered by a local Ray cluster equal the
sequential command's, the tiles of one render stitch into the single-process render, failed
frames are retried and reported, and a cluster that is not there fails fast with one line.

The cluster tests start a local cluster of 2 workers (about 15 s each on 2 cores).
"""

from __future__ import annotations

import operator
import os
import socket
import sys
import time

import pytest
import ray  # noqa: F401  (the test extra brings Ray: missing, these tests fail rather than skip)

from mitsuba_trilinear.distributed.cluster import ClusterError, WorkerPool, cluster, parse_address
from mitsuba_trilinear.distributed.frames import FAIL_HOOK
from mitsuba_trilinear.io.images import read_exr_header
from tests.helpers.animation import SMALL, copy_scene, files, pixels, run_cli


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    """The sequential command's 3-frame turntable: (scene, output folder)."""
    from mitsuba_trilinear import cli

    root = tmp_path_factory.mktemp("sequential")
    scene = copy_scene(root / "scene")
    assert cli.main(["animate", str(scene), "-o", str(root / "frames"), "--turntable", "3", *SMALL]) == 0
    return scene, root / "frames"


@pytest.mark.slow
def test_local_cluster_frames_equal_the_sequential_ones_and_a_failed_frame_is_retried(
        sequential, tmp_path, capsys, monkeypatch):
    scene, expected = sequential
    marker = tmp_path / "failed-once"
    monkeypatch.setenv(FAIL_HOOK, f"1:{marker}")  # frame 1 fails on its first try
    out = tmp_path / "frames"
    rc, stdout, err = run_cli(capsys, "animate", scene, "-o", out, "--turntable", "3", "--ray", "--workers", "2",
                              *SMALL)
    assert rc == 0, err
    assert marker.exists() and "wrote 3 frames" in stdout
    assert "note: frame 1 failed on try 1 (InjectedFailure: frame 1: one failure injected" in err
    assert "trying again" in err
    assert files(out) == files(expected)
    for k in range(3):
        assert pixels(out / f"frame_{k:04d}.exr") == pixels(expected / f"frame_{k:04d}.exr"), k


@pytest.fixture
def running_cluster():
    """A cluster started as users start one (``ray start --head --block`` on a free port): its address.
    Its processes share a new session, which is ended afterwards (``ray stop`` would end every
    cluster on the machine)."""
    import shutil
    import signal
    import subprocess

    ray_cli = shutil.which("ray")
    if ray_cli is None:
        pytest.fail("the 'ray' command is missing (pip install \".[ray]\")")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    head = subprocess.Popen([ray_cli, "start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                             "--disable-usage-stats", "--block"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert head.poll() is None and time.monotonic() < deadline, "ray start --head did not come up"
                time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=5)
        except subprocess.TimeoutExpired:  # Ray's own shutdown takes its time; the session goes at once
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()


@pytest.mark.slow
def test_joining_a_running_cluster_by_address(sequential, running_cluster, tmp_path, capsys):
    scene, expected = sequential
    out = tmp_path / "frames"
    rc, stdout, err = run_cli(capsys, "animate", scene, "-o", out, "--turntable", "3", "--ray", running_cluster,
                              "--workers", "2", *SMALL)
    assert rc == 0, err
    assert "to start 2 Ray workers" in stdout
    for k in range(3):
        assert pixels(out / f"frame_{k:04d}.exr") == pixels(expected / f"frame_{k:04d}.exr"), k


@pytest.mark.slow
def test_render_tiles_on_a_local_cluster_equal_the_single_process_render(sequential, tmp_path, capsys):
    scene, _ = sequential
    rc, _, err = run_cli(capsys, "render", scene, "-o", tmp_path / "whole.exr", *SMALL)
    assert rc == 0, err
    rc, stdout, err = run_cli(capsys, "render", scene, "-o", tmp_path / "tiled.exr", "--tiles", "3", "--ray",
                              "--workers", "2", *SMALL)
    assert rc == 0, err
    assert pixels(tmp_path / "tiled.exr") == pixels(tmp_path / "whole.exr")
    assert read_exr_header(tmp_path / "tiled.exr")["render_tiles"] == "3"


@pytest.mark.slow
def test_a_frame_failing_every_try_is_reported_with_its_tries(sequential, tmp_path, capsys, monkeypatch):
    scene, _ = sequential
    monkeypatch.setenv(FAIL_HOOK, "2")
    out = tmp_path / "frames"
    rc, _, err = run_cli(capsys, "animate", scene, "-o", out, "--turntable", "3", "--ray", "--workers", "2",
                         "--retries", "1", *SMALL)
    assert rc == 1
    last = err.strip().splitlines()[-1]
    assert last == ("mitsuba-trilinear: error: frame 2 failed after 2 tries: "
                    f"InjectedFailure: frame 2: failure injected by {FAIL_HOOK}"), err
    assert "frame 2 failed on try 1" in err
    assert "frame_0002.exr" not in files(out)


@pytest.mark.slow
def test_the_pool_runs_setup_per_worker_and_maps_in_order():
    """The API the command builds on: a local cluster, workers with a share of the cores, ordered results."""
    with cluster(None, 2) as running:
        assert (running.cpus, running.worker_count) == (2, 2)
        with WorkerPool(os.getpid, 2) as pool:  # each worker's state: its process id
            assert pool.threads == [max(1, (os.cpu_count() or 1) // 2)] * 2
            results = list(pool.map(operator.add, list(range(8))))  # pid + item
        assert [i for i, _ in results] == list(range(8))
        pids = {value - i for i, value in results}
        assert len(pids) == 2 and os.getpid() not in pids


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # free once the socket closes: nothing listens there


def test_an_unreachable_address_fails_fast_naming_ray(tmp_path, capsys):
    scene = copy_scene(tmp_path / "scene")
    address = f"127.0.0.1:{_closed_port()}"
    start = time.perf_counter()
    rc, _, err = run_cli(capsys, "animate", scene, "-o", tmp_path / "frames", "--turntable", "3", "--ray", address,
                         *SMALL)
    assert time.perf_counter() - start < 10
    assert rc == 1 and err.count("\n") == 1
    assert f"--ray {address}: no Ray cluster reachable" in err and "ray start --head" in err
    assert not (tmp_path / "frames").exists()


def test_addresses():
    assert parse_address("10.0.0.5:6380") == ("10.0.0.5", 6380)
    assert parse_address("headnode") == ("headnode", 6379)
    assert parse_address("ray://headnode") == ("headnode", 10001)
    for bad in ("host:port", ":6379", "host:70000", "http://host:1/x"):
        with pytest.raises(ClusterError, match="--ray"):
            parse_address(bad)


def test_missing_ray_names_the_extra(tmp_path, capsys, monkeypatch):
    scene = copy_scene(tmp_path / "scene")
    monkeypatch.setitem(sys.modules, "ray", None)
    rc, _, err = run_cli(capsys, "animate", scene, "-o", tmp_path / "frames", "--turntable", "3", "--ray", *SMALL)
    assert rc == 1 and err.count("\n") == 1 and 'pip install ".[ray]"' in err and "--ray" in err
    assert not (tmp_path / "frames").exists()
