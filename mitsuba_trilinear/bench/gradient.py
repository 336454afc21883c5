"""The cost of a gradient step: ``mi.render(scene, params)`` + ``dr.backward`` against a
primal render at the same spp, and the memory each needs (``bench --gradient``).

The scene is the demo's cube of blobs (:func:`~mitsuba_trilinear.examples.demo.paper_scene`)
with the derivatives of every sample (``blobs.data``) tracked. Each measurement runs in
a fresh process, so that its peak resident memory is its own: the primal render, and
the gradient step (primal pass + adjoint replay of the differentiable integrator).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from ..checks import as_int
from .common import BenchError, json_bytes, machine_info, machine_label, write_results

SIZES = (64, 256)
#: (image side, spp, timed rounds), full and quick.
SETTINGS = ((128, 16, 3), (48, 4, 2))
INTEGRATORS = ("iso_prb", "iso_prb_projective")

_SCRIPT = textwrap.dedent("""
    import ctypes, gc, json, resource, statistics, sys, time
    import drjit as dr, mitsuba as mi
    import mitsuba_trilinear as mt
    from mitsuba_trilinear import data
    from mitsuba_trilinear.examples import demo
    n, res, spp, rounds, integrator, mode = sys.argv[1:7]
    n, res, spp, rounds = int(n), int(res), int(spp), int(rounds)
    d = demo.paper_scene("cube", iso=0.25, res=res, spp=spp, volume=data.blobs("cube", n).values)
    d["integrator"] = {"type": integrator, "max_depth": demo.MAX_DEPTH}
    scene = mt.load_dict(d)
    params = mi.traverse(scene)
    if mode == "gradient":
        dr.enable_grad(params["blobs.data"])
        params.update()
    def rss():  # resident now
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize()
    def peak():  # the resident high-water mark (VmHWM) since the last reset
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))
    # The loaded scene's own footprint: the load's garbage freed and given back to the system.
    gc.collect()
    dr.flush_malloc_cache()
    trim = getattr(ctypes.CDLL(None), "malloc_trim", None)  # glibc
    if trim is not None:
        trim(0)
    base = rss()
    # The calls' own peak: the scene load's peak reset (Linux: "5" sets VmHWM to the resident
    # set). Resident memory after the calls can fall below ``base`` where glibc gives the
    # load's temporaries back meanwhile.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    times = []
    for k in range(rounds + 1):  # the first call traces and compiles
        start = time.perf_counter()
        if mode == "gradient":
            image = mi.render(scene, params, spp=spp, seed=k)
            dr.backward(dr.mean(dr.square(image), axis=None))
            grad = dr.grad(params["blobs.data"])
            dr.eval(grad)
            dr.set_grad(params["blobs.data"], 0.0)
        else:
            image = mi.render(scene, spp=spp, seed=k)
            dr.eval(image)
        dr.sync_thread()
        times.append(time.perf_counter() - start)
    top = peak()
    print(json.dumps({"first_s": times[0], "median_s": statistics.median(times[1:]), "rss_after_load": base,
                      "rss_after": rss(), "peak_rss_calls": top, "step_memory": top - base,
                      "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
""")


def _measure(n: int, res: int, spp: int, rounds: int, integrator: str, mode: str) -> dict:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    done = subprocess.run([sys.executable, "-c", _SCRIPT, str(n), str(res), str(spp), str(rounds), integrator, mode],
                          capture_output=True, text=True, env=env)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise BenchError(f"gradient benchmark ({mode}, {n}^3, {integrator}) failed: {tail[0]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_gradient(out=None, quick: bool = False, sizes=None, rounds: int | None = None,
                 integrator: str = "iso_prb", report=print) -> dict:
    """Time and memory of primal renders and gradient steps for each blob size."""
    if integrator not in INTEGRATORS:
        raise BenchError(f"integrator: expected one of {', '.join(INTEGRATORS)}, got {integrator!r}")
    res, spp, default_rounds = SETTINGS[1 if quick else 0]
    rounds = as_int(rounds if rounds is not None else default_rounds, "rounds", minimum=1)
    sizes = [as_int(n, "sizes", minimum=2) for n in (sizes or ((32, 64) if quick else SIZES))]
    started = time.perf_counter()
    records = []
    for n in sizes:
        record = {"n": n, "res": res, "spp": spp, "integrator": integrator}
        for mode in ("primal", "gradient"):
            record[mode] = _measure(n, res, spp, rounds, integrator, mode)
            report(f"{n}^3 {mode}: {record[mode]['median_s']:.3f} s, {record[mode]['step_memory'] / 2**20:.0f} MiB "
                   f"over the loaded scene")
        record["time_ratio"] = record["gradient"]["median_s"] / record["primal"]["median_s"]
        record["memory_ratio"] = record["gradient"]["step_memory"] / max(record["primal"]["step_memory"], 1)
        records.append(record)
    results = {"machine": machine_info(), "records": records,
               "settings": {"quick": quick, "rounds": rounds, "elapsed_s": time.perf_counter() - started,
                            "scene": "demo cube of blobs, iso 0.25, derivatives of every sample (blobs.data)"}}
    if out is not None:
        write_gradient(Path(out), results)
    return results


def gradient_markdown(results: dict) -> str:
    m = results["machine"]
    lines = [f"# Gradient step vs primal render ({machine_label(m)}, {m['usable_cores']} cores, {m['variant']})", "",
             "| grid | image | spp | integrator | primal s | gradient s | time ratio | primal MiB | gradient MiB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results["records"]:
        lines.append(f"| {r['n']}^3 | {r['res']}^2 | {r['spp']} | {r['integrator']} | {r['primal']['median_s']:.3f} | "
                     f"{r['gradient']['median_s']:.3f} | {r['time_ratio']:.2f} | {r['primal']['step_memory'] / 2**20:.0f} | "
                     f"{r['gradient']['step_memory'] / 2**20:.0f} |")
    lines += ["", f"Median of {results['settings']['rounds']} rounds after a first (compiling) call; each "
              "measurement in a fresh process. Memory: the calls' peak resident memory (the high-water mark, "
              "reset once the scene is loaded) minus the loaded scene's."]
    return "\n".join(lines) + "\n"


def write_gradient(out: Path, results: dict) -> list[Path]:
    return write_results(out, {"gradient.json": json_bytes(results), "gradient.md": gradient_markdown(results).encode()})
