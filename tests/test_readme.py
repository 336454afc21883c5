"""The README's Python examples run as written (so the README stays true)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_examples_run():
    blocks = _python_blocks()
    assert len(blocks) >= 2
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    hits, image = namespace["hits"], namespace["image"]
    assert np.isinf(hits.t[0]) and abs(hits.t[1] - 4.08) < 0.01 and hits.normal.shape == (2, 3)
    assert image.shape == (256, 256, 3) and float(np.array(image).mean()) > 0
    topo = namespace["topo"]  # the topology example: its comments say what it gives
    assert topo.betti(0.25) == (1, 10, 1) and topo.betti(0.3) == (8, 0, 8) and len(namespace["join"]) > 8
    ball = namespace["ball"]  # the tetrahedral example
    assert abs(float(ball.intersect([[0.0, 0.0, 3.0]], [[0.0, 0.0, -1.0]]).t[0]) - 2.4) < 0.02


def test_readme_commands_match_ci():
    text = README.read_text()
    ci = (README.parent / ".ci" / "run").read_text()
    assert "apt-get install -y libllvm19" in text and "apt-get install -y -qq libllvm19" in ci
    # the same apt packages in the README's test command and in CI
    readme_apt = re.search(r"apt-get install -y ([^&]+)&& python -m pip install \"\.\[test\]\"", text).group(1).split()
    ci_apt = re.search(r"apt-get install -y -qq (.+)", ci).group(1).split()
    assert readme_apt == ci_apt, (readme_apt, ci_apt)
    assert 'python -m pip install ".[test]" && python -m pytest -q' in text
    assert 'python -m pip install -q ".[test]"' in ci and "python -m pytest -q" in ci


def test_readme_bench_table_is_the_generated_one():
    """The README's method table is copied from the committed bench output, not typed."""
    results = (README.parent / "docs" / "bench" / "results.md").read_text()
    start = results.index("## Default parameters and baselines")
    table = results[start:].split("\n\n")[1]
    assert table.count("\n") >= 5 and table in README.read_text()


def test_readme_perf_tables_are_the_generated_ones():
    """The README's speed tables are copied from the committed ``bench --perf`` output."""
    perf = (README.parent / "docs" / "perf" / "perf.md").read_text()
    text = README.read_text()
    tables = [block for block in perf.split("\n\n") if block.startswith("| ")]
    assert len(tables) >= 4
    for table in tables:
        assert table in text, table.splitlines()[0]
    machine = next(line for line in perf.splitlines() if line.startswith("Machine: "))
    assert machine in text


def test_readme_avx2_tables_are_the_generated_ones():
    """The README's 8-lane speed tables are copied from the committed ``bench --perf`` run
    with ``MITSUBA_TRILINEAR_LLVM_ISA=avx2``, whose machine line says so."""
    perf = (README.parent / "docs" / "perf_avx2" / "perf.md").read_text()
    text = README.read_text()
    machine = next(line for line in perf.splitlines() if line.startswith("Machine: "))
    assert "AVX2 (8 lanes; LLVM narrowed" in machine and machine in text
    tables = [block for block in perf.split("\n\n") if block.startswith("| ")]
    for table in tables[:3]:  # rays per second, the public call, a new iso value
        assert table in text, table.splitlines()[0]


def test_readme_avx512_8_tables_are_the_generated_ones():
    """The README's AVX-512-in-packets-of-8 tables are copied from the committed ``bench
    --perf`` run with ``MITSUBA_TRILINEAR_LLVM_ISA=avx512-8``, whose machine line says so."""
    perf = (README.parent / "docs" / "perf_avx512_8" / "perf.md").read_text()
    text = README.read_text()
    machine = next(line for line in perf.splitlines() if line.startswith("Machine: "))
    assert "AVX-512 (8 lanes; LLVM narrowed" in machine and machine in text
    tables = [block for block in perf.split("\n\n") if block.startswith("| ")]
    assert tables[-1].startswith("| blobs | image, spp | iso_path (ours)")
    for table in tables[:3] + tables[-1:]:  # rays per second, the public call, a new iso value; the render
        assert table in text, table.splitlines()[0]


def test_readme_scale_table_is_the_generated_one():
    """The README's large-scan table is copied from the committed ``bench --perf --scale`` output."""
    md = (README.parent / "docs" / "scale" / "scale.md").read_text()
    (table,) = [block for block in md.split("\n\n") if block.startswith("| ")]
    assert "| 1024^3 |" in table and "2048^3 (from 1024^3)" in table
    assert table.strip() in README.read_text()
    header = md.split("\n\n")[0]
    assert header in README.read_text()
    # and the measured 2048^3 scan (``--sizes 1024,2048``), shown below it
    md = (README.parent / "docs" / "scale_2048" / "scale.md").read_text()
    (table,) = [block for block in md.split("\n\n") if block.startswith("| ")]
    assert "| 2048^3 |" in table and "(from" not in table and table.strip() in README.read_text()


def test_readme_tet_table_is_the_generated_one():
    """The README's tetrahedral table is copied from the committed ``bench --tet`` output."""
    table = (README.parent / "docs" / "tet" / "tet.md").read_text().split("\n\n")[0].strip()
    assert table.count("\n") >= 3 and table in README.read_text()


def test_readme_gradient_tables_are_the_generated_ones():
    """The README's gradient-cost tables are copied from the committed ``bench --gradient`` outputs."""
    text = README.read_text()
    for name in ("iso_prb", "iso_prb_projective"):
        md = (README.parent / "docs" / "gradient" / name / "gradient.md").read_text()
        (table,) = [block for block in md.split("\n\n") if block.startswith("| ")]
        assert f"| {name} |" in table and table in text
