"""Tetrahedral meshes: our walk against a marching-tetrahedra mesh traced by Embree.

``mitsuba-trilinear bench --tet --out DIR`` writes ``tet.json`` and
``tet.md``. Per mesh (scattered samples of the blob function, tetrahedralised;
the blob grid split six tetrahedra per cube): set-up, the cost of a new iso
value (ours: active set and the BVH of the active region's boundary;
marching tetrahedra: new triangles and their BVH), rays per second on the
same camera rays (medians of round-robin rounds), and the accuracy of both
against the float64 brute-force reference on a subset of the rays.
Marching tetrahedra is exact for the piecewise-linear interpolant, so both
should agree with the reference to float32 precision: the comparison is of
speed, and of the cost of changing the iso value.
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from .. import data
from ..tet.build import cube_grid_tets, from_scattered
from ..tet.marching import marching_tetrahedra
from ..tet.reference import reference_first_hits
from ..tet.isosurface import TetIsosurface, triangle_scene
from .baselines import Baseline
from .common import json_bytes, machine_info, progress_display, write_results


def tet_cases(quick: bool, seed: int = 0) -> list[tuple[str, object, float, str]]:
    """``(name, mesh, iso, description)`` of the benchmark meshes."""
    rng = np.random.default_rng(seed)
    n_points = 6000 if quick else 60000
    points = rng.uniform(-1, 1, (n_points, 3))
    values = data.blob_function("cube", points)
    scattered = from_scattered(points, values)
    n = 16 if quick else 40
    grid = data.blobs("cube", n)
    return [
        ("scattered", scattered, 0.25, f"{n_points} uniform random samples of the cube blobs, Delaunay"),
        ("grid", cube_grid_tets(grid.values, grid.spacing, grid.offset), 0.25,
         f"the {n}^3 blob grid, 6 tetrahedra per cube"),
    ]


def camera_rays(count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Rays from a sphere of radius 3 towards random points of the blob box."""
    u = rng.normal(size=(count, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = 3.0 * u
    return o, rng.uniform(-0.9, 0.9, (count, 3)) - o


def _accuracy(t, ref) -> dict:
    hit, want = np.isfinite(t), np.isfinite(ref)
    both = hit & want
    dt = np.abs(t[both] - ref[both])
    return {"checked": int(t.size), "fn": int((want & ~hit).sum()), "fp": int((hit & ~want).sum()),
            "median_dt": float(np.median(dt)) if dt.size else None, "max_dt": float(dt.max()) if dt.size else None}


def _median_s(fn, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _mt_scene(mesh, iso) -> tuple[mi.Scene, int, float]:
    start = time.perf_counter()
    verts, faces = marching_tetrahedra(mesh, iso)
    scene = triangle_scene(verts, faces)
    dr.eval()
    dr.sync_thread()
    return scene, int(faces.shape[0]), time.perf_counter() - start


def run_tet(out=None, quick: bool = False, rounds: int | None = None, seed: int = 0, progress: bool = True,
            stream=None) -> dict:
    """Run the tetrahedral benchmark; write ``tet.json`` / ``tet.md`` into ``out`` (if given).

    ``progress``: a bar on a terminal, else a line per step, on ``stream`` (default stderr)."""
    rounds = rounds or (3 if quick else 7)
    rng = np.random.default_rng(seed)
    n_rays = 128 * 128 if quick else 512 * 512
    n_check = 500 if quick else 3000
    start_all = time.perf_counter()
    records = []
    cases = tet_cases(quick, seed)
    bar = progress_display(2 * len(cases), progress, stream)
    for name, mesh, iso, description in cases:
        start = time.perf_counter()
        ours = TetIsosurface(mesh, iso)
        dr.eval()
        setup_ours = time.perf_counter() - start
        mt_scene, triangles, setup_mt = _mt_scene(mesh, iso)
        other = iso * 1.6
        set_iso_ours = _median_s(lambda: (ours.set_iso(other), ours.set_iso(iso)), rounds) / 2
        set_iso_mt = _median_s(lambda: _mt_scene(mesh, other), rounds)
        bar.step(f"{name}: built, iso changes timed")

        o, d = camera_rays(n_rays, rng)
        o32, d32 = (o - ours.origin).astype(np.float32), d.astype(np.float32)
        o_mi = mi.Point3f(*(mi.Float(o32[:, a]) for a in range(3)))
        d_mi = mi.Vector3f(*(mi.Float(d32[:, a]) for a in range(3)))
        ray, shift = Baseline.make_rays(o, d, 0.0, np.inf)

        def trace_ours():
            hit = ours.intersect_kernel(o_mi, d_mi, 0.0, dr.inf)
            dr.eval(hit.t)
            dr.sync_thread()
            return hit

        def trace_mt():
            pi = mt_scene.ray_intersect_preliminary(ray)
            dr.eval(pi.t)
            dr.sync_thread()
            return pi

        trace_ours(), trace_mt()  # compile
        times = {"ours": [], "mt": []}
        for _ in range(rounds):
            for key, fn in (("ours", trace_ours), ("mt", trace_mt)):
                t0 = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t0)
        t_ours = np.array(trace_ours().t, dtype=np.float64)
        t_mt = Baseline.hit_t(trace_mt(), shift)
        ref, _ = reference_first_hits(mesh, iso, o[:n_check], d[:n_check])
        med = {k: statistics.median(v) for k, v in times.items()}
        records.append({
            "mesh": name, "description": description, "points": int(mesh.points.shape[0]),
            "tets": int(mesh.tets.shape[0]), "iso": iso, "active_tets": ours.active_tets,
            "mt_triangles": triangles, "rays": n_rays,
            "setup_s": {"ours": setup_ours, "mt": setup_mt},
            "set_iso_s": {"ours": set_iso_ours, "mt": set_iso_mt},
            "mrays_per_s": {"ours": n_rays / med["ours"] / 1e6, "mt": n_rays / med["mt"] / 1e6},
            "accuracy": {"ours": _accuracy(t_ours[:n_check], ref), "mt": _accuracy(t_mt[:n_check], ref)},
            "ours_vs_mt_hits_agree": float(np.mean(np.isfinite(t_ours) == np.isfinite(t_mt))),
        })
        bar.step(f"{name}: rays timed and checked")
    bar.close()
    results = {"settings": {"quick": quick, "rounds": rounds, "seed": seed,
                            "elapsed_s": time.perf_counter() - start_all},
               "machine": machine_info(), "records": records}
    if out is not None:
        write_results(out, {"tet.json": json_bytes(results), "tet.md": tet_markdown(results).encode()})
    return results


def tet_markdown(results: dict) -> str:
    """The tables of ``tet.md``."""
    lines = ["| mesh | tets | active | MT triangles | Mrays/s ours | Mrays/s MT | ours/MT | new iso ours ms "
             "| new iso MT ms | ours fn/fp, max dt | MT fn/fp, max dt |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in results["records"]:
        a_o, a_m = r["accuracy"]["ours"], r["accuracy"]["mt"]

        def acc(a):
            return f"{a['fn']}/{a['fp']}, {a['max_dt']:.2g}" if a["max_dt"] is not None else f"{a['fn']}/{a['fp']}"

        lines.append(
            f"| {r['mesh']} | {r['tets']} | {r['active_tets']} | {r['mt_triangles']} "
            f"| {r['mrays_per_s']['ours']:.2f} | {r['mrays_per_s']['mt']:.2f} "
            f"| {r['mrays_per_s']['ours'] / r['mrays_per_s']['mt']:.2f} "
            f"| {1e3 * r['set_iso_s']['ours']:.1f} | {1e3 * r['set_iso_s']['mt']:.1f} | {acc(a_o)} | {acc(a_m)} |")
    m = results["machine"]
    lines += ["", f"{results['records'][0]['rays']} camera rays per mesh, medians of {results['settings']['rounds']} "
              f"round-robin rounds; accuracy on the first rays against the float64 reference (dt in ray units). "
              f"Machine: {m.get('cpu', '?')}, variant `{m.get('variant', '?')}`."]
    return "\n".join(lines) + "\n"
