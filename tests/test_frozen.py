"""Standalone launches replay recorded kernels (``dr.freeze``): a garbage Mitsuba scene that
Python's cycle collector frees meanwhile must not abort the process (it did: freeing a
scene enqueues a host callback, which drjit cannot record); a replay for another number
of rays gives those rays' hits; bad rays are refused in replays too."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent

# Each round leaves a scene in a reference cycle, then makes the collector run after
# n allocations, n swept so that collections fall inside recordings (a new scene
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


def _same_hits(a, b):
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.cell, b.cell)
    np.testing.assert_array_equal(a.normal, b.normal)
    np.testing.assert_array_equal(a.local, b.local)


def _surfaces(mt, iso):
    vol = mt.data.blobs("cube", 16)
    return (mt.Isosurface(vol, iso), mt.TetIsosurface(mt.cube_grid_tets(vol.values, vol.spacing, vol.offset), iso))


@pytest.mark.parametrize("iso", [0.3, 5.0], ids=["surface", "empty"])
def test_replays_for_other_ray_counts_give_those_rays_hits(mt, iso):
    """drjit 1.5 replays one recording for every number of rays: a kernel that sized
    anything by the rays (``dr.ravel``, ``dr.full(.., n)``) returned the recorded size."""
    rng = np.random.default_rng(3)
    o = rng.normal(size=(300, 3)) * 3
    d = rng.uniform(-1, 1, (300, 3)) - o / 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # iso 5.0: the empty surface is warned about
        surfaces = _surfaces(mt, iso)
    for surf in surfaces:
        whole = surf.intersect(o, d)
        assert whole.t.shape == (300,) and whole.normal.shape == (300, 3)
        if iso == 0.3:
            assert np.isfinite(whole.t).sum() > 20
        for n in (300, 7, 1, 120, 7):
            part = surf.intersect(o[:n], d[:n])
            assert part.t.shape == (n,) and part.normal.shape == (n, 3) and part.local.shape == (n, 3)
            _same_hits(part, type(whole)(whole.t[:n], whole.normal[:n], whole.cell[:n], whole.local[:n]))


@pytest.mark.parametrize("bad", ["origins", "directions", "tmin", "tmax"])
def test_the_kernel_reports_bad_rays_between_good_calls(mt, bad):
    """Origins, directions and bound arrays are checked in the kernel that reads them
    (hits.kernel_rays): a bad value is refused naming its argument, in a replay too,
    and the calls around it are not disturbed."""
    rng = np.random.default_rng(4)
    o = rng.normal(size=(64, 3)) * 3
    d = rng.uniform(-1, 1, (64, 3)) - o / 3
    lo, hi = np.zeros(64), np.full(64, np.inf)
    for surf in _surfaces(mt, 0.3):
        good = surf.intersect(o, d, lo, hi)
        for value in (np.nan, np.inf) if bad in ("origins", "directions") else (np.nan,):
            args = {"origins": o.copy(), "directions": d.copy(), "tmin": lo.copy(), "tmax": hi.copy()}
            args[bad][17] = value
            for _ in range(2):  # the second call is a replay
                with pytest.raises(ValueError, match=f"^{bad}: contains"):
                    surf.intersect(args["origins"], args["directions"], args["tmin"], args["tmax"])
                _same_hits(surf.intersect(o, d, lo, hi), good)
