"""``bench --gradient``: the cost of a gradient step against a primal render (issue 11)."""

from __future__ import annotations

import json

import pytest

from mitsuba_trilinear.bench import gradient
from mitsuba_trilinear.bench.common import BenchError
from mitsuba_trilinear.cli.main import main


def test_gradient_bench_measures_both_modes(tmp_path, capsys):
    assert main(["bench", "--gradient", "--quick", "--sizes", "16", "--rounds", "1", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "gradient.json").read_text())
    (record,) = results["records"]
    assert record["n"] == 16 and record["integrator"] == "iso_prb"
    for mode in ("primal", "gradient"):
        assert record[mode]["median_s"] > 0 and record[mode]["rss_after_load"] > 0
        # the calls' peak over the loaded scene: never below what they hold at the end
        assert record[mode]["step_memory"] == record[mode]["peak_rss_calls"] - record[mode]["rss_after_load"]
        assert record[mode]["peak_rss_calls"] >= record[mode]["rss_after"]
    # the ratio is what the two medians give; how large it is, the bench reports (one round
    # on a shared host can put the two either way round: no timed assertion here)
    assert record["time_ratio"] == pytest.approx(record["gradient"]["median_s"] / record["primal"]["median_s"])
    assert results["machine"]["cpu"]  # every figure names its machine
    assert "| 16^3 |" in (tmp_path / "gradient.md").read_text()
    assert "gradient.json" in capsys.readouterr().out


def test_gradient_bench_refuses_unknown_integrator():
    with pytest.raises(BenchError, match="integrator: expected one of"):
        gradient.run_gradient(integrator="path")


def test_gradient_bench_options_only_with_gradient(tmp_path, capsys):
    assert main(["bench", "--perf", "--integrator", "iso_prb", "--out", str(tmp_path)]) == 2  # a usage error
    assert "--integrator: only with --gradient" in capsys.readouterr().err
