"""Large scans: set-up time, memory and hit throughput of synthetic uint16 scans read from raw files.

``mitsuba-trilinear bench --perf --scale --out DIR [--sizes 512,1024]`` writes,
for each size ``n``, a synthetic ``n^3`` uint16 scan (120 spheres of bone-like
values in soft tissue, smooth over a few voxels: the surface meets a few per
cent of the bricks) to a temporary raw file, slab by slab, and measures in a
fresh process per size:

* **set-up**: ``load_volume(path, dims, dtype="uint16")`` (memory-mapped) and
  ``Isosurface(volume, iso)`` until its acceleration data are evaluated, with
  the kernels already in drjit's cache (a small scan of the same type first);
  the median of :data:`PROCESSES` fresh processes (the scan is read from the
  page cache: it was just written);
* **memory**: the growth of the resident set over the set-up, at its peak
  (``VmHWM`` after resetting it) and afterwards, against the file's size; the
  isosurface's own bytes (stored bricks' samples plus acceleration data) per voxel;
* **hits**: rays/s of ``intersect_kernel(..., frozen=True)`` on a 512^2 pinhole
  camera's rays (median of the rounds after two warm-up calls).

A 2048^3 row extrapolates from the largest size (unless 2048^3 or more was
measured): memory and set-up in proportion to the voxels (the surface's share
of the bricks held fixed).
Outputs ``scale.json`` and ``scale.md`` in ``DIR``; the raw files are removed.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..checks import as_int
from .common import BenchError, json_bytes, machine_info, machine_label, write_results

#: Scan sizes (samples per axis), full and ``--quick``.
SIZES = (512, 1024)
QUICK_SIZES = (128, 256)
#: Soft tissue, bone, the iso value between them (uint16 scan units).
TISSUE, BONE, ISO = 1000, 3000, 2000.5
#: Camera rays per side; timed rounds.
CAMERA_SIDE = 512
ROUNDS = 5
#: Fresh processes per scan (set-up and memory: the run of the median set-up).
PROCESSES = 3
#: The scan the largest measured one is scaled to, if smaller (a 16 GiB micro-CT).
EXTRAPOLATED_N = 2048


def spheres(n: int) -> list[tuple[np.ndarray, float]]:
    """The synthetic scan's spheres: ``(centre, radius)`` in voxels, fixed for every ``n``."""
    rng = np.random.default_rng(7)
    return [(rng.uniform(0.15, 0.85, 3) * (n - 1), float(r) * n) for r in rng.uniform(0.04, 0.09, 120)]


def write_scan(path: Path, n: int) -> None:
    """The synthetic ``n^3`` uint16 scan as raw samples (x fastest), written a slab at a time."""
    balls = spheres(n)
    width = 2.0  # voxels over which tissue turns to bone
    axis = np.arange(n, dtype=np.float32)
    with open(path, "wb") as f:
        for z0 in range(0, n, 16):
            z = axis[z0:z0 + 16]
            slab = np.full((z.size, n, n), TISSUE, np.float32)
            for centre, radius in balls:
                lo = np.clip(np.floor(centre - radius - 2 * width), 0, n).astype(int)
                hi = np.clip(np.ceil(centre + radius + 2 * width) + 1, 0, n).astype(int)
                zs = np.arange(max(lo[2], z0), min(hi[2], z0 + z.size))
                if zs.size == 0:
                    continue
                dz = (zs.astype(np.float32) - centre[2])[:, None, None]
                dy = (axis[lo[1]:hi[1]] - centre[1])[None, :, None]
                dx = (axis[lo[0]:hi[0]] - centre[0])[None, None, :]
                inside = np.clip((radius - np.sqrt(dx * dx + dy * dy + dz * dz)) / width + 0.5, 0, 1)
                part = slab[zs - z0, lo[1]:hi[1], lo[0]:hi[0]]
                np.maximum(part, TISSUE + (BONE - TISSUE) * inside, out=part)
                slab[zs - z0, lo[1]:hi[1], lo[0]:hi[0]] = part
            f.write(np.round(slab).astype("<u2").tobytes())


def _vm(field: str) -> int:
    """``VmRSS`` / ``VmHWM`` of this process in bytes (Linux), 0 where unknown."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return 0


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")  # resets VmHWM to the current resident set
        return True
    except OSError:
        return False


def measure(path: str, n: int, rounds: int = ROUNDS) -> dict:
    """The measurements of one scan (run in a fresh process: see :func:`run_scale`)."""
    import gc

    import drjit as dr
    import mitsuba as mi

    import mitsuba_trilinear as mt
    from .rays import camera
    from .run import MethodRunner

    # kernels into drjit's cache first: a small scan of the same type and layout
    small = Path(path).with_suffix(".small.raw")
    write_scan(small, 48)
    warm = mt.Isosurface(mt.load_volume(small, dims=(48,) * 3, dtype="uint16"), ISO)
    o, d, lo, hi = camera(_Box(warm.volume), 64 * 64, np.random.default_rng(0))
    warm.intersect_kernel(*MethodRunner.prepare(warm.volume, o, d, lo, hi), frozen=True)
    del warm
    small.unlink()
    gc.collect()

    rss0 = _vm("VmRSS")
    peak_known = _reset_peak()
    start = time.perf_counter()
    vol = mt.load_volume(path, dims=(n,) * 3, dtype="uint16", spacing=2.0 / (n - 1), offset=(-1, -1, -1))
    surf = mt.Isosurface(vol, ISO)
    dr.eval(surf.grid.values, surf.grid.bricks, surf.grid.bits)
    dr.sync_thread()
    setup = time.perf_counter() - start
    peak = _vm("VmHWM") if peak_known else 0
    gc.collect()
    steady = _vm("VmRSS")

    o, d, lo, hi = camera(_Box(vol), CAMERA_SIDE**2, np.random.default_rng(1))
    args = MethodRunner.prepare(vol, o, d, lo, hi)
    times, hits = [], 0
    for k in range(rounds + 2):
        t0 = time.perf_counter()
        hit = surf.intersect_kernel(*args, frozen=True)
        dr.eval(hit.t)
        dr.sync_thread()
        if k >= 2:
            times.append(time.perf_counter() - t0)
        hits = int(np.isfinite(np.array(hit.t)).sum())
    voxels = n**3
    bricks = int(np.prod(surf.grid.brick_res))
    own = surf.sample_bytes + surf.memory_bytes
    return {
        "n": n, "file_bytes": os.path.getsize(path), "voxels": voxels, "iso": ISO,
        "setup_s": setup, "rss_peak_growth": peak - rss0 if peak else None, "rss_steady_growth": steady - rss0,
        "bricks": bricks, "stored_bricks": surf.stored_bricks, "occupied_bricks": surf.occupied_bricks,
        "sample_bytes": surf.sample_bytes, "accel_bytes": surf.memory_bytes, "bytes_per_voxel": own / voxels,
        "rays": int(o.shape[0]), "hits": hits, "median_s": statistics.median(times),
        "mrays_per_s": o.shape[0] / statistics.median(times) / 1e6,
    }


class _Box:
    """What :func:`.rays.camera` reads of a volume: its world box."""

    def __init__(self, volume) -> None:
        lo = np.asarray(volume.offset, float)
        self.box = (lo, lo + np.asarray(volume.extent, float))


def run_scale(out: Path | None = None, quick: bool = False, sizes=None, rounds: int | None = None) -> dict:
    """Write each scan, measure it in a fresh process, extrapolate to 2048^3 (if smaller); write
    ``scale.json`` and ``scale.md`` into ``out`` (if given)."""
    try:
        sizes = [as_int(n, "sizes", minimum=16) for n in (sizes or (QUICK_SIZES if quick else SIZES))]
        rounds = as_int(rounds, "rounds", minimum=1) if rounds is not None else ROUNDS
    except ValueError as exc:
        raise BenchError(str(exc)) from None
    started = time.perf_counter()
    records = []
    with tempfile.TemporaryDirectory(prefix="mitsuba_trilinear_scale_") as tmp:
        for n in sizes:
            path = Path(tmp) / f"scan_{n}.raw"
            t0 = time.perf_counter()
            write_scan(path, n)
            written = time.perf_counter() - t0
            code = (f"import json, mitsuba as mi; mi.set_variant({_variant()!r}); "
                    f"from mitsuba_trilinear.bench.scale import measure; "
                    f"print('RESULT', json.dumps(measure({str(path)!r}, {n}, {rounds})))")
            runs = []
            for _ in range(PROCESSES):  # set-up and memory once per fresh process
                done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
                lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
                if done.returncode != 0 or not lines:
                    path.unlink()
                    raise BenchError(f"bench --scale: the {n}^3 measurement failed: "
                                     f"{(done.stderr.strip().splitlines() or ['no output'])[-1]}")
                runs.append(json.loads(lines[-1][len("RESULT "):]))
            path.unlink()
            # the run of the median set-up, with every run's set-up and peak alongside
            record = sorted(runs, key=lambda r: r["setup_s"])[len(runs) // 2]
            record["setup_runs_s"] = [r["setup_s"] for r in runs]
            record["peak_runs"] = [r["rss_peak_growth"] for r in runs]
            record["write_s"] = written
            records.append(record)
    largest = records[-1]
    results = {"machine": machine_info(), "records": records,
               "extrapolated": extrapolate(largest, EXTRAPOLATED_N) if largest["n"] < EXTRAPOLATED_N else None,
               "settings": {"sizes": sizes, "rounds": rounds, "elapsed_s": time.perf_counter() - started}}
    if out is not None:
        write_results(out, {"scale.json": json_bytes(results), "scale.md": (scale_markdown(results) + "\n").encode()})
    return results


def _variant() -> str:
    import mitsuba as mi

    return mi.variant() or "llvm_ad_rgb"


def extrapolate(record: dict, n: int) -> dict:
    """``record`` scaled to ``n^3`` voxels: memory and set-up in proportion to the voxels."""
    f = n**3 / record["voxels"]
    keys = ("file_bytes", "voxels", "setup_s", "rss_peak_growth", "rss_steady_growth", "sample_bytes", "accel_bytes")
    scaled = {k: (record[k] * f if record.get(k) is not None else None) for k in keys}
    return {"n": n, **scaled, "bytes_per_voxel": record["bytes_per_voxel"], "from_n": record["n"]}


def _gib(v) -> str:
    return "-" if v is None else f"{v / 2**30:.2f}"


def scale_markdown(results: dict) -> str:
    m = results["machine"]
    lines = [f"Large uint16 scans from raw files ({machine_label(m)}, {m['usable_cores']} cores, {m['variant']}); "
             f"memory in GiB (growth of the resident set); set-up and memory of the run with the median "
             f"set-up of {PROCESSES} fresh processes; throughput on {CAMERA_SIDE}^2 camera rays:", "",
             "| scan | file | set-up s | peak growth | x file | steady growth | stored bricks | bytes/voxel | Mrays/s | rays hitting |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    def ratio(r):
        return "-" if r["rss_peak_growth"] is None else f"{r['rss_peak_growth'] / r['file_bytes']:.2f}"

    for r in results["records"]:
        share = f"{r['stored_bricks']} of {r['bricks']} ({100 * r['stored_bricks'] / r['bricks']:.1f} %)"
        lines.append(f"| {r['n']}^3 | {_gib(r['file_bytes'])} | {r['setup_s']:.2f} | {_gib(r['rss_peak_growth'])} | "
                     f"{ratio(r)} | {_gib(r['rss_steady_growth'])} | {share} | "
                     f"{r['bytes_per_voxel']:.3f} | {r['mrays_per_s']:.2f} | {100 * r['hits'] / r['rays']:.0f} % |")
    e = results["extrapolated"]
    if e is None:
        return "\n".join(lines)
    lines.append(f"| {e['n']}^3 (from {e['from_n']}^3) | {_gib(e['file_bytes'])} | {e['setup_s']:.1f} | "
                 f"{_gib(e['rss_peak_growth'])} | {ratio(e)} | {_gib(e['rss_steady_growth'])} | - | "
                 f"{e['bytes_per_voxel']:.3f} | - | - |")
    return "\n".join(lines)
