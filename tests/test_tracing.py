"""Each loop of the kernels and of the integrators (primal passes and replays) is traced once per call.

drjit traces a loop body a second time when the first trace leaves some loop state
unchanged (to drop it), and every loop nested in it again: the Python cost of a render
or of an unfrozen intersection doubles per level. drjit reports each such second trace
in its debug log ("re-recording loop"), which a child process collects here.
"""

from __future__ import annotations

import pytest

from tests.helpers.isolated import run_isolated

SETUP = """
    import os
    import numpy as np
    import drjit as dr
    import mitsuba as mi
    import mitsuba_trilinear as mt
    from mitsuba_trilinear.tet.build import cube_grid_tets
    from tests.helpers.scenes import blob_scene

    z, y, x = np.meshgrid(*(np.arange(12.0),) * 3, indexing="ij")
    values = np.sqrt((x - 5.5) ** 2 + (y - 5.5) ** 2 + (z - 5.5) ** 2) / 11
    rng = np.random.default_rng(0)
    o = rng.normal(size=(500, 3)) * 20 + 5.5
    d = 5.5 - o
    ray = (mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    grid = mt.Isosurface(values, 0.3)
    tets = mt.TetIsosurface(cube_grid_tets(values), 0.3)
    scene = blob_scene({"type": "trilinear", "data": values, "iso": 0.3, "bsdf": {"type": "diffuse"}})

    def render(integrator):
        dr.eval(mi.render(scene, integrator=mt.load_dict(integrator), spp=2, seed=1))

    def differentiate(integrator, forward=False):  # the primal pass and a replay
        params = mi.traverse(scene)
        key = next(k for k in params.keys() if k.endswith(".iso"))
        dr.enable_grad(params[key])
        params.update()
        image = mi.render(scene, params, integrator=mt.load_dict(integrator), spp=2, seed=1)
        if forward:
            dr.forward(params[key])
            dr.eval(dr.grad(image))
        else:
            dr.backward(dr.mean(image))
"""

CASES = {
    "grid": "dr.eval(grid.intersect_kernel(*ray, 0.0, np.inf).t)",
    "grid any-hit": "dr.eval(grid.intersect_kernel(*ray, 0.0, np.inf, any_hit=True).t)",
    "tetrahedral": "tets.intersect(o, d)",
    "iso_path": "render({'type': 'iso_path', 'max_depth': 3})",
    "iso_direct": "render({'type': 'iso_direct'})",
    "iso_volpath": "render({'type': 'iso_volpath', 'max_depth': 3})",
    "iso_aov": "render({'type': 'iso_aov', 'aovs': 'dd:depth', 'integrator': {'type': 'iso_path', 'max_depth': 3}})",
    "iso_prb backward": "differentiate({'type': 'iso_prb', 'max_depth': 3})",
    "iso_prb forward": "differentiate({'type': 'iso_prb', 'max_depth': 3}, forward=True)",
}


@pytest.mark.parametrize("case", CASES)
def test_each_loop_is_traced_once(case):
    out = run_isolated(SETUP, f"""
        os.dup2(1, 2)  # drjit logs to stderr; the test reads stdout
        dr.set_log_level(dr.LogLevel.Debug)
        {CASES[case]}
        dr.set_log_level(dr.LogLevel.Warn)
        print("done", flush=True)
    """, timeout=240)
    assert out.rstrip().endswith("done")
    assert "jit_var_loop" in out, "drjit's log shows no loop: the check would pass whatever happens"
    again = sorted({line.split("re-recording loop")[1].split(" to ")[0].strip()
                    for line in out.splitlines() if "re-recording loop" in line})
    assert again == [], f"{case}: loops traced twice: {again}"
