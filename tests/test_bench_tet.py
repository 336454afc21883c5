"""``mitsuba-trilinear bench --tet``: our tetrahedral walk against a marching-tetrahedra mesh."""

from __future__ import annotations

import json

import pytest

from mitsuba_trilinear import cli

pytest.importorskip("scipy")


@pytest.mark.slow
def test_bench_tet_quick_writes_tables_and_both_methods_agree_with_the_reference(tmp_path, capsys):
    assert cli.main(["bench", "--tet", "--quick", "--rounds", "1", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "tet.json").read_text())
    assert [r["mesh"] for r in results["records"]] == ["scattered", "grid"]
    for r in results["records"]:
        for method in ("ours", "mt"):
            acc = r["accuracy"][method]
            assert acc["fn"] == 0 and acc["fp"] == 0 and acc["max_dt"] < 1e-3, (r["mesh"], method, acc)
            assert r["mrays_per_s"][method] > 0
        assert 0 < r["active_tets"] < r["tets"] and r["mt_triangles"] > 0
        assert r["ours_vs_mt_hits_agree"] > 0.999
    text = (tmp_path / "tet.md").read_text()
    assert text.startswith("| mesh | tets |") and "scattered" in text
    assert "wrote tet.json and tet.md" in capsys.readouterr().out


def test_bench_tet_refuses_perf_options(tmp_path, capsys):
    assert cli.main(["bench", "--tet", "--perf", "--out", str(tmp_path)]) == 2  # a usage error
    assert "--perf, --tet, --gradient and --soak: choose one" in capsys.readouterr().err
    assert cli.main(["bench", "--tet", "--sizes", "64", "--out", str(tmp_path)]) == 2
    assert "--sizes: not used with --tet" in capsys.readouterr().err
