"""``mitsuba-trilinear topology``: where the isosurface of a volume file changes topology."""

from __future__ import annotations

import argparse
import json
import math
import time

from ..analysis.summary import describe_betti, stable_suggestions
from ..io.volumes import load as load_volume
from .common import add_volume_options, volume_options


def _range(text: str) -> tuple[float, float]:
    lo, sep, hi = text.partition(":")
    try:
        if not sep:
            raise ValueError
        bounds = (float(lo) if lo.strip() else -math.inf, float(hi) if hi.strip() else math.inf)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO:HI (either may be left out), got {text!r}") from None
    if not bounds[0] < bounds[1] or any(math.isnan(b) for b in bounds):
        raise argparse.ArgumentTypeError(f"expected LO < HI, got {text!r}")
    return bounds


def add_parser(sub) -> None:
    """The ``topology`` subcommand's options."""
    p = sub.add_parser("topology", help="critical values where the isosurface's topology changes, and stable intervals",
                       description="The topology of {f = iso} within the grid box for every iso value: where it "
                                   "changes (components, loops, closed surfaces) and the intervals where it stays.")
    add_volume_options(p)
    p.add_argument("--range", type=_range, metavar="LO:HI", help="only changes and intervals within [LO, HI]")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the changes and stable intervals of ``args.file``."""
    from ..topo import topology

    lo, hi = args.range or (-math.inf, math.inf)
    volume = load_volume(args.file, **volume_options(args))
    start = time.perf_counter()
    topo = topology(volume)
    seconds = time.perf_counter() - start
    changes = [c for c in topo.changes if lo <= c.value <= hi]
    intervals = topo.intervals(lo, hi)
    kinds: dict[str, int] = {}
    for point in topo.critical_points:
        key = f"{point['location']} {point['kind']}"
        kinds[key] = kinds.get(key, 0) + 1
    report = {
        "source": volume.source, "seconds": seconds, "value_range": list(topo.value_range),
        "critical_points": kinds,
        "changes": [{"value": c.value, "before": list(c.before), "after": list(c.after), "what": c.text}
                    for c in changes],
        "intervals": [{"from": a, "to": b, "betti": list(betti)} for a, b, betti in intervals],
        "suggested_iso": [s for s in stable_suggestions(topo, 3) if lo <= s["iso"] <= hi],
    }
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"file        {volume.source}")
    print(f"values      {topo.value_range[0]:g} .. {topo.value_range[1]:g}; topology in {seconds:.2f} s")
    print("critical    " + ", ".join(f"{n} {k}" for k, n in sorted(kinds.items())))
    print(f"changes     {len(changes)}" + ("" if args.range is None else f" in [{lo:g}, {hi:g}]")
          + " (iso increasing; betti = components, loops, closed surfaces)")
    for c in changes:
        print(f"  {c.value:<12.6g} {_betti(c.before):>10} -> {_betti(c.after):<10} {c.text}")
    print(f"stable      {len(intervals)} intervals")
    for a, b, betti in intervals:
        print(f"  {a:<12.6g} .. {b:<12.6g} {_betti(betti):>10}  {describe_betti(betti) if betti[0] else 'no surface'}")
    if report["suggested_iso"]:
        print("suggested   " + "; ".join(f"iso {s['iso']:g}" for s in report["suggested_iso"]))
    return 0


def _betti(betti) -> str:
    return "(" + ", ".join(map(str, betti)) + ")"
