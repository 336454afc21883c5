"""Inverse rendering: recover an isosurface from a few photographs of it.

The target is the paper's cube of blobs at iso 0.25 (thin necks join the
blobs), photographed from a ring of views against a bright sky. Two problems
are solved with ``mi.ad.Adam`` through ``mi.render(scene, params)``:

* ``iso``: the iso value alone, from a wrong start;
* ``data``: every sample of the volume, starting from one smooth blob, with a
  smoothness regulariser (the squared differences of neighbouring samples),
  at the target's iso value.

Each run writes a loss curve, the target / start / result images of every
view, the volume error per iteration and a JSON log into its folder. The
command is ``mitsuba-trilinear inverse --out DIR`` (``--quick``: a reduced run).
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import drjit as dr
import mitsuba as mi
import numpy as np

from ..checks import as_int
from ..data import blobs
from ..io.atomic import atomic_write_bytes
from ..io.images import png_bytes, tonemap
from ..scene.dicts import load_dict
from .contact_sheet import contact_sheet
from .demo import look_at

TARGET_ISO = 0.25
#: Where the ``iso`` problem starts (the blobs are separate there: the optimiser must grow necks).
START_ISO = 0.4
GRID = 24
INTEGRATOR = "iso_prb_projective"


@dataclass
class Settings:
    """Sizes of a run (``quick()``: the reduced run of the tests)."""

    res: int = 40
    spp: int = 8
    views: int = 6
    iterations: dict = field(default_factory=lambda: {"iso": 40, "data": 60})
    integrator: str = INTEGRATOR

    @staticmethod
    def quick(integrator: str = INTEGRATOR) -> "Settings":
        return Settings(res=24, spp=4, views=2, iterations={"iso": 10, "data": 5}, integrator=integrator)


def target_volume(n: int = GRID) -> np.ndarray:
    """The target's samples ``[z, y, x]``: the cube of blobs on ``[-1, 1]^3``."""
    return blobs("cube", n=n).values.astype(np.float32)


def start_volume(n: int = GRID) -> np.ndarray:
    """The ``data`` problem's start: one smooth blob of the target's value range."""
    axis = np.linspace(-1.0, 1.0, n)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.exp(-1.5 * (x**2 + y**2 + z**2)).astype(np.float32)


def view_origins(views: int) -> list[np.ndarray]:
    """Camera positions: a ring around the volume, 25 degrees above its equator, radius 4."""
    views = as_int(views, "views", minimum=1)
    out = []
    for k in range(views):
        a = 2 * np.pi * (k + 0.5) / views
        out.append(4.0 * np.array([np.cos(a) * np.cos(0.44), np.sin(0.44), np.sin(a) * np.cos(0.44)]))
    return out


def scene_dict(values: np.ndarray, iso: float, s: Settings) -> dict:
    """The isosurface of ``values`` (on ``[-1, 1]^3``) under a sky and a sun, one sensor per view."""
    d = {
        "type": "scene",
        "integrator": {"type": s.integrator, "max_depth": 2},
        "blobs": {
            "type": "trilinear",
            "data": mi.TensorXf(np.ascontiguousarray(values, dtype=np.float32)),
            "iso": float(iso),
            "to_world": mi.ScalarTransform4f().translate([-1.0, -1.0, -1.0]).scale(2.0),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.75, 0.45, 0.2]}},
        },
        "sun": {"type": "directional", "direction": [-0.4, -1.0, -0.3], "irradiance": {"type": "rgb", "value": 2.0}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.6}},
    }
    for k, origin in enumerate(view_origins(s.views)):
        d[f"view{k}"] = {
            "type": "perspective", "fov": 36, "to_world": look_at(origin, (0.0, 0.0, 0.0)),
            "film": {"type": "hdrfilm", "width": s.res, "height": s.res, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": s.spp},
        }
    return d


def render_views(scene: mi.Scene, spp: int, seed: int = 0, params=None) -> list:
    return [mi.render(scene, params, sensor=k, spp=spp, seed=seed + k) for k in range(len(scene.sensors()))]


def smoothness(data: mi.TensorXf) -> mi.Float:
    """Mean squared difference of neighbouring samples along each axis."""
    total = mi.Float(0.0)
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        diff = data[tuple(hi)] - data[tuple(lo)]
        total += dr.mean(dr.square(diff), axis=None).array
    return total


@dataclass
class Run:
    """What one optimisation did: loss and volume error per iteration, the images."""

    problem: str
    loss: list = field(default_factory=list)
    error: list = field(default_factory=list)
    images: dict = field(default_factory=dict)
    seconds_per_iteration: float = 0.0
    final: dict = field(default_factory=dict)


def volume_error(values: np.ndarray, iso: float, target: np.ndarray) -> dict:
    """How far the volume is from the target: the iso value's error, the fraction of samples
    on the wrong side of the surface (inside one, outside the other), and the RMS sample
    error (which images cannot constrain far from the surface)."""
    return {"iso_error": abs(iso - TARGET_ISO),
            "wrong_side": float(np.mean((values > iso) != (target > TARGET_ISO))),
            "rms": float(np.sqrt(np.mean((values - target) ** 2)))}


def optimise(problem: str, s: Settings, report: Callable[[str], None] = print) -> Run:
    """Run problem ``iso`` or ``data`` (see the module docstring)."""
    target = target_volume()
    references = [np.array(img) for img in render_views(load_dict(scene_dict(target, TARGET_ISO, s)), 4 * s.spp, 10_000)]
    start, iso = (target, START_ISO) if problem == "iso" else (start_volume(), TARGET_ISO)
    scene = load_dict(scene_dict(start, iso, s))
    params = mi.traverse(scene)
    key = "blobs.iso" if problem == "iso" else "blobs.data"
    # Adam's steps, halved every ``half_life`` iterations: fast at first, then settling
    # (a constant step keeps circling the optimum by about one step).
    lr, half_life = (0.01, 12) if problem == "iso" else (0.02, 40)
    opt = mi.ad.Adam(lr=lr)
    opt[key] = params[key]
    params.update(opt)
    run = Run(problem, images={"target": references, "start": [np.array(i) for i in render_views(scene, 4 * s.spp, 10_000)]})
    refs = [mi.TensorXf(r) for r in references]
    t0 = time.perf_counter()
    for it in range(s.iterations[problem]):
        loss = mi.Float(0.0)
        for k, img in enumerate(render_views(scene, s.spp, seed=7919 * it, params=params)):
            loss += dr.mean(dr.square(img - refs[k]), axis=None).array / len(refs)
        objective = loss + (2.0 * smoothness(params[key]) if problem == "data" else 0.0)
        dr.backward(objective)
        opt.set_learning_rate(lr * 0.5 ** (it / half_life))
        opt.step()
        if problem == "iso":
            opt[key] = dr.clip(opt[key], 0.05, 0.95)
        params.update(opt)
        iso = float(np.array(params["blobs.iso"])[0])
        run.loss.append(float(loss[0]))
        run.error.append({"iso": iso, **volume_error(np.array(params["blobs.data"]), iso, target)})
        report(f"{problem} {it + 1:3d}: loss {run.loss[-1]:.5f}, " + ", ".join(f"{k} {v:.4f}" for k, v in run.error[-1].items()))
    run.seconds_per_iteration = (time.perf_counter() - t0) / max(1, s.iterations[problem])
    run.images["result"] = [np.array(i) for i in render_views(scene, 4 * s.spp, 10_000)]
    run.final = run.error[-1] if run.error else {}
    return run


def _loss_plot(runs: list[Run]) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(4.0 * len(runs), 3.0), dpi=100)
    FigureCanvasAgg(figure)
    for i, run in enumerate(runs):
        ax = figure.add_subplot(1, len(runs), i + 1)
        ax.semilogy(np.arange(1, len(run.loss) + 1), run.loss, label="image loss")
        measure = "iso_error" if run.problem == "iso" else "wrong_side"
        ax.semilogy(np.arange(1, len(run.error) + 1), [e[measure] for e in run.error],
                    label="|iso - 0.25|" if run.problem == "iso" else "samples on the wrong side")
        ax.set_title(f"recover {run.problem}")
        ax.set_xlabel("iteration")
        ax.legend()
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


def write_run(out: Path, runs: list[Run]) -> list[Path]:
    """The loss curve, one image sheet per problem (rows: target, start, result; a column
    per view) and ``inverse.json``, each written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "loss.png"]
    atomic_write_bytes(written[0], _loss_plot(runs))
    for run in runs:
        rows = [[(tonemap(img), f"{name} {k}") for k, img in enumerate(run.images[name])]
                for name in ("target", "start", "result")]
        path = out / f"{run.problem}_views.png"
        atomic_write_bytes(path, png_bytes(contact_sheet(rows)))
        written.append(path)
    log = {run.problem: {"loss": run.loss, "error": run.error, "final": run.final,
                         "seconds_per_iteration": run.seconds_per_iteration} for run in runs}
    path = out / "inverse.json"
    atomic_write_bytes(path, json.dumps(log, indent=1).encode())
    return written + [path]


def run_inverse(out, settings: Settings | None = None, problems=("iso", "data"),
                report: Callable[[str], None] = print) -> list[Path]:
    """Solve ``problems`` and write their outputs into ``out``; returns the files written."""
    s = settings or Settings()
    runs = [optimise(problem, s, report) for problem in problems]
    return write_run(Path(out), runs)
