"""The speed benchmark (``bench --perf``) on a tiny configuration.

No timing is asserted (shared machines are noisy): the tests check that the
command measures what it says on the rays it says, and writes its outputs.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

pytest.importorskip("skimage")

from mitsuba_trilinear import cli  # noqa: E402
from mitsuba_trilinear.bench import perf, rays  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("perf")
    stream = io.StringIO()
    results = perf.run_perf(out, quick=True, sizes=(16, 32), rounds=1, ct=False, render=False, stream=stream)
    return out, results, stream.getvalue()


def test_outputs_and_schema(tiny):
    out, results, progress = tiny
    data = json.loads((out / "perf.json").read_text())
    assert [r["volume"] for r in data["records"]] == ["blobs_16", "blobs_32"]
    for r in data["records"]:
        assert r["rays"] == perf.CAMERA_SIDE[1] ** 2
        for fam in ("primary", "secondary"):
            rates = r["mrays_per_s"][fam]
            assert set(rates) == {"ours", "sdfgrid", "mesh"} and all(v > 0 for v in rates.values())
            # the three timed methods traced the same rays and found the same surface on them
            # (the mesh differs from the interpolant by up to a cell near silhouettes)
            agree = r["hit_agreement"][fam]
            assert set(agree) == {"sdfgrid", "mesh"} and min(agree.values()) > 0.97, agree
        # the timed kernel replay hits exactly where the public numpy call does
        assert r["hit_fraction"]["primary"]["ours"] == r["primary_hit_fraction"]
        assert 0.05 < r["primary_hit_fraction"] < 0.9
        assert r["hit_fraction"]["secondary"]["ours"] < 0.9  # bounces leave the surface, most escape
        change = r["iso_change"]
        assert change["isos"] == [perf.BLOB_ISO, perf.BLOB_NEW_ISO] and change["ours_s"] > 0 and change["mesh_s"] > 0
        assert change["changes"] >= 3 and change["vs_steady"] == pytest.approx(change["ours_s"] / change["steady_s"])
        public = r["public_intersect"]
        assert public["kernel_s"] > 0 and public["ratio"] == pytest.approx(public["public_s"] / public["kernel_s"])
        # a few bits per cell, and the stored bricks' cell ranges: 2 bytes per cell and 8 per brick (at
        # most all 4^3-cell bricks)
        assert 0 < r["bits_per_cell"] < 4 + (16 * 64 + 64) * r["bricks"] / r["cells"] and r["triangles"] > 100
        assert 0 < r["occupied_bricks"] <= r["bricks"]
    assert data["records"][-1]["occupied_bricks"] < data["records"][-1]["bricks"]
    assert set(data["scaling"]) >= {"ours_primary", "mesh_primary", "sdfgrid_secondary", "ours_setup"}
    assert data["compile"]["first_s"] > 0 and data["compile"]["cache_files"] > 0
    assert data["render"] is None
    md = (out / "perf.md").read_text()
    for needle in ("| blobs_32 | secondary |", "A new iso value", "ours / steady", "public numpy `intersect`",
                   "bits / cell", "JIT:", data["machine"]["cpu"]):
        assert needle in md, needle
    assert "bench: " in progress and "blobs_32: iso change" in progress


def test_secondary_rays_leave_the_surface(rng):
    import mitsuba_trilinear as mt
    from mitsuba_trilinear.grid.reference import to_grid, trilinear, trilinear_gradient

    vol = perf.blob_volume(33)
    surf = mt.Isosurface(vol.values, vol.iso, spacing=vol.spacing, offset=vol.offset)
    o, d, _, _ = rays.camera(vol, 64 * 64, rng)
    hits = surf.intersect(o, d)
    so, sd, tmin, tmax = perf.secondary_rays(vol, o, d, hits.t, hits.normal, 5000, rng)
    assert so.shape == sd.shape == (5000, 3) and np.all(tmin == 0) and np.all(np.isinf(tmax))
    assert np.allclose(np.linalg.norm(sd, axis=1), 1, atol=1e-5)
    g = to_grid(so.astype(np.float64), vol.spacing, vol.offset)
    values = vol.values.astype(np.float64)
    # just off the surface, on the low side (blobs are dense inside; normals point outward)
    f = trilinear(values, g) - vol.iso
    assert np.all(f < 0) and np.all(f > -1e-2)
    outward = -trilinear_gradient(values, g, spacing=vol.spacing)
    cos = np.sum(outward * sd, axis=1) / np.linalg.norm(outward, axis=1)
    assert np.all(cos > -1e-3) and 0.6 < np.mean(cos) < 0.73  # cosine-distributed: mean 2/3


def test_render_comparison_runs_both_integrators(tiny):
    r = perf._render_times(32, 2, 17, 1)
    assert r["res"] == 32 and r["triangles"] > 100
    assert r["iso_path_s"] > 0 and r["path_mesh_s"] > 0
    # both integrators rendered the same lit scene (mean radiance within Monte Carlo noise at 2 spp)
    assert min(r["mean_radiance"].values()) > 0.01 and r["mean_radiance_difference"] < 0.1, r
    # one row per rendered grid size, as the full run writes them (64^3 and 256^3)
    other = dict(r, n=33, ratio=2 * r["ratio"])
    md = perf.perf_markdown(dict(tiny[1], render=[r, other]))
    rows = [line for line in md.splitlines() if line.startswith(("| 17^3", "| 33^3"))]
    assert [row.split(" |")[0] for row in rows] == [f"| 17^3 ({r['triangles']} triangles)",
                                                    f"| 33^3 ({r['triangles']} triangles)"]
    assert rows[0].split(" | ")[4] == f"{r['ratio']:.2f}" and rows[1].split(" | ")[4] == f"{2 * r['ratio']:.2f}"


def test_full_run_renders_the_two_grid_sizes_of_the_target():
    assert [n for _, _, n in perf.RENDER[0]] == [64, 256] and [n for _, _, n in perf.RENDER[1]] == [64]


def test_cli_perf(tmp_path, capsys):
    out = tmp_path / "p"
    argv = ["bench", "--perf", "--quick", "--out", str(out), "--sizes", "17", "--rounds", "1", "--no-render", "--no-ct"]
    assert cli.main(argv) == 0, capsys.readouterr().err
    captured = capsys.readouterr()
    assert "| blobs_17 | primary |" in captured.out and f"into {out}" in captured.out
    assert (out / "perf.json").is_file() and (out / "perf.md").is_file()


@pytest.mark.parametrize("argv, expect", [
    (["bench", "--out", "{out}", "--sizes", "17"], "--sizes: only with --perf"),
    (["bench", "--out", "{out}", "--perf", "--sizes", "2"], "expected grid sizes >= 3"),
    (["bench", "--out", "{out}", "--perf", "--methods", "march"], "--methods: not used with --perf"),
    (["bench", "--out", "{out}", "--scale"], "--scale: only with --perf"),
    (["bench", "--out", "{out}", "--perf", "--scale", "--no-ct"], "--no-ct: not used with --scale"),
    (["bench", "--out", "{out}", "--perf", "--scale", "--sizes", "4"], "sizes: expected an integer >= 16, got 4"),
])
def test_cli_perf_bad_arguments(tmp_path, capsys, argv, expect):
    out = tmp_path / "out"
    assert cli.main([a.format(out=out) for a in argv]) == 2  # usage errors: the command line alone decides
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert not out.exists()


def test_perf_times_frozen_replays_and_the_accuracy_bench_does_not():
    from mitsuba_trilinear.bench import run as bench_run

    vol = perf.blob_volume(16)
    runner, _ = perf._build("ours", vol, perf.BLOB_NEW_ISO)
    assert runner.frozen and runner.surf.options["iso_range"] == (perf.BLOB_ISO, perf.BLOB_NEW_ISO)
    assert not bench_run.MethodRunner(bench_run.Config("interval", {}, "method"), vol).frozen


def test_scale_bench_measures_scans_read_from_raw_files(tmp_path, capsys):
    from mitsuba_trilinear.bench import scale

    out = tmp_path / "scale"
    argv = ["bench", "--perf", "--scale", "--out", str(out), "--sizes", "40,56", "--rounds", "1"]
    assert cli.main(argv) == 0, capsys.readouterr().err
    assert "| 56^3 |" in capsys.readouterr().out
    data = json.loads((out / "scale.json").read_text())
    assert [r["n"] for r in data["records"]] == [40, 56]
    for r in data["records"]:
        assert r["file_bytes"] == 2 * r["n"] ** 3  # uint16, nothing else in the file
        assert 0 < r["stored_bricks"] <= r["bricks"] and r["occupied_bricks"] <= r["stored_bricks"]
        assert r["sample_bytes"] > 0 and r["bytes_per_voxel"] == pytest.approx(
            (r["sample_bytes"] + r["accel_bytes"]) / r["voxels"])
        assert r["rays"] == scale.CAMERA_SIDE ** 2 and 0 < r["hits"] < r["rays"] and r["mrays_per_s"] > 0
        assert r["setup_s"] > 0 and r["rss_steady_growth"] is not None
    e = data["extrapolated"]
    assert e["n"] == 2048 and e["from_n"] == 56
    assert e["file_bytes"] == pytest.approx(data["records"][-1]["file_bytes"] * (2048 / 56) ** 3)
    md = (out / "scale.md").read_text()
    assert "| 2048^3 (from 56^3) |" in md and data["machine"]["cpu"] in md and data["machine"]["vector"] in md
    assert not list(tmp_path.glob("**/*.raw"))  # the scans are removed
    # a measured 2048^3 scan (or larger) leaves nothing to extrapolate
    big = dict(data["records"][-1], n=2048)
    md = scale.scale_markdown(dict(data, records=[big], extrapolated=None))
    assert "| 2048^3 |" in md and "(from" not in md


def test_synthetic_scan_is_written_slab_by_slab(tmp_path):
    from mitsuba_trilinear.bench import scale

    path = tmp_path / "scan.raw"
    scale.write_scan(path, 40)
    values = np.fromfile(path, "<u2").reshape(40, 40, 40)
    assert values.min() == scale.TISSUE and values.max() == scale.BONE
    # the spheres, as described: bone inside each centre, tissue far from all of them
    for centre, radius in scale.spheres(40):
        k, j, i = np.round(centre[::-1]).astype(int)
        if radius > 3:
            assert values[k, j, i] == scale.BONE
