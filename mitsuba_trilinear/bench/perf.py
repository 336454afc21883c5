"""Speed: our kernel against Mitsuba's ``sdfgrid`` and a marching-cubes mesh through Embree.

``mitsuba-trilinear bench --perf --out DIR`` measures, in one process:

* **rays/s** of ``Isosurface.intersect_kernel`` (frozen replay), ``sdfgrid``
  and the marching-cubes mesh (``scene.ray_intersect_preliminary``), timed
  round robin on the same rays: primary rays (a 512^2 pinhole camera) and
  incoherent secondary rays (cosine-distributed bounces leaving our first
  hits, as many as the primary rays), on the blob volume at 64^3 .. 512^3
  and the CT volume when installed;
* **a new iso value to the first finished hits**: ``set_iso`` + the primary
  rays, against marching cubes + scene (BVH) build + the same rays;
* **full renders**: ``iso_path`` on the paper's blob scene against Mitsuba's
  ``path`` on the same scene with the marching-cubes mesh in place of the
  isosurface (same camera, lights, materials, sampler and seed), with the
  blobs at 64^3 and 256^3 samples (``--quick``: 64^3 only);
* **set-up time and memory** per volume: our bytes beyond the samples, the
  mesh's vertex and index buffers, and each structure's growth of the
  process's resident memory;
* **JIT compile time**: our first call in a fresh process with an empty
  kernel cache, against its replay.

Each timed value is the median of ``rounds`` rounds. Outputs: ``perf.json``
and ``perf.md`` in ``out``.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from . import baselines as _baselines
from . import rays as _rays
from . import volumes as _volumes
from ..checks import as_int
from .common import BenchError, json_bytes, machine_info, machine_label, progress_display, sync, write_results
from .run import BaselineRunner, Config, MethodRunner

#: Samples per axis of the blob volumes (full run, --quick).
SIZES = (64, 128, 256, 512)
QUICK_SIZES = (64, 128)
BLOB_ISO, BLOB_NEW_ISO = 0.25, 0.3
CT_NEW_ISO = 850.0
#: Primary rays per side of the camera image (full, quick).
CAMERA_SIDE = (512, 256)
ROUNDS = (7, 3)
#: Renders: (image side, spp, blob samples per axis) of each row, full and quick.
RENDER = (((512, 64, 64), (512, 64, 256)), ((128, 8, 64),))
RENDER_ROUNDS = (3, 2)
#: The target sizes of the issue: ratios at this size are the headline.
HEADLINE_N = 256


def _rss() -> int:
    """Resident memory of this process in bytes (Linux), 0 where unknown."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def blob_volume(n: int, iso: float = BLOB_ISO) -> _volumes.BenchVolume:
    from .. import data

    return _volumes.BenchVolume(f"blobs_{n}", data.blobs("cube", n).values, (2.0 / (n - 1),) * 3,
                                (-1.0, -1.0, -1.0), iso, f"8 blobs at cube corners, {n}^3, iso {iso:g}", "blobs")


def perf_volumes(sizes, ct: bool, notes: list) -> list[tuple[_volumes.BenchVolume, float]]:
    """``(volume, second iso value)`` for each blob size and the CT scan."""
    out = [(blob_volume(n), BLOB_NEW_ISO) for n in sizes]
    if ct:
        try:
            out.append((_volumes.get("ct_stent"), CT_NEW_ISO))
        except Exception as exc:  # noqa: BLE001 (DatasetUnavailable: package missing)
            notes.append(f"volume ct_stent skipped: {exc}")
    return out


def secondary_rays(vol, o, d, t, normal, count: int, rng):
    """Cosine-distributed directions around our hit normals, leaving the hit points.

    Origins are moved 1e-3 cells off the surface along the normal, so no
    method re-finds the point the ray leaves from.
    """
    hit = np.flatnonzero(np.isfinite(t))
    if hit.size == 0:
        raise BenchError(f"{vol.name}: no primary ray hits the surface; cannot make secondary rays")
    pick = hit[rng.integers(0, hit.size, count)]
    n = normal[pick].astype(np.float64)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = o[pick].astype(np.float64) + t[pick, None].astype(np.float64) * d[pick].astype(np.float64)
    helper = np.where(np.abs(n[:, :1]) > 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    u = rng.random((count, 2))
    r, phi = np.sqrt(u[:, 0]), 2 * np.pi * u[:, 1]
    dirs = (r * np.cos(phi))[:, None] * t1 + (r * np.sin(phi))[:, None] * t2 + np.sqrt(1 - u[:, :1]) * n
    origins = p + 1e-3 * vol.cell_size * n
    return (origins.astype(np.float32), dirs.astype(np.float32), np.zeros(count), np.full(count, np.inf))


def _round_robin(runners: dict, args: dict, rounds: int) -> dict:
    """Median seconds per call of each runner on its prepared rays, interleaved."""
    times: dict = {name: [] for name in runners}
    for name, runner in runners.items():  # untimed warm-up (compiles / records)
        sync(runner.trace(args[name])[1])
    for _ in range(rounds):
        for name, runner in runners.items():
            start = time.perf_counter()
            sync(runner.trace(args[name])[1])
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(v) for name, v in times.items()}


def _public_cost(runner, kernel_args, rays, rounds: int) -> dict:
    """Median seconds of the public ``Isosurface.intersect`` (numpy rays in, hits with
    normals out) and of the kernel call it wraps, on the same rays, interleaved."""
    surf = runner.surf
    sync(runner.trace(kernel_args)[1])
    surf.intersect(*rays)
    kernel, public = [], []
    for _ in range(rounds):
        start = time.perf_counter()
        sync(runner.trace(kernel_args)[1])
        kernel.append(time.perf_counter() - start)
        start = time.perf_counter()
        surf.intersect(*rays)
        public.append(time.perf_counter() - start)
    k, p = statistics.median(kernel), statistics.median(public)
    return {"kernel_s": k, "public_s": p, "ratio": p / k}


def _hit_t(runners: dict, args: dict) -> dict:
    """Each runner's hit parameters on its prepared rays (inf on a miss), in ray units:
    that the timed methods find the same surface on the same rays is checkable."""
    return {name: runner.hit_t(runner.trace(args[name])[0], 0.0) for name, runner in runners.items()}


def _agreement(t: dict) -> dict:
    """Per baseline, the fraction of rays on which it and ours agree about hit or miss."""
    ours = np.isfinite(t["ours"])
    return {name: float(np.mean(np.isfinite(v) == ours)) for name, v in t.items() if name != "ours"}


def _build(name: str, vol, new_iso: float):
    """A runner for ``ours`` or a baseline, with its set-up time and resident-memory growth.
    Ours declares the iso values the bench changes to (``iso_range``), as a user who
    sweeps them would: the bricks they need are stored from the start."""
    before = _rss()
    if name == "ours":
        sweep = (min(vol.iso, new_iso), max(vol.iso, new_iso))
        runner = MethodRunner(Config("interval", {"iso_range": sweep}, "method"), vol, frozen=True)
    else:
        runner = BaselineRunner(Config(name, {}, "baseline"), vol)
    return runner, max(0, _rss() - before)


def _iso_change(vol, surf, ours_args, mesh_args, iso_pair, rounds: int) -> dict:
    """Seconds from a new iso value to finished first hits: ours (``rounds`` distinct values
    from the first of ``iso_pair`` to the second, each with its own occupancy sizes) vs
    marching cubes + BVH + hits (alternating the pair), and our steady call at one iso."""
    import drjit as dr

    def hits():
        hit = surf.intersect_kernel(*ours_args, frozen=True)
        sync((hit.t, hit.cell, hit.local))

    ours, mesh, steady = [], [], []
    for iso in np.linspace(iso_pair[0], iso_pair[1], rounds + 1)[1:]:
        start = time.perf_counter()
        surf.set_iso(float(iso))
        hits()
        ours.append(time.perf_counter() - start)
    for _ in range(rounds):
        start = time.perf_counter()
        hits()
        steady.append(time.perf_counter() - start)
    for k in range(rounds):
        changed = _volumes.BenchVolume(vol.name, vol.values, vol.spacing, vol.offset, iso_pair[(k + 1) % 2],
                                       vol.description)
        start = time.perf_counter()
        base = _baselines.mesh(changed)
        pi = base.scene.ray_intersect_preliminary(mesh_args[0])
        sync((pi.t, pi.prim_index, pi.prim_uv))
        mesh.append(time.perf_counter() - start)
        del base
    surf.set_iso(iso_pair[0])
    dr.sync_thread()
    o, m, st = (statistics.median(v) for v in (ours, mesh, steady))
    return {"ours_s": o, "mesh_s": m, "steady_s": st, "ratio": o / m, "vs_steady": o / st, "isos": list(iso_pair),
            "changes": rounds}


def _render_times(res: int, spp: int, n: int, rounds: int) -> dict:
    """``iso_path`` on the blob scene vs ``path`` on the same scene with the marching-cubes mesh."""
    import drjit as dr
    import mitsuba as mi

    from .. import data
    from ..examples import demo

    vol = data.blobs("cube", n)
    scene_dict = demo.paper_scene("cube", iso=BLOB_ISO, res=res, spp=spp, volume=vol.values)
    ours = mi.load_dict(scene_dict)
    bench_vol = _volumes.BenchVolume("render", vol.values, vol.spacing, vol.offset, BLOB_ISO, "")
    mesh = _baselines.mesh(bench_vol)
    with tempfile.TemporaryDirectory() as tmp:
        ply = os.path.join(tmp, "marching_cubes.ply")
        mesh.scene.shapes()[0].write_ply(ply)
        mesh_dict = dict(scene_dict)
        mesh_dict["integrator"] = {"type": "path", "max_depth": demo.MAX_DEPTH}
        mesh_dict["blobs"] = {"type": "ply", "filename": ply, "bsdf": scene_dict["blobs"]["bsdf"]}
        theirs = mi.load_dict(mesh_dict)
    out: dict = {"res": res, "spp": spp, "n": n, "triangles": mesh.info["triangles"]}
    for label, scene in (("iso_path", ours), ("path_mesh", theirs)):
        start = time.perf_counter()
        dr.eval(mi.render(scene, seed=0))
        dr.sync_thread()
        out[f"{label}_first_s"] = time.perf_counter() - start
    times: dict = {"iso_path": [], "path_mesh": []}
    images: dict = {}
    for k in range(rounds):
        for label, scene in (("iso_path", ours), ("path_mesh", theirs)):
            start = time.perf_counter()
            images[label] = mi.render(scene, seed=k + 1)
            dr.eval(images[label])
            dr.sync_thread()
            times[label].append(time.perf_counter() - start)
    out["iso_path_s"] = statistics.median(times["iso_path"])
    out["path_mesh_s"] = statistics.median(times["path_mesh"])
    out["ratio"] = out["iso_path_s"] / out["path_mesh_s"]
    # The two renders must show the same picture for the ratio to compare like with like.
    mean = {label: float(np.mean(np.array(img))) for label, img in images.items()}
    out["mean_radiance"] = mean
    out["mean_radiance_difference"] = abs(mean["iso_path"] - mean["path_mesh"]) / max(mean["path_mesh"], 1e-12)
    return out


_COMPILE_SCRIPT = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    import mitsuba_trilinear as mt
    from mitsuba_trilinear.bench.perf import blob_volume
    from mitsuba_trilinear.bench import rays
    from mitsuba_trilinear.bench.common import sync
    from mitsuba_trilinear.bench.run import MethodRunner, Config
    vol = blob_volume(int(sys.argv[1]))
    o, d, lo, hi = rays.camera(vol, 256 * 256, np.random.default_rng(0))
    runner = MethodRunner(Config("interval", {}, "method"), vol, frozen=True)
    args = runner.prepare(vol, o, d, lo, hi)
    times = []
    for _ in range(4):
        start = time.perf_counter()
        sync(runner.trace(args)[1])
        times.append(time.perf_counter() - start)
    print(json.dumps({"first_s": times[0], "replay_s": sorted(times[1:])[1]}))
""")


def compile_time(n: int = 64) -> dict:
    """First call (trace + record + LLVM compile, empty kernel cache) vs replay, in a fresh process."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, DRJIT_CACHE_DIR=cache)
        proc = subprocess.run([sys.executable, "-c", _COMPILE_SCRIPT, str(n)], env=env, capture_output=True,
                              text=True, timeout=600, check=False)
        if proc.returncode != 0:
            raise BenchError(f"compile-time probe failed: {proc.stderr.strip().splitlines()[-1:]}")
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        result["cache_files"] = len(os.listdir(cache))
    result["n"] = n
    return result


def run_perf(out=None, quick: bool = False, sizes=None, rounds: int | None = None, ct: bool = True,
             render: bool = True, seed: int = 0, progress: bool = True, stream=None) -> dict:
    """Run the speed benchmark; write ``perf.json`` / ``perf.md`` into ``out`` (if given)."""
    import mitsuba_trilinear  # noqa: F401  (selects the variant, registers plugins)

    notes: list[str] = []
    sizes = tuple(sizes) if sizes is not None else (QUICK_SIZES if quick else SIZES)
    try:
        sizes = tuple(as_int(n, "sizes", minimum=3) for n in sizes)
        rounds = as_int(rounds, "rounds", minimum=1) if rounds is not None else ROUNDS[bool(quick)]
    except ValueError as exc:
        raise BenchError(str(exc)) from None
    side = CAMERA_SIDE[bool(quick)]
    vols = perf_volumes(sizes, ct, notes)
    renders = RENDER[bool(quick)] if render else ()
    bar = progress_display(len(vols) * 4 + len(renders) + 1, progress, stream)
    started = time.perf_counter()
    records = []
    for vol, new_iso in vols:
        rng = np.random.default_rng(seed + vol.values.size % 1000)
        built, rss = {}, {}
        for name in ("ours", "sdfgrid", "mesh"):
            built[name], rss[name] = _build(name, vol, new_iso)
        bar.step(f"{vol.name}: built")
        o, d, lo, hi = _rays.camera(vol, side * side, rng)
        surf = built["ours"].surf
        first = surf.intersect(o, d)
        sec = secondary_rays(vol, o, d, first.t, first.normal, o.shape[0], rng)
        rates, hit_fraction, agreement = {}, {}, {}
        for family, ray_set in (("primary", (o, d, lo, hi)), ("secondary", sec)):
            args = {name: r.prepare(vol, *ray_set) for name, r in built.items()}
            medians = _round_robin(built, args, rounds)
            rates[family] = {name: ray_set[0].shape[0] / s / 1e6 for name, s in medians.items()}
            hit_t = _hit_t(built, args)
            hit_fraction[family] = {name: float(np.isfinite(v).mean()) for name, v in hit_t.items()}
            agreement[family] = _agreement(hit_t)
            bar.step(f"{vol.name}: {family} rays")
            if family == "primary":
                primary_args = args
                public = _public_cost(built["ours"], args["ours"], ray_set, rounds)
        iso_change = _iso_change(vol, surf, primary_args["ours"], primary_args["mesh"], (vol.iso, new_iso),
                                 max(3, rounds // 2))
        bar.step(f"{vol.name}: iso change")
        cells = int(np.prod(np.array(vol.values.shape) - 1))
        records.append({
            "volume": vol.name, "shape": list(vol.values.shape), "cells": cells, "iso": vol.iso,
            "rays": int(o.shape[0]),
            "mrays_per_s": rates,
            "ratios": {fam: {"vs_mesh": r["ours"] / r["mesh"], "vs_sdfgrid": r["ours"] / r["sdfgrid"]}
                       for fam, r in rates.items()},
            "primary_hit_fraction": float(np.isfinite(first.t).mean()),
            "hit_fraction": hit_fraction,
            "hit_agreement": agreement,
            "setup_s": {name: r.setup_s for name, r in built.items()},
            "memory_bytes": {name: int(r.memory_bytes) for name, r in built.items()},
            "bits_per_cell": 8.0 * built["ours"].memory_bytes / cells,
            "rss_growth_bytes": rss,
            "occupied_bricks": surf.occupied_bricks,
            "bricks": int(np.prod(surf.grid.brick_res)),
            "triangles": built["mesh"].info.get("triangles"),
            "iso_change": iso_change,
            "public_intersect": public,
        })
        del built, surf
    rend = []
    for res, spp, n in renders:
        rend.append(_render_times(res, spp, n, RENDER_ROUNDS[bool(quick)]))
        bar.step(f"render {res}^2 x {spp} spp, blobs {n}^3")
    comp = compile_time()
    bar.step("compile time")
    bar.close()
    results = {
        "machine": machine_info(),
        "settings": {"quick": quick, "sizes": list(sizes), "rounds": rounds, "camera_side": side, "seed": seed,
                     "elapsed_s": time.perf_counter() - started},
        "records": records,
        "scaling": scaling(records),
        "render": rend or None,
        "compile": comp,
        "notes": notes,
    }
    if out is not None:
        write_perf(Path(out), results)
    return results


def scaling(records: list) -> dict:
    """Exponent ``a`` of time per ray ~ N^a over the blob sizes, per method and ray family."""
    blobs = [r for r in records if r["volume"].startswith("blobs_")]
    if len(blobs) < 2:
        return {}
    n = np.log([r["shape"][0] for r in blobs])
    out = {}
    for fam in ("primary", "secondary"):
        for name in ("ours", "sdfgrid", "mesh"):
            cost = np.log([1.0 / r["mrays_per_s"][fam][name] for r in blobs])
            out[f"{name}_{fam}"] = float(np.polyfit(n, cost, 1)[0])
    setup = np.log([max(r["setup_s"]["ours"], 1e-6) for r in blobs])
    out["ours_setup"] = float(np.polyfit(n, setup, 1)[0])
    return out


def write_perf(out: Path, results: dict) -> list[Path]:
    return write_results(out, {"perf.json": json_bytes(results), "perf.md": perf_markdown(results).encode()})


def _mb(v) -> str:
    return f"{v / 2**20:.1f} MiB"


def perf_markdown(results: dict) -> str:
    m = results["machine"]
    lines = [
        "# Speed: ours vs Mitsuba's sdfgrid vs a marching-cubes mesh (Embree)", "",
        f"Machine: {machine_label(m)}, {m.get('drjit_threads', m['usable_cores'])} threads, variant `{m['variant']}`, "
        f"Mitsuba {m['versions']['mitsuba']}, Dr.Jit {m['versions']['drjit']}; {m['date']}. "
        f"Medians of {results['settings']['rounds']} round-robin rounds; "
        f"{results['settings']['camera_side']}^2 rays per set.", "",
        "## Rays per second (M) and ratios", "",
        "| volume | rays | ours | sdfgrid | mesh | ours / mesh | ours / sdfgrid |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results["records"]:
        for fam in ("primary", "secondary"):
            rate, ratio = r["mrays_per_s"][fam], r["ratios"][fam]
            lines.append(f"| {r['volume']} | {fam} | {rate['ours']:.2f} | {rate['sdfgrid']:.2f} | {rate['mesh']:.2f} "
                         f"| {ratio['vs_mesh']:.2f} | {ratio['vs_sdfgrid']:.2f} |")
    lines += ["", "## The public numpy `intersect` (hits with normals) vs the kernel it wraps, primary rays", "",
              "| volume | kernel | `Isosurface.intersect` | ratio |", "|---|---|---|---|"]
    for r in results["records"]:
        c = r.get("public_intersect")
        if c:
            lines.append(f"| {r['volume']} | {c['kernel_s'] * 1e3:.1f} ms | {c['public_s'] * 1e3:.1f} ms | {c['ratio']:.2f} |")
    lines += ["", "## A new iso value to the first finished hits", "",
              "Ours declares the values swept (`iso_range`), so their bricks are stored at set-up; "
              "the steady call is a replay at one iso value.", "",
              "| volume | iso | ours: set_iso + hits | our steady call | ours / steady | mesh: marching cubes + BVH + hits "
              "| ours / mesh |", "|---|---|---|---|---|---|---|"]
    for r in results["records"]:
        c = r["iso_change"]
        lines.append(f"| {r['volume']} | {c['isos'][0]:g} -> {c['isos'][1]:g} ({c['changes']} values) "
                     f"| {c['ours_s'] * 1e3:.1f} ms | {c['steady_s'] * 1e3:.1f} ms | {c['vs_steady']:.2f} "
                     f"| {c['mesh_s'] * 1e3:.0f} ms | {c['ratio']:.3f} |")
    lines += ["", "## Set-up and memory", "",
              "| volume | cells | ours set-up | ours extra memory | bits / cell | occupied bricks | sdfgrid set-up "
              "| sdfgrid RSS growth | mesh set-up | triangles | mesh buffers |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["records"]:
        s, mem = r["setup_s"], r["memory_bytes"]
        lines.append(f"| {r['volume']} | {r['cells']} | {s['ours']:.3f} s | {_mb(mem['ours'])} | {r['bits_per_cell']:.2f} "
                     f"| {r['occupied_bricks']} / {r['bricks']} | {s['sdfgrid']:.2f} s | {_mb(r['rss_growth_bytes']['sdfgrid'])} "
                     f"| {s['mesh']:.2f} s | {r['triangles']} | {_mb(mem['mesh'])} |")
    sc = results.get("scaling") or {}
    if sc:
        lines += ["", "Time per ray grows as N^a from the smallest to the largest blob grid: "
                  + ", ".join(f"{k.replace('_', ' ')} a = {v:.2f}" for k, v in sc.items()) + "."]
    rows = results.get("render") or []
    if rows:
        lines += ["", "## Render: `iso_path` on the blob scene vs `path` with the marching-cubes mesh", "",
                  "| blobs | image, spp | iso_path (ours) | path on the mesh | ratio | first frames (with compile) |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {r['n']}^3 ({r['triangles']} triangles) | {r['res']}^2, {r['spp']} | {r['iso_path_s']:.2f} s "
                  f"| {r['path_mesh_s']:.2f} s | {r['ratio']:.2f} "
                  f"| {r['iso_path_first_s']:.2f} s / {r['path_mesh_first_s']:.2f} s |" for r in rows]
    comp = results.get("compile")
    if comp:
        lines += ["", f"JIT: our first call in a fresh process with an empty kernel cache took "
                  f"{comp['first_s'] * 1e3:.0f} ms (trace, record, compile); a replay {comp['replay_s'] * 1e3:.1f} ms "
                  f"({comp['n']}^3 blobs, 256^2 rays)."]
    for note in results.get("notes", []):
        lines.append(f"\nNote: {note}")
    return "\n".join(lines) + "\n"
