"""Determinism: the same scene, seed and spp give the same image bytes run after run on one
machine (here: two fresh processes, the second loading drjit's cached kernels), and what may
differ across CPUs is compared with stated tolerances against references committed from
another machine (``tests/helpers/determinism.py`` makes them).

Across CPUs the package's own arithmetic is the same IEEE float32 per lane, but LLVM
compiles it for the host: 8 or 16 lanes, and its own choice of fused multiply-adds, and
numpy's vectorised ``exp`` (the blob volumes) differs in the last bit between AVX2 and
AVX-512 code paths (see ``tests/test_scenes.py``). A last-bit change moves a root by float32
noise, and may flip a ray that grazes a silhouette from hit to miss, which changes that one
sample of a pixel. Hence the tolerances below: hits within 1e-4 cells and the same hit or miss
off tangency; pixels equal to 1e-5 (relative) but for at most 1 % of them.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mitsuba_trilinear.io import images
from mitsuba_trilinear._variant import ISA_ENV
from mitsuba_trilinear.bench.common import machine_info
from tests.helpers import determinism
from tests.helpers.isolated import run_isolated

#: Pixels: relative difference allowed for all but ``PIXEL_FRACTION`` of them.
PIXEL_RTOL, PIXEL_FRACTION = 1e-5, 0.01
#: Hits: difference of t allowed, in grid cells.
HIT_CELLS = 1e-4


def _render_cli(tmp_path, name: str, seed: int) -> dict[str, np.ndarray]:
    scene, res, spp, _ = determinism.RENDERS["blobs_cube"]
    out = tmp_path / f"{name}.exr"
    done = subprocess.run(
        [sys.executable, "-m", "mitsuba_trilinear.cli", "render", str(determinism.ROOT / scene), "-o", str(out),
         "--spp", str(spp), "--res", str(res), "--seed", str(seed), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return {**images.read_exr(out), "png": np.frombuffer(out.with_suffix(".png").read_bytes(), np.uint8)}


@pytest.mark.slow
def test_same_bytes_in_fresh_processes(tmp_path):
    first, again, other = (_render_cli(tmp_path, name, seed) for name, seed in (("a", 2), ("b", 2), ("c", 3)))
    assert first.keys() == again.keys() and {"R", "G", "B", "png"} <= set(first)
    for channel in first:
        assert first[channel].tobytes() == again[channel].tobytes(), channel
    assert first["R"].tobytes() != other["R"].tobytes()  # the seed matters: the check can fail


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(determinism.REFERENCE, allow_pickle=False) as data:
        return dict(data)


def _check_render(name: str, fresh: np.ndarray, reference: dict) -> None:
    committed = reference[f"render_{name}"]
    assert fresh.shape == committed.shape and committed.mean() > 0.05
    off = np.abs(fresh - committed) > PIXEL_RTOL * (1 + np.abs(committed))
    print(f"[{name}] pixels beyond {PIXEL_RTOL:g}: {off.mean():.4%}, max |d| {np.abs(fresh - committed).max():.3g}")
    print(f"[{name}] reference made on: {reference['machine']}")
    assert off.mean() <= PIXEL_FRACTION


def _check_hits(t: np.ndarray, cell: np.ndarray, reference: dict) -> None:
    from mitsuba_trilinear.grid.reference import near_tangent, reference_crossings

    t_ref, cell_ref = reference["hit_t"], reference["hit_cell"]
    o, d = determinism.hit_rays()
    values = determinism.hit_volume()
    grazing = near_tangent(reference_crossings(values, determinism.HIT_ISO, o, d), values,
                           determinism.HIT_ISO).excluded
    hit, hit_ref = np.isfinite(t), np.isfinite(t_ref)
    assert hit_ref.sum() > 1000
    assert np.array_equal(hit[~grazing], hit_ref[~grazing])
    both = hit & hit_ref
    dt_cells = np.abs(t[both].astype(np.float64) - t_ref[both]) * np.linalg.norm(d[both], axis=1)
    print(f"[hits] max |dt| {dt_cells.max():.3g} cells, {int(grazing.sum())} grazing rays")
    assert dt_cells.max() <= HIT_CELLS
    # a hit within the tolerance of a cell face may land in the neighbouring cell
    assert np.mean(cell[both] == cell_ref[both]) >= 0.995


@pytest.mark.parametrize("name", list(determinism.RENDERS))
def test_renders_match_the_committed_reference_within_the_cross_cpu_tolerance(reference, name):
    _check_render(name, determinism.render(name), reference)


def test_hits_match_the_committed_reference_within_the_cross_cpu_tolerance(reference):
    _check_hits(*determinism.hits(), reference)


@pytest.mark.slow
def test_avx2_kernels_match_the_committed_reference_within_the_cross_cpu_tolerance(reference, tmp_path):
    """The other CPU family on this one: a child process builds its LLVM kernels for AVX2
    (8 lanes; ``MITSUBA_TRILINEAR_LLVM_ISA``) and must meet the reference as any CPU does."""
    if not machine_info()["vector"].startswith(("AVX2", "AVX-512")):
        pytest.skip("this CPU has no AVX2, so AVX2 kernels cannot run on it")
    out = tmp_path / "avx2.npz"
    printed = run_isolated(f"""
        import mitsuba as mi
        mi.set_variant("llvm_ad_rgb")  # also where a GPU would be chosen
        import numpy as np
        from mitsuba_trilinear._variant import llvm_target
        from tests.helpers import determinism
        target = llvm_target()
        assert (target["lanes"], target["isa"]) == (8, "AVX2"), target
        t, cell = determinism.hits()
        np.savez({str(out)!r}, t=t, cell=cell,
                 **{{name: determinism.render(name) for name in determinism.RENDERS}})
        print(target)
        """, timeout=600, env={ISA_ENV: "avx2"})
    print(printed)
    with np.load(out, allow_pickle=False) as data:
        fresh = dict(data)
    _check_hits(fresh["t"], fresh["cell"], reference)
    for name in determinism.RENDERS:
        _check_render(name, fresh[name], reference)

