"""The soak (``mitsuba_trilinear.bench.soak``, ``bench --soak N``).

* a test-sized run over every volume family and ray family: no
  well-conditioned ray fails, and most rays are well-conditioned (but tangent
  rays mostly are not);
* the definition of well-conditioned on rays whose answer is known: head-on
  hits and far misses are, tangent rays, rays lying in the surface and rays
  entering the box within float32 noise of it are not;
* the stability proof that saves most perturbed evaluations never disagrees
  with evaluating them all;
* the command line: files, figures, exit status 1 with the failing cases saved.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from mitsuba_trilinear import cli
from mitsuba_trilinear.bench import metrics
from mitsuba_trilinear.bench import run as bench_run
from mitsuba_trilinear.bench import soak
from mitsuba_trilinear.data import scans
from mitsuba_trilinear.grid.reference import f32, iso32, reference_crossings


def conditioned(values, iso, o, d, tmin=0.0, tmax=np.inf, spacing=1.0, offset=0.0, shortcut=True):
    o, d = f32(np.atleast_2d(o)), f32(np.atleast_2d(d))
    n = o.shape[0]
    tmin, tmax = np.full(n, float(tmin)), np.full(n, float(tmax))
    ref = reference_crossings(values, iso32(iso), o, d, spacing, offset, tmin, tmax)
    return ref, soak.conditioning(ref, values, iso32(iso), tmin, tmax, shortcut=shortcut)


def sphere(n=17):
    """|x|^2 on [-1, 1]^3 (spacing 1/8: exact in float32)."""
    axis = np.linspace(-1, 1, n)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return (x * x + y * y + z * z).astype(np.float32), 2.0 / (n - 1), (-1.0, -1.0, -1.0)


def test_head_on_hits_and_far_misses_are_well_conditioned():
    values, h, off = sphere()
    o = [[-2.0, 0.03125, 0.0625], [-2.0, 0.9, 0.9], [-2.0, 1.5, 0.0], [0.0, 0.0, 0.0]]
    d = [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    ref, cond = conditioned(values, 0.36, o, d, spacing=h, offset=off)
    hit = np.isfinite(ref.t_first)
    assert hit.tolist() == [True, False, False, True]  # through the sphere, beside it, beside the box, from inside
    assert cond.well.all() and cond.proven.all()
    assert cond.evaluations == 0  # all proven stable: no perturbed reference evaluated


def test_tangent_ray_is_ill_conditioned_but_rays_a_little_off_are_not(mt):
    values, h, off = sphere()
    iso = 0.36
    d = np.array([[1.0, 0.0, 0.0]])

    def hits(b):
        o = np.stack([np.full_like(b, -2.0), b, np.zeros_like(b)], axis=1)
        return np.isfinite(reference_crossings(values, iso32(iso), o, np.repeat(d, b.size, 0), h, off).t_first)

    lo, hi = np.array([0.0]), np.array([0.9])  # hit at b = 0, miss at 0.9: bisect to the silhouette
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        inside = hits(mid)
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    b_star = float(lo[0])
    assert 0.5 < b_star < 0.62
    b = np.array([b_star, b_star - 1e-2 * h, b_star + 1e-2 * h])  # tangent, a hundredth of a cell in / out
    o = np.stack([np.full(3, -2.0), b, np.zeros(3)], axis=1)
    ref, cond = conditioned(values, iso, o, np.repeat(d, 3, 0), spacing=h, offset=off)
    assert cond.well.tolist() == [False, True, True]
    assert not (cond.origin_stable[0] and cond.iso_stable[0])
    assert np.isfinite(ref.t_first).tolist()[1:] == [True, False]
    # ours agrees on the well-conditioned two
    got = mt.Isosurface(values, iso, spacing=h, offset=off).intersect(f32(o[1:]), f32(d.repeat(2, 0)))
    assert np.isfinite(got.t).tolist() == [True, False]


def test_ray_lying_in_the_surface_is_ill_conditioned():
    """f = x, iso 2: along the grid plane x = 2 the field is the iso value itself. The reference
    sees no crossing (nor does it with iso moved either way); only the start flips side."""
    values = np.broadcast_to(np.arange(5.0, dtype=np.float32), (5, 5, 5)).copy()
    ref, cond = conditioned(values, 2.0, [[2.0, -3.0, 1.5], [2.5, -3.0, 1.5]], [[0.0, 1.0, 0.0]] * 2,
                            tmin=3.5, tmax=5.5)
    assert not np.isfinite(ref.t_first).any()
    assert cond.well.tolist() == [False, True]
    assert not cond.iso_stable[0] and cond.origin_stable[0]


def test_entry_within_float32_noise_of_the_surface_is_ill_conditioned():
    """f = x, entering the face x = 0 from 1000 cells away: t is only known to ~6e-5 there, so a
    surface 1e-5 cells inside the face may be met before the entry or not at all; 1e-2 cells is clear.
    Neither the iso value's nor the origin's ulps move the entry (the origin moves along the ray)."""
    values = np.broadcast_to(np.arange(5.0, dtype=np.float32), (5, 5, 5)).copy()
    for iso, well in ((-1e-5, False), (-1e-2, True)):
        ref, cond = conditioned(values, iso, [[-1000.0, 1.5, 2.5]], [[1.0, 0.0, 0.0]])
        assert not np.isfinite(ref.t_first[0])  # inside from the entry on
        assert cond.iso_stable[0] and cond.origin_stable[0]
        assert bool(cond.range_stable[0]) is well and bool(cond.well[0]) is well


def test_perturbation_sizes():
    values, h, off = sphere()
    ref, cond = conditioned(values, 0.36, [[-2.0, 0.03125, 0.0625], [1000.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]] * 2,
                            spacing=h, offset=off)
    assert cond.eta == 4 * 2.0**-22  # 4 ulps of the largest sample, 3
    # grid origins (-8, 8.25, 8.5) and (8008, 8, 8): 4 ulps of max(|o|, 16) per component
    assert np.array_equal(cond.eps, [[4 * 2.0**-19] * 3, [4 * 2.0**-11, 4 * 2.0**-19, 4 * 2.0**-19]])


def test_log_histogram_quantiles():
    values = np.r_[np.zeros(50), 10 ** np.random.default_rng(1).uniform(-9, -1, 20000)]
    hist = soak.LogHistogram()
    for part in np.array_split(values, 7):
        hist.add(part)
    assert hist.n == values.size and hist.max == values.max()
    for q in (0.5, 0.9, 0.99):
        assert hist.quantile(q) == pytest.approx(np.quantile(values, q), rel=0.025)
    assert hist.quantile(0.001) == 0.0 and soak.LogHistogram().quantile(0.5) is None


@pytest.mark.slow
def test_proof_agrees_with_evaluating_every_perturbation():
    proven = checked = 0
    for index in range(len(soak.VOLUME_FAMILIES) * 2):
        try:
            case = soak.make_case(3, index, 300)
        except scans.DatasetUnavailable:
            continue
        vol = case.volume
        iso = iso32(vol.iso)
        ref = reference_crossings(vol.values, iso, case.o, case.d, vol.spacing, vol.offset, case.tmin, case.tmax)
        fast = soak.conditioning(ref, vol.values, iso, case.tmin, case.tmax)
        full = soak.conditioning(ref, vol.values, iso, case.tmin, case.tmax, shortcut=False)
        assert np.array_equal(fast.well, full.well), (index, case.volume_family, case.ray_family)
        assert full.well[fast.proven].all()
        assert full.evaluations == 10 * case.n and fast.evaluations <= full.evaluations
        if case.volume_family == "non_finite":
            assert not fast.proven.any()  # no Lipschitz bound: always evaluated
        proven += int(fast.proven.sum())
        checked += case.n
    assert proven > 0.5 * checked


@pytest.mark.slow
def test_soak_every_family_no_failures():
    n = 2 * len(soak.VOLUME_FAMILIES) * 800
    res = soak.run_soak(n, seed=11, case_rays=800, progress=False)
    total = res["total"]
    assert total["rays"] == n and sum(c["rays"] for c in res["cases"]) == n
    for key in ("by_volume_family", "by_ray_family"):
        assert sum(r["rays"] for r in res[key].values()) == n
    assert set(res["by_ray_family"]) == set(soak.RAY_FAMILIES)
    missing = set(soak.VOLUME_FAMILIES) - set(res["by_volume_family"])
    assert missing <= {"ct_stent"} and (not missing or any("ct_stent" in note for note in res["notes"]))
    assert total["failures"] == 0, json.dumps(res["failures"][:5], indent=1)
    assert total["ref_hits"] > 2000  # the well-conditioned hits actually compared
    assert total["well_fraction"] > 0.75, total
    fam = res["by_ray_family"]
    assert fam["camera"]["well_fraction"] > 0.95 and fam["inside"]["well_fraction"] > 0.95
    assert fam["near_tangent"]["well_fraction"] < 0.6  # tangent rays: the definition must catch them
    assert 0.4 < total["proven_fraction"] < total["well_fraction"]
    assert total["median_dt"] < 1e-4 and total["max_dt"] < metrics.WRONG_CELLS


def test_bench_soak_command(tmp_path, capsys):
    out = tmp_path / "soak"
    assert cli.main(["bench", "--soak", "3000", "--seed", "5", "--out", str(out)]) == 0, capsys.readouterr().err
    captured = capsys.readouterr()
    assert f"wrote soak.json and soak.md into {out} (3000 rays" in captured.out
    assert sorted(p.name for p in out.iterdir()) == ["soak.json", "soak.md"]  # nothing failed, no temporaries
    res = json.loads((out / "soak.json").read_text())
    total = res["total"]
    assert res["settings"]["rays"] == total["rays"] == 3000 and res["settings"]["seed"] == 5
    assert sum(c["rays"] for c in res["cases"]) == 3000 == sum(r["rays"] for r in res["by_ray_family"].values())
    assert total["cases"] == len(res["cases"]) >= len(soak.VOLUME_FAMILIES) - 1
    assert total["well"] == sum(c["well"] for c in res["cases"]) and 0 < total["well"] <= 3000
    assert total["failures"] == 0 and res["failures"] == []
    assert total["mrays_per_s"] > 0 and total["median_dt"] <= total["p99_dt"] <= total["max_dt"]
    text = (out / "soak.md").read_text()
    assert res["machine"]["cpu"] in text and "**PASS**" in text and "| all | 3000 |" in text
    for name in res["by_volume_family"]:
        assert f"| {name} |" in text


def test_bench_soak_fails_and_saves_the_cases(tmp_path, capsys, monkeypatch):
    """Ours made to miss everything: every well-conditioned hit is a failure, status 1, and each
    saved case rebuilds from (seed, case, requested)."""
    monkeypatch.setattr(bench_run.MethodRunner, "hit_t",
                        staticmethod(lambda hit, shift: np.full(len(np.asarray(hit.t)), np.inf)))
    out = tmp_path / "soak"
    assert cli.main(["bench", "--soak", "600", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("mitsuba-trilinear: error: soak: ") and "well-conditioned rays failed" in err[-1]
    res = json.loads((out / "soak.json").read_text())
    assert res["total"]["fn"] == res["total"]["ref_hits"] == res["failures_total"] > 0
    assert res["total"]["fp"] == res["total"]["wrong"] == 0
    saved = np.load(out / "soak_failures.npz")
    assert "FAIL" in (out / "soak.md").read_text()
    for f in res["failures"][:20]:
        assert f["kind"] == ["fn"] and f["t_ours"] is None and f["t_ref"] is not None
        case = soak.make_case(f["seed"], f["case"], f["requested"])
        assert case.o[f["ray"]].tolist() == f["origin"] and case.d[f["ray"]].tolist() == f["direction"]
        assert np.array_equal(saved[f"case_{f['case']}"], case.volume.values, equal_nan=True)
        assert (case.volume_family, case.ray_family) == (f["volume_family"], f["ray_family"])
