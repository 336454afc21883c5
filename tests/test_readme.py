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


def test_readme_commands_match_ci():
    text = README.read_text()
    ci = (README.parent / ".ci" / "run").read_text()
    assert "apt-get install -y libllvm19" in text and "apt-get install -y -qq libllvm19" in ci
    assert 'python -m pip install ".[test]" && python -m pytest -q' in text
    assert 'python -m pip install -q ".[test]"' in ci and "python -m pytest -q" in ci


def test_readme_bench_table_is_the_generated_one():
    """The README's method table is copied from the committed bench output, not typed."""
    results = (README.parent / "docs" / "bench" / "results.md").read_text()
    start = results.index("## Default parameters and baselines")
    table = results[start:].split("\n\n")[1]
    assert table.count("\n") >= 5 and table in README.read_text()
