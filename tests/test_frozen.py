"""Standalone launches replay recorded kernels (``dr.freeze``): a garbage Mitsuba scene that
Python's cycle collector frees meanwhile must not abort the process (it did: freeing a
scene enqueues a host callback, which drjit cannot record)."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Each round leaves a scene in a reference cycle, then makes the collector run after
# n allocations, n swept so that collections fall inside recordings (a new ray count
# records anew) for grids and tetrahedral meshes alike.
SCRIPT = textwrap.dedent("""
    import gc
    import numpy as np
    import mitsuba as mi
    import mitsuba_trilinear as mt

    vol = mt.data.blobs("cube", 16)
    rng = np.random.default_rng(0)
    hits = 0
    for surf in (mt.Isosurface(vol, 0.3), mt.TetIsosurface(mt.cube_grid_tets(vol.values, vol.spacing, vol.offset), 0.3)):
        for k, n in enumerate(range(100, 3000, 200)):
            gc.disable()
            garbage = [mi.load_dict({"type": "scene", "s": {"type": "sphere"}})]
            garbage.append(garbage)
            del garbage
            o = rng.uniform(-3, 3, (50 + k, 3))
            gc.set_threshold(n, 10, 10)
            gc.enable()
            hits += int(np.isfinite(surf.intersect(o, -o).t).sum())
    print("hits", hits)
""")


def test_frozen_calls_survive_the_cycle_collector():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert int(run.stdout.split()[-1]) > 100  # rays did hit


def test_collector_state_is_restored(mt):
    from mitsuba_trilinear.frozen import collector_paused

    assert gc.isenabled()
    with collector_paused():
        with collector_paused():  # nested
            assert not gc.isenabled()
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()
    try:
        with collector_paused():
            pass
        assert not gc.isenabled()  # it was off before: stays off
    finally:
        gc.enable()
