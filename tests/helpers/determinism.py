"""The committed cross-CPU references of ``tests/test_determinism.py``: what they hold and how
they are made. Regenerate them (on any CPU; the test then compares other CPUs with it) with

    python -m tests.helpers.determinism
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "tests" / "data" / "determinism.npz"

#: The renders: scene, film width (square), spp, seed.
RENDERS = {"blobs_cube": ("scenes/blobs_cube.xml", 24, 4, 2), "tet_blobs": ("scenes/tet_blobs.xml", 24, 4, 2)}
#: The rays of the hit reference: this many, from this seed, at the blobs of ``hit_volume``.
HIT_RAYS, HIT_SEED, HIT_ISO = 2048, 12, 0.3


def hit_volume() -> np.ndarray:
    import mitsuba_trilinear as mt

    return mt.data.blobs("cube", 32).values


def hit_rays() -> tuple[np.ndarray, np.ndarray]:
    """Rays from a sphere of radius 3 around the unit cube at points inside it (unit placement:
    the grid box is ``[0, 31]^3`` in grid units, so both are scaled by 31)."""
    rng = np.random.default_rng(HIT_SEED)
    o = rng.normal(size=(HIT_RAYS, 3))
    o = 0.5 + 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(0.15, 0.85, (HIT_RAYS, 3)) - o
    return o * 31, d * 31


def render(name: str) -> np.ndarray:
    """``RENDERS[name]`` rendered as the command line does (passes, the package's film), float32 RGB."""
    import mitsuba_trilinear as mt
    from mitsuba_trilinear.scene import load_file_with

    scene_file, res, spp, seed = RENDERS[name]
    scene = load_file_with(ROOT / scene_file, film_size=(res, res))
    return mt.render_image(scene, spp=spp, seed=seed).rgb.astype(np.float32)


def hits() -> tuple[np.ndarray, np.ndarray]:
    """``t`` and ``cell`` of the kernel's hits of :func:`hit_rays`."""
    import mitsuba_trilinear as mt

    result = mt.Isosurface(hit_volume(), HIT_ISO).intersect(*hit_rays())
    return np.asarray(result.t, np.float32), np.asarray(result.cell, np.int64)


def make() -> dict[str, np.ndarray]:
    from mitsuba_trilinear.bench.common import machine_info, machine_label

    t, cell = hits()
    return {**{f"render_{name}": render(name) for name in RENDERS}, "hit_t": t, "hit_cell": cell,
            "machine": np.array(machine_label(machine_info()))}  # a str array: no pickle to load


if __name__ == "__main__":
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(REFERENCE, **make())
    print(f"wrote {REFERENCE}")
