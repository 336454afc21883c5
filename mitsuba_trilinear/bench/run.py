"""The benchmark harness: every method (and its parameter sweep) and the external
baselines on every volume and ray family, timed alike and scored against the
float64 reference.

For each volume the methods' :class:`~mitsuba_trilinear.Isosurface` objects
and the baselines' Mitsuba scenes are built once (``setup_s``). For each ray
family the rays are made, the reference is computed once, and each method is
called once untimed (compiling its kernel; its hits are the ones scored),
then ``rounds`` timed rounds go round robin over all methods. A timed call is
the drjit-level call on prepared device arrays (``Isosurface.intersect_kernel``
on grid-space rays, ``scene.ray_intersect_preliminary`` on Mitsuba rays),
then ``dr.eval`` of the hit record (t, cell or primitive, local or uv
coordinates) and ``dr.sync_thread()``; it includes the Python tracing of
the kernel (about 3 ms), which drjit compiles once and then finds in its
cache. (``bench --perf`` times frozen replays instead.) The reported time is
the median of the rounds.

Outputs in ``out``: ``results.json``, ``results.md``,
``accuracy_vs_speed.png``, ``failures.png``.
"""

from __future__ import annotations

import math
import os
import statistics
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..grid.reference import iso32, near_tangent, reference_crossings
from . import baselines as _baselines
from . import metrics, rays, volumes
from .common import (BenchError, json_bytes, machine_info, machine_label, notes_markdown, progress_display, sync,
                     write_results)

#: Parameter swept per method: (option name, full sweep, quick sweep).
SWEEPS = {
    "interval": ("depth", (4, 6, 8, 10, 12, 14, 18, 22), (4, 8, 14, 22)),
    "marmitt": ("iterations", (1, 2, 3, 4, 5, 6), (1, 3, 6)),
    "neubauer": ("iterations", (1, 2, 3, 4, 5, 6), (1, 3, 6)),
    "analytic": (None, (None,), (None,)),
    "march": ("step", (2.0, 1.0, 0.5, 0.25, 0.1), (2.0, 0.5, 0.1)),
}

#: Rays per family: (camera rays, rays of every other family).
FULL_RAYS = (512 * 512, 4096)
QUICK_RAYS = (256 * 256, 768)
#: Timed rounds: (camera, other families).
FULL_ROUNDS = (7, 3)
QUICK_ROUNDS = (3, 1)

RECORD_KEYS = ("method", "params", "family", "volume", "mrays_per_s", "fn", "fp", "wrong", "median_dt",
               "p99_dt", "max_dt", "setup_s", "memory_bytes")





# ---------------------------------------------------------------------------
# configurations
# ---------------------------------------------------------------------------


@dataclass
class Config:
    method: str
    params: dict
    kind: str  # "method" or "baseline"
    is_default: bool = True

    @property
    def label(self) -> str:
        if not self.params:
            return self.method
        return self.method + " " + ",".join(f"{k}={_fmt_param(v)}" for k, v in self.params.items())


def _fmt_param(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def method_defaults() -> dict:
    """Available methods and their default options (from the package)."""
    from ..grid import isosurface

    return {k: dict(v) for k, v in isosurface.METHODS.items()}


def _parse_value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_method_spec(spec: str) -> tuple[str, dict | None]:
    """``"march"`` -> ("march", None) (the sweep); ``"march:step=4,refine=2"`` -> one config."""
    name, sep, rest = spec.strip().partition(":")
    name = name.strip()
    if not sep:
        return name, None
    params = {}
    for item in rest.split(","):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise BenchError(f"method {spec!r}: expected name:option=value[,option=value]")
        params[key.strip()] = _parse_value(value.strip())
    return name, params


def _check_options(name: str, params: dict) -> None:
    """Let the package validate option values before anything runs."""
    import mitsuba_trilinear as mt

    try:
        mt.Isosurface(np.arange(8, dtype=np.float32).reshape(2, 2, 2), 3.5, method=name, **params)
    except (TypeError, ValueError) as exc:
        raise BenchError(f"method {name}: {exc}") from None


def configs(methods: Sequence[str] | None = None, baselines: Sequence[str] | None = None,
            quick: bool = False) -> list[Config]:
    """The configurations to run: method sweeps (or explicit ``name:opt=v`` specs), then baselines."""
    available = method_defaults()
    specs = list(methods) if methods is not None else list(SWEEPS)
    out: list[Config] = []
    for spec in specs:
        name, params = parse_method_spec(spec)
        if name not in available:
            raise BenchError(f"unknown method {name!r}; available: {', '.join(available)}")
        defaults = available[name]
        if params is not None:
            unknown = sorted(set(params) - set(defaults))
            if unknown:
                raise BenchError(f"method {name!r} has no option {', '.join(unknown)}; "
                                 f"options: {', '.join(defaults) or 'none'}")
            _check_options(name, params)
            is_default = all(defaults.get(k) == v for k, v in params.items())
            out.append(Config(name, params, "method", is_default))
            continue
        key, full, fast = SWEEPS.get(name, (None, (None,), (None,)))
        for value in fast if quick else full:
            if key is None:
                out.append(Config(name, {}, "method", True))
            else:
                out.append(Config(name, {key: value}, "method", defaults.get(key) == value))
    for name in (list(baselines) if baselines is not None else list(_baselines.BASELINES)):
        if name not in _baselines.BASELINES:
            raise BenchError(f"unknown baseline {name!r}; known: {', '.join(_baselines.BASELINES)}")
        out.append(Config(name, {}, "baseline", True))
    return out


# ---------------------------------------------------------------------------
# runners: one configuration on one volume
# ---------------------------------------------------------------------------


class MethodRunner:
    """One of our methods on one volume. ``frozen``: time replays of the recorded
    kernel (``bench --perf``) instead of traced calls (the accuracy bench)."""

    def __init__(self, cfg: Config, vol, frozen: bool = False):
        import drjit as dr
        import mitsuba_trilinear as mt

        start = time.perf_counter()
        self.surf = mt.Isosurface(vol.values, vol.iso, spacing=vol.spacing, offset=vol.offset,
                                  method=cfg.method, **cfg.params)
        dr.eval(self.surf.grid.values, self.surf.grid.bricks, self.surf.grid.bits)
        dr.sync_thread()
        self.setup_s = time.perf_counter() - start
        self.memory_bytes = int(self.surf.memory_bytes)
        self.info: dict = {}
        self.vol = vol
        self.frozen = frozen

    @staticmethod
    def prepare(vol, o, d, tmin, tmax):
        """Grid-space device arrays, converted exactly as ``Isosurface.intersect`` does."""
        import mitsuba as mi

        spacing = np.asarray(vol.spacing, dtype=np.float64)
        og = ((o - np.asarray(vol.offset)) / spacing).astype(np.float32)
        dg = (d / spacing).astype(np.float32)
        return (
            mi.Point3f(*(mi.Float(og[:, a]) for a in range(3))),
            mi.Vector3f(*(mi.Float(dg[:, a]) for a in range(3))),
            mi.Float(np.asarray(tmin, dtype=np.float64).astype(np.float32)),
            mi.Float(np.asarray(tmax, dtype=np.float64).astype(np.float32)),
        )

    def trace(self, args, coherent: bool = False):
        hit = self.surf.intersect_kernel(*args, frozen=self.frozen)
        return hit, (hit.t, hit.cell, hit.local)

    @staticmethod
    def hit_t(hit, _shift) -> np.ndarray:
        return np.array(hit.t, dtype=np.float64)


class BaselineRunner:
    def __init__(self, cfg: Config, vol):
        self.base = _baselines.BASELINES[cfg.method](vol)
        self.setup_s = self.base.setup_s
        self.memory_bytes = self.base.memory_bytes
        self.info = dict(self.base.info)

    @staticmethod
    def prepare(vol, o, d, tmin, tmax):
        return _baselines.Baseline.make_rays(o, d, tmin, tmax)

    def trace(self, args, coherent: bool = False):
        return self.base.trace(args[0], coherent=coherent)

    @staticmethod
    def hit_t(pi, shift) -> np.ndarray:
        return _baselines.Baseline.hit_t(pi, shift)


# ---------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------


def _seed(seed: int, *names: str) -> int:
    return (seed * 1_000_003 + zlib.crc32("/".join(names).encode())) % (2**32)


def _timed(runner, args, coherent) -> float:
    start = time.perf_counter()
    _, values = runner.trace(args, coherent)
    sync(values)
    return time.perf_counter() - start


def run(
    out: str | os.PathLike | None = None,
    quick: bool = False,
    volumes_: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
    families: Sequence[str] | None = None,
    baselines: Sequence[str] | None = None,
    n_rays: int | None = None,
    n_camera: int | None = None,
    rounds: int | None = None,
    seed: int = 0,
    progress: bool = True,
    charts: bool = True,
    stream=None,
) -> dict:
    """Run the benchmark; write the outputs into ``out`` (if given) and return the results dict.

    ``volumes_``/``families`` select by name (default: the quick or full
    suite, all families); ``methods`` takes method names (their whole sweep)
    or ``name:option=value,...`` specs (one configuration each);
    ``baselines`` names from :data:`baselines.BASELINES` (``[]`` for none).
    ``n_rays``/``n_camera`` and ``rounds`` override the ray counts and timed
    rounds.
    """
    import mitsuba_trilinear  # noqa: F401  (selects the variant, registers plugins)

    notes: list[str] = []
    fam_names = list(families) if families is not None else list(rays.FAMILIES)
    for name in fam_names:
        if name not in rays.FAMILIES:
            raise BenchError(f"unknown ray family {name!r}; known: {', '.join(rays.FAMILIES)}")
    if volumes_ is not None:
        for name in volumes_:
            if name not in volumes.NAMES:
                raise BenchError(f"unknown volume {name!r}; known: {', '.join(volumes.NAMES)}")
    cfgs = configs(methods, baselines, quick)
    if not cfgs:
        raise BenchError("nothing to run: no method or baseline selected")
    cam_n, other_n = QUICK_RAYS if quick else FULL_RAYS
    cam_rounds, other_rounds = QUICK_ROUNDS if quick else FULL_ROUNDS
    if n_rays is not None:
        other_n = int(n_rays)
    if n_camera is not None:
        cam_n = int(n_camera)
    if rounds is not None:
        cam_rounds = other_rounds = int(rounds)
    for label, v in (("rays", other_n), ("camera rays", cam_n), ("rounds", cam_rounds)):
        if v < 1:
            raise BenchError(f"{label}: expected a positive number, got {v}")

    if charts:
        _require_matplotlib()
    vols = volumes.suite(volumes_, quick=quick, notes=notes)
    if not vols:
        raise BenchError("no volume could be built: " + "; ".join(notes))
    bar = progress_display(len(vols) * len(fam_names), progress, stream)
    started = time.perf_counter()

    records: list[dict] = []
    pooled_parts: dict[tuple, list] = {}
    for vol in vols:
        runners: list[tuple[Config, object]] = []
        for cfg in cfgs:
            try:
                runner = MethodRunner(cfg, vol) if cfg.kind == "method" else BaselineRunner(cfg, vol)
            except _baselines.BaselineUnavailable as exc:
                notes.append(f"{cfg.label} on {vol.name}: {exc}")
                continue
            runners.append((cfg, runner))
        values32 = vol.values
        iso = iso32(vol.iso)
        for fam in fam_names:
            rng = np.random.default_rng(_seed(seed, vol.name, fam))
            n = cam_n if fam == "camera" else other_n
            o, d, tmin, tmax = rays.FAMILIES[fam](vol, n, rng)
            bar.step(f"{vol.name} / {fam} ({o.shape[0]} rays)")
            if o.shape[0] == 0:
                notes.append(f"family {fam} on {vol.name}: no rays could be constructed")
                continue
            ref = reference_crossings(values32, iso, o, d, vol.spacing, vol.offset, tmin, tmax)
            tangency = near_tangent(ref, values32, iso)
            prepared = {
                "method": MethodRunner.prepare(vol, o, d, tmin, tmax),
                "baseline": BaselineRunner.prepare(vol, o, d, tmin, tmax),
            }
            coherent = fam == "camera"
            scored = []
            for cfg, runner in runners:
                args = prepared[cfg.kind]
                res, values = runner.trace(args, coherent)  # warm-up: compiles, and is scored
                sync(values)
                shift = args[1] if cfg.kind == "baseline" else None
                acc = metrics.evaluate(runner.hit_t(res, shift), ref, values32, iso, tangency)
                scored.append(acc)
            times = [[] for _ in runners]
            for _ in range(cam_rounds if coherent else other_rounds):
                for i, (cfg, runner) in enumerate(runners):
                    times[i].append(_timed(runner, prepared[cfg.kind], coherent))
            for (cfg, runner), acc, ts in zip(runners, scored, times):
                median = statistics.median(ts)
                rec = {
                    "method": cfg.method,
                    "params": dict(cfg.params),
                    "family": fam,
                    "volume": vol.name,
                    "mrays_per_s": (o.shape[0] / median / 1e6) if median > 0 else None,
                    **acc.record(),
                    "setup_s": runner.setup_s,
                    "memory_bytes": runner.memory_bytes,
                    "kind": cfg.kind,
                    "label": cfg.label,
                    "is_default": cfg.is_default,
                    "time_s": median,
                    "rounds": len(ts),
                    **runner.info,
                }
                records.append(rec)
                pooled_parts.setdefault((cfg.label, fam), []).append(acc)
                pooled_parts.setdefault((cfg.label, "*"), []).append((fam, acc))
        del runners
    bar.close()
    elapsed = time.perf_counter() - started

    results = {
        "machine": machine_info(),
        "settings": {
            "quick": quick, "camera_rays": cam_n, "rays_per_family": other_n,
            "rounds": {"camera": cam_rounds, "other": other_rounds}, "seed": seed,
            "wrong_cells": metrics.WRONG_CELLS, "elapsed_s": elapsed,
            "volumes": [v.name for v in vols], "families": fam_names,
            "configs": [c.label for c in cfgs],
        },
        "notes": notes,
        "volumes": [v.describe() for v in vols],
        "results": records,
        "summary": _summary(cfgs, records, pooled_parts, fam_names),
    }
    if out is not None:
        write_outputs(Path(out), results, charts=charts)
    return results


def _geomean(values):
    vals = [v for v in values if v is not None and v > 0]
    return float(math.exp(sum(math.log(v) for v in vals) / len(vals))) if vals else None


def _summary(cfgs, records, parts, fam_names) -> list[dict]:
    out = []
    for cfg in cfgs:
        mine = [r for r in records if r["label"] == cfg.label]
        if not mine:
            continue
        cam = [r["mrays_per_s"] for r in mine if r["family"] == "camera"]
        setup = {}
        memory = {}
        for r in mine:
            setup[r["volume"]] = r["setup_s"]
            memory[r["volume"]] = r["memory_bytes"]
        row = {
            "method": cfg.method, "params": dict(cfg.params), "label": cfg.label, "kind": cfg.kind,
            "is_default": cfg.is_default,
            "camera_mrays_per_s": _geomean(cam),
            "setup_s_median": float(np.median(list(setup.values()))),
            "memory_bytes_max": int(max(memory.values())),
            **metrics.pooled([a for _, a in parts.get((cfg.label, "*"), [])]),
            # the chart's x: without the far family, whose |dt| is the float32 resolution of t
            # (~1e-3 cells at 1000 grid sizes) for every method
            "p99_dt_near": metrics.pooled([a for f, a in parts.get((cfg.label, "*"), []) if f != "far"])["p99_dt"],
            "by_family": {f: metrics.pooled(parts[(cfg.label, f)]) for f in fam_names if (cfg.label, f) in parts},
        }
        out.append(row)
    return out


# ---------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------


def _require_matplotlib():
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise BenchError("the charts need matplotlib: pip install \"mitsuba-trilinear[bench]\"") from None


def write_outputs(out: Path, results: dict, charts: bool = True) -> list[Path]:
    files = {"results.json": json_bytes(results), "results.md": markdown(results).encode()}
    if charts:
        from . import charts as _charts

        files["accuracy_vs_speed.png"] = lambda p: _charts.accuracy_vs_speed(results, p)
        files["failures.png"] = lambda p: _charts.failures(results, p)
    return write_results(out, files)


def _f(v, fmt="{:.3g}"):
    if v is None:
        return "-"
    return fmt.format(v)


def _bytes(v):
    if v is None:
        return "-"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if v < 1024 or unit == "GiB":
            return f"{v:.0f} {unit}" if unit == "B" else f"{v:.1f} {unit}"
        v /= 1024


def markdown(results: dict) -> str:
    m = results["machine"]
    s = results["settings"]
    lines = [
        "# Speed against accuracy",
        "",
        f"Machine: {machine_label(m)}, {m['cores']} cores ({m.get('usable_cores')} usable, drjit threads "
        f"{m.get('drjit_threads', '?')}), {m['platform']}; variant `{m['variant']}`; "
        + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v) + f"; {m['date']}.",
        "",
        f"Run: {'quick' if s['quick'] else 'full'}, {s['camera_rays']} camera rays and "
        f"{s['rays_per_family']} rays per other family per volume, median of {s['rounds']['camera']} "
        f"(camera) / {s['rounds']['other']} (other) timed rounds, seed {s['seed']}, {s['elapsed_s']:.0f} s.",
        "",
        "Definitions: against the float64 reference's first crossing, fed the float32 rays. fn = missed, "
        "fp = invented, wrong = |dt| > 0.5 cell; |dt| in cells over rays where both hit. Rays within "
        "float32 noise of tangency are excluded from these figures and counted apart. Throughput: camera "
        "rays, geometric mean over volumes, wall time of the drjit-level call incl. tracing. Setup: "
        "median over volumes; memory: largest volume, bytes beyond one float32 copy of the samples. "
        "Pooled median/p99 |dt| weight every (volume, family) equally; max is over all rays.",
        "",
    ]
    lines += notes_markdown(results["notes"])

    def table(rows, title):
        out = [f"## {title}", "",
               "| method | Mrays/s | checked | excluded | fn | fp | wrong | median dt | p99 dt | p99 dt w/o far "
               "| max dt | setup ms | memory |",
               "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            out.append(
                f"| {r['label']} | {_f(r['camera_mrays_per_s'], '{:.2f}')} | {r['checked']} | {r['excluded']} "
                f"| {r['fn']} | {r['fp']} | {r['wrong']} | {_f(r['median_dt'])} | {_f(r['p99_dt'])} | {_f(r['p99_dt_near'])} "
                f"| {_f(r['max_dt'])} | {_f(r['setup_s_median'] * 1e3, '{:.1f}')} | {_bytes(r['memory_bytes_max'])} |")
        return out + [""]

    summary = results["summary"]
    defaults = [r for r in summary if r["is_default"]]
    lines += table(defaults, "Default parameters and baselines (all volumes and families)")
    lines += table(summary, "Every configuration")

    fams = s["families"]
    lines += ["## Failures (fn/fp/wrong) by ray family, all volumes", "",
              "| method | " + " | ".join(fams) + " |", "|---|" + "---:|" * len(fams)]
    for r in summary:
        cells = []
        for f in fams:
            p = r["by_family"].get(f)
            cells.append("-" if p is None else f"{p['fn']}/{p['fp']}/{p['wrong']}")
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    lines.append("")

    vols = [v["name"] for v in results["volumes"]]
    recs = results["results"]
    lines += ["## Default parameters by volume (all families): fn/fp/wrong, camera Mrays/s", "",
              "| volume | " + " | ".join(r["label"] for r in defaults) + " |",
              "|---|" + "---:|" * len(defaults)]
    for v in vols:
        cells = []
        for r in defaults:
            mine = [x for x in recs if x["label"] == r["label"] and x["volume"] == v]
            if not mine:
                cells.append("-")
                continue
            fn, fp, wr = (sum(x[k] for x in mine) for k in ("fn", "fp", "wrong"))
            cam = [x["mrays_per_s"] for x in mine if x["family"] == "camera"]
            cells.append(f"{fn}/{fp}/{wr}, {_f(cam[0] if cam else None, '{:.2f}')}")
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    lines.append("")

    meshes = [x for x in recs if x["kind"] == "baseline" and "triangles" in x and x["family"] == fams[0]]
    if meshes:
        lines += ["## Marching-cubes meshes", "", "| mesh | volume | triangles | extraction ms | BVH build ms |",
                  "|---|---|---:|---:|---:|"]
        for x in meshes:
            lines.append(f"| {x['label']} | {x['volume']} | {x['triangles']} | {x['extract_s'] * 1e3:.1f} "
                         f"| {x['build_s'] * 1e3:.1f} |")
        lines.append("")
    lines += ["## Volumes", "", "| volume | shape (z, y, x) | iso | samples at iso | description |",
              "|---|---|---:|---:|---|"]
    for v in results["volumes"]:
        lines.append(f"| {v['name']} | {'x'.join(map(str, v['shape_zyx']))} | {v['iso']:g} | {v['samples_at_iso']} "
                     f"| {v['description']} |")
    return "\n".join(lines) + "\n"
