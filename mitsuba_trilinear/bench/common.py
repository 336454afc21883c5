"""What the three benchmarks share: their error type, device synchronisation for timing,
the machine description every figure carries, progress, and JSON output."""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform

import numpy as np

from .._version import __version__
from ..io.mapped import usable_cores
from ..progress import Progress


class BenchError(ValueError):
    """Bad harness arguments (unknown names, malformed method specs)."""


def sync(values) -> None:
    """Evaluate drjit ``values`` and wait for the kernels (``dr.eval`` returns before LLVM kernels finish)."""
    import drjit as dr

    dr.eval(*values)
    dr.sync_thread()


def machine_info() -> dict:
    """CPU, cores, variant, versions and date: named with every figure."""
    import drjit as dr
    import mitsuba as mi

    cpu = platform.processor() or platform.machine()
    fields: dict = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key, _, value = line.partition(":")
                fields.setdefault(key.strip().lower(), value.strip())  # the first CPU's
    except OSError:
        pass
    cpu = fields.get("model name", cpu)
    flags = set(fields.get("flags", "").split())
    usable = usable_cores()
    versions = {"python": platform.python_version(), "mitsuba": mi.__version__, "drjit": dr.__version__,
                "numpy": np.__version__}
    for name in ("skimage", "matplotlib"):
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = None
    versions["mitsuba_trilinear"] = __version__
    info = {
        "cpu": cpu,
        "vector": vector_width(flags),
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "platform": platform.platform(),
        "variant": mi.variant(),
        "versions": versions,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    info["drjit_threads"] = int(dr.thread_count())
    if mi.variant().startswith("llvm"):
        from .._variant import ISA_ENV, llvm_target

        target = llvm_target()
        info["llvm_target"] = target
        if target["narrowed"]:  # the kernels' width, not the CPU's (Embree keeps the CPU's)
            info["vector"] = (f"{target['isa']} ({target['lanes']} lanes; LLVM narrowed from "
                              f"{info['vector']} by {ISA_ENV}; Embree's own code keeps the CPU's)")
    return info


def vector_width(flags: set) -> str:
    """The widest x86 vector extension in ``flags`` (``/proc/cpuinfo``) and the float32
    lanes LLVM packs with it, e.g. ``"AVX-512 (16 lanes)"``; ``"unknown"`` without flags."""
    from .._variant import widest_extension

    found = widest_extension(flags)
    return f"{found[0]} ({found[1]} lanes)" if found else "unknown"


def machine_label(m: dict) -> str:
    """CPU and vector width of a :func:`machine_info`, as the figures name them."""
    return f"{m['cpu']}, {m.get('vector', 'vector width not recorded')}"


def progress_display(total: int, enabled: bool, stream=None) -> Progress:
    """The benchmarks' progress: a bar on a terminal, else one plain line per step (a log)."""
    return Progress("bench", "steps", total, stream=stream, show=None if enabled else False, lines=True)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o):
    """NaN/inf -> None, recursively (JSON has neither)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def json_bytes(results: dict) -> bytes:
    """``results`` as JSON text (NaN and inf as null, numpy values as numbers), newline-terminated."""
    return (json.dumps(_clean(results), indent=1, default=_json_default, allow_nan=False) + "\n").encode()


def notes_markdown(notes: list) -> list[str]:
    """The markdown lines of a bench's notes: a bulleted "Notes:" block, or nothing."""
    return ["Notes:", ""] + [f"* {n}" for n in notes] + [""] if notes else []


def write_results(out, files: dict) -> list:
    """The bench's outputs into the folder ``out`` (made if absent), as one set
    (:func:`~mitsuba_trilinear.io.atomic.atomic_write_all`): ``files`` maps file names
    to bytes or to ``writer(tmp_path)``."""
    from pathlib import Path

    from ..io.atomic import atomic_write_all

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return atomic_write_all({out / name: content for name, content in files.items()})
