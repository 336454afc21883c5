"""The benchmark harness (``mitsuba_trilinear.bench``) on a tiny configuration.

* the outputs exist, the JSON has the documented schema with sane values, the
  markdown lists every configuration and the machine;
* the metrics are honest: exact counts on fabricated hits, and the harness's
  counts equal a recount from the public API and the reference; a method set
  to a bad parameter (``march`` with step 4 on a thin sheet) misses hits
  where ``interval`` misses none;
* one definition of near-tangent rays: the accuracy tests' exclusion equals
  :func:`mitsuba_trilinear.grid.reference.near_tangent`;
* the CLI reports bad arguments in one line and writes nothing;
* the progress bar works with and without a terminal; the SSDF reader.
"""

from __future__ import annotations

import base64
import io
import json
import zlib

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from mitsuba_trilinear import cli  # noqa: E402
from mitsuba_trilinear.cli import bench as cli_bench  # noqa: E402
from mitsuba_trilinear.bench import metrics, rays, run as bench_run, volumes  # noqa: E402
from mitsuba_trilinear.grid.reference import iso32, near_tangent, reference_crossings  # noqa: E402

FAMILIES = ["camera", "inside", "axis"]
METHODS = ["interval:depth=14", "march:step=4"]
VOLUMES = ["thin_sheet", "body_tunnel"]
N_RAYS, N_CAMERA = 400, 40 * 40


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    stream = io.StringIO()
    results = bench_run.run(out, volumes_=VOLUMES, methods=METHODS, families=FAMILIES,
                            baselines=["sdfgrid", "mesh"], n_rays=N_RAYS, n_camera=N_CAMERA, rounds=2,
                            stream=stream)
    return out, results, stream.getvalue()


def records(results, label=None, volume=None, family=None):
    return [r for r in results["results"]
            if (label is None or r["label"] == label) and (volume is None or r["volume"] == volume)
            and (family is None or r["family"] == family)]


def test_outputs_exist(tiny):
    out, results, progress = tiny
    for name in ("results.json", "results.md", "accuracy_vs_speed.png", "failures.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in ("accuracy_vs_speed.png", "failures.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "temporary files left behind"
    # non-TTY progress: one plain line per (volume, family), no carriage returns
    lines = progress.splitlines()
    assert len(lines) == len(VOLUMES) * len(FAMILIES) and "\r" not in progress
    assert lines[-1].startswith(f"bench: {len(lines)}/{len(lines)} ")


def test_json_schema(tiny):
    out, results, _ = tiny
    data = json.loads((out / "results.json").read_text())
    m = data["machine"]
    assert isinstance(m["cpu"], str) and m["cpu"]
    assert isinstance(m["cores"], int) and m["cores"] >= 1
    assert m["variant"].startswith(("llvm_", "cuda_"))
    for key in ("mitsuba", "drjit", "numpy"):
        assert isinstance(m["versions"][key], str) and m["versions"][key][0].isdigit()
    labels = {"interval depth=14", "march step=4", "sdfgrid", "mesh"}
    recs = data["results"]
    assert len(recs) == len(labels) * len(VOLUMES) * len(FAMILIES)
    assert {r["label"] for r in recs} == labels
    for r in recs:
        for key in bench_run.RECORD_KEYS:
            assert key in r, f"record lacks {key}: {r}"
        assert isinstance(r["method"], str) and isinstance(r["params"], dict)
        assert r["family"] in FAMILIES and r["volume"] in VOLUMES
        assert isinstance(r["mrays_per_s"], float) and 0 < r["mrays_per_s"] < 1e5
        n = r["n_rays"]
        assert n > 0 and 0 <= r["excluded"] <= n
        for key in ("fn", "fp", "wrong", "excluded_fn", "excluded_fp", "excluded_wrong"):
            assert isinstance(r[key], int) and 0 <= r[key] <= n, (key, r)
        assert r["fn"] <= r["ref_hits"] and r["fp"] <= r["hits"]
        for key in ("median_dt", "p99_dt", "max_dt", "abs_f_median", "abs_f_max"):
            assert r[key] is None or (isinstance(r[key], float) and r[key] >= 0), (key, r)
        if r["median_dt"] is not None:
            assert r["median_dt"] <= r["p99_dt"] <= r["max_dt"]
        assert isinstance(r["setup_s"], float) and 0 <= r["setup_s"] < 60
        assert isinstance(r["memory_bytes"], int) and r["memory_bytes"] >= 0
    mesh = records(data, "mesh")
    assert all(isinstance(r["triangles"], int) and r["triangles"] > 0 for r in mesh)
    assert all(r["memory_bytes"] >= 24 * r["triangles"] // 2 for r in mesh)  # vertices + indices
    interval = records(data, "interval depth=14")
    assert all(r["memory_bytes"] > 0 for r in interval)  # cell bounds and occupancy bits
    assert {s["label"] for s in data["summary"]} == labels


def test_markdown(tiny):
    out, results, _ = tiny
    text = (out / "results.md").read_text()
    assert results["machine"]["cpu"] in text and results["machine"]["variant"] in text
    for label in ("interval depth=14", "march step=4", "sdfgrid", "mesh"):
        assert f"| {label} |" in text


def test_bad_parameter_fails_where_interval_does_not(tiny):
    _, results, _ = tiny
    interval = records(results, "interval depth=14", "thin_sheet")
    march = records(results, "march step=4", "thin_sheet")
    assert sum(r["ref_hits"] - r["excluded"] for r in interval) > 300
    assert sum(r["fn"] + r["fp"] + r["wrong"] for r in interval) == 0
    assert all(r["max_dt"] < 1e-3 for r in interval if r["max_dt"] is not None)
    # a sheet 0.6 cells thick, sampled every 4 cells: most hits are missed
    cam = records(results, "march step=4", "thin_sheet", "camera")[0]
    assert cam["fn"] > 0.3 * (cam["ref_hits"] - cam["excluded"])
    assert sum(r["fn"] for r in march) > 100


@pytest.mark.parametrize("label,method,options", [("interval depth=14", "interval", {"depth": 14}),
                                                  ("march step=4", "march", {"step": 4.0})])
def test_counts_match_a_recount(tiny, mt, label, method, options):
    """Rebuild the rays, trace with the public numpy API, count against the reference by hand."""
    _, results, _ = tiny
    for vol_name in VOLUMES:
        vol = volumes.get(vol_name)
        for fam in FAMILIES:
            rng = np.random.default_rng(bench_run._seed(0, vol_name, fam))
            o, d, tmin, tmax = rays.FAMILIES[fam](vol, N_CAMERA if fam == "camera" else N_RAYS, rng)
            hits = mt.Isosurface(vol.values, vol.iso, vol.spacing, vol.offset, method=method,
                                 **options).intersect(o, d, tmin, tmax)
            ref = reference_crossings(vol.values, iso32(vol.iso), o, d, vol.spacing, vol.offset, tmin, tmax)
            excl = near_tangent(ref, vol.values, iso32(vol.iso)).excluded
            hr, hk = np.isfinite(ref.t_first), np.isfinite(hits.t)
            (rec,) = records(results, label, vol_name, fam)
            assert rec["n_rays"] == o.shape[0]
            assert rec["excluded"] == int(excl.sum())
            assert rec["fn"] == int((hr & ~hk & ~excl).sum())
            assert rec["fp"] == int((hk & ~hr & ~excl).sum())
            both = hr & hk & ~excl
            dt = np.abs(hits.t[both] - ref.t_first[both]) * np.linalg.norm(ref.directions_grid[both], axis=1)
            assert rec["wrong"] == int((dt > 0.5).sum())
            if dt.size:
                assert rec["max_dt"] == pytest.approx(float(dt.max()), rel=1e-6, abs=1e-9)


def test_metrics_on_fabricated_hits():
    vol = volumes.get("blobs_cube_0.25")
    rng = np.random.default_rng(5)
    o, d, tmin, tmax = rays.camera(vol, 3600, rng)
    iso = iso32(vol.iso)
    ref = reference_crossings(vol.values, iso, o, d, vol.spacing, vol.offset, tmin, tmax)
    tan = near_tangent(ref, vol.values, iso)
    speed = np.linalg.norm(ref.directions_grid, axis=1)
    hit = np.nonzero(np.isfinite(ref.t_first) & ~tan.excluded)[0]
    miss = np.nonzero(~np.isfinite(ref.t_first) & ~tan.excluded & np.isfinite(ref.t_enter))[0]
    assert hit.size > 300 and miss.size > 50
    t = ref.t_first.copy()
    t[hit[:7]] = np.inf  # 7 missed
    t[miss[:5]] = ref.t_enter[miss[:5]]  # 5 invented
    t[hit[7:10]] += 2.0 / speed[hit[7:10]]  # 3 wrong, 2 cells off
    t[hit[10:]] += rng.choice([-1, 1], hit.size - 10) * 1e-3 / speed[hit[10:]]  # 1e-3 cells off
    acc = metrics.evaluate(t, ref, vol.values, iso, tan)
    assert (acc.fn, acc.fp, acc.wrong) == (7, 5, 3)
    assert acc.excluded == int(tan.excluded.sum())
    assert acc.median_dt == pytest.approx(1e-3, rel=1e-6)
    assert acc.max_dt == pytest.approx(2.0, rel=1e-6)
    assert acc.dt.size == hit.size - 7
    # |f| at the hit: ~ slope * 1e-3 cells for the perturbed ones, 0 for the exact ones
    exact = metrics.evaluate(ref.t_first, ref, vol.values, iso, tan)
    assert (exact.fn, exact.fp, exact.wrong, exact.max_dt) == (0, 0, 0, 0.0)
    assert exact.abs_f_max < 1e-9 < acc.abs_f_median


def test_pooled_weights_every_evaluation_alike():
    def acc(dt):
        dt = np.asarray(dt, dtype=np.float64)
        return metrics.Accuracy(dt.size, dt.size, dt.size, 0, 1, 0, 2, 0, 0, 0, None, None, None, None, None, dt)

    big = acc(np.full(990, 1e-6))  # e.g. camera rays
    small = acc(np.r_[np.full(5, 1e-6), np.full(5, 1e-2)])  # a stress family, half of it bad
    p = metrics.pooled([big, small])
    assert p["n_rays"] == 1000 and (p["fn"], p["wrong"], p["failures"]) == (2, 4, 6)
    assert p["p99_dt"] == 1e-2 and p["median_dt"] == 1e-6 and p["max_dt"] == 1e-2
    assert np.percentile(np.r_[big.dt, small.dt], 99) < 1e-2  # unweighted, the stress family would vanish
    assert metrics.weighted_percentile(np.array([3.0, 1.0, 2.0]), np.ones(3), 50) == 2.0


def test_near_tangent_is_the_accuracy_tests_definition(mt):
    """One definition of 'within float32 noise of tangency': the accuracy tests' must agree."""
    from tests.helpers.accuracy import compare

    rng = np.random.default_rng(2)
    seen = np.zeros(2, dtype=int)
    # quantised: many samples exactly at iso, many exclusions; near_tangent: nearly all excluded
    for name, fam in (("quantised_blobs", "camera"), ("quantised_blobs", "far"), ("marschner_lobb", "near_tangent")):
        vol = volumes.get(name)
        o, d, tmin, tmax = rays.FAMILIES[fam](vol, 1200, rng)
        iso = iso32(vol.iso)
        ref = reference_crossings(vol.values, iso, o, d, vol.spacing, vol.offset, tmin, tmax)
        hits = mt.Isosurface(vol.values, vol.iso, vol.spacing, vol.offset).intersect(o, d, tmin, tmax)
        cmp = compare(fam, hits, ref, vol.values, vol.iso, o, d, tmin, tmax)
        mine = near_tangent(ref, vol.values, iso).excluded
        assert np.array_equal(cmp.excluded, mine), fam
        seen += [int(mine.sum()), int((~mine).sum())]
    assert seen.min() > 500, seen


@pytest.mark.parametrize("argv,status,expect", [
    # usage errors (status 2): the command line alone decides them
    (["bench"], 2, "required: --out"),
    (["bench", "--out", "{out}", "--methods", "nonsense"], 2, "unknown method 'nonsense'"),
    (["bench", "--out", "{out}", "--methods", "march:stride=2"], 2, "no option stride"),
    (["bench", "--out", "{out}", "--methods", "march:step=-1"], 2, "step"),
    (["bench", "--out", "{out}", "--volumes", "nowhere"], 2, "unknown volume 'nowhere'"),
    (["bench", "--out", "{out}", "--families", "sideways"], 2, "unknown ray family 'sideways'"),
    (["bench", "--out", "{out}", "--baselines", "povray"], 2, "unknown baseline 'povray'"),
    (["bench", "--out", "{out}", "--rays", "0"], 2, "--rays: expected an integer >= 1, got 0"),
    (["bench", "--out", "{out}", "--seed", "-1"], 2, "--seed: expected an integer >= 0, got -1"),
    (["bench", "--out", "{out}", "--sizes", "64"], 2, "--sizes: only with --perf"),
    (["bench", "--out", "{out}", "--integrator", "prb"], 2, "--integrator: only with --gradient"),
    (["bench", "--out", "{out}", "--gradient", "--integrator", "prb"], 2, "--integrator: expected one of"),
    (["bench", "--out", "{out}", "--perf", "--scale", "--sizes", "8"], 2, "--sizes: expected an integer >= 16, got 8"),
    (["bench", "--out", "{out}", "--soak", "0"], 2, "--soak: expected an integer >= 1, got 0"),
    (["bench", "--out", "{out}", "--soak", "many"], 2, "--soak: invalid int value"),
    (["bench", "--out", "{out}", "--soak", "10", "--perf"], 2, "--perf, --tet, --gradient and --soak: choose one"),
    (["bench", "--out", "{out}", "--soak", "10", "--volumes", "random8"], 2, "--volumes: not used with --soak"),
    (["bench", "--out", "{out}", "--soak", "10", "--quick"], 2, "--quick: not used with --soak N"),
    # bad input (status 1): a file decides it
    (["bench", "--out", "{file}"], 1, "exists and is not a directory"),
    (["bench", "--out", "{file}", "--soak", "10"], 1, "exists and is not a directory"),
])
def test_cli_bad_arguments(tmp_path, capsys, argv, status, expect):
    out = tmp_path / "out"
    afile = tmp_path / "afile"
    afile.write_text("x")
    argv = [a.format(out=out, file=afile) for a in argv]
    assert cli.main(argv) == status
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("mitsuba-trilinear: error: ") and expect in lines[0], lines[0]
    assert not out.exists() or not any(out.iterdir())
    assert captured.out == ""


def test_cli_tiny_run(tmp_path, capsys):
    out = tmp_path / "b"
    argv = ["bench", "--out", str(out), "--volumes", "random8", "--methods", "interval:depth=8",
            "--families", "inside", "--baselines", "none", "--rays", "200", "--rounds", "1"]
    assert cli.main(argv) == 0, capsys.readouterr().err
    captured = capsys.readouterr()
    assert f"into {out}" in captured.out
    data = json.loads((out / "results.json").read_text())
    (rec,) = data["results"]
    assert (rec["method"], rec["params"], rec["family"], rec["volume"]) == ("interval", {"depth": 8}, "inside",
                                                                           "random8")


def test_method_specs():
    cfgs = bench_run.configs(["march:step=2,refine=4", "analytic"], baselines=[])
    assert [(c.method, c.params, c.is_default) for c in cfgs] == [
        ("march", {"step": 2, "refine": 4}, False), ("analytic", {}, True)]
    sweep = bench_run.configs(["interval"], baselines=[], quick=False)
    assert [c.params["depth"] for c in sweep] == list(bench_run.SWEEPS["interval"][1])
    assert [c.is_default for c in sweep].count(True) == 1
    assert cli_bench._names("interval,march:step=2,refine=4") == ["interval", "march:step=2,refine=4"]


def test_progress_bar():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    bar = bench_run.progress_display(4, True, stream=tty)
    for i in range(4):
        bar.step(f"item {i}")
    bar.close()
    text = tty.getvalue()
    assert text.count("\r") >= 4 and "4/4 steps" in text and "item 3" in text
    assert text.endswith("\n") and text.count("\n") == 1
    plain = io.StringIO()
    bar = bench_run.progress_display(2, True, stream=plain)
    bar.step("a")
    bar.step("b")
    bar.close()
    assert plain.getvalue().splitlines()[1].startswith("bench: 2/2 steps, ") and "\r" not in plain.getvalue()
    quiet = io.StringIO()
    bench_run.progress_display(1, False, stream=quiet).step("a")
    assert quiet.getvalue() == ""


def test_ssdf_reader(tmp_path):
    from mitsuba_trilinear.data import scans as datasets

    rng = np.random.default_rng(0)
    vol = rng.integers(0, 255, size=(5, 4, 3), dtype=np.uint8)
    raw = vol.tobytes()
    blocks = [base64.b64encode(zlib.compress(raw[i:i + 17])).decode() for i in range(0, len(raw), 17)]
    text = ("# comment\n"
            "colorscale = 62.5\n"
            "ncolors = 32\n"
            "name = 'stent'\n"
            f"vol = array 5x4x3 uint8 {';'.join(blocks)}\n"
            "small = array 3 float32 1.5, 2.0, -3.25\n")
    path = tmp_path / "x.ssdf"
    path.write_text(text)
    got = datasets.read_ssdf(path)
    assert got["colorscale"] == 62.5 and got["ncolors"] == 32 and got["name"] == "stent"
    assert got["vol"].dtype == np.uint8 and np.array_equal(got["vol"], vol)
    assert np.array_equal(got["small"], np.array([1.5, 2.0, -3.25], np.float32))


def test_stent_volume():
    from mitsuba_trilinear.data import scans as datasets

    try:
        vol = datasets.stent()
    except datasets.DatasetUnavailable as exc:
        pytest.skip(str(exc))
    assert vol.values.shape == (256, 128, 128)
    above = float((vol.values > datasets.STENT_ISO).mean())
    assert 1e-4 < above < 0.05  # a thin metal mesh in soft tissue
