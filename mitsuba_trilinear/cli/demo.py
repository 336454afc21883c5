"""``mitsuba-trilinear demo``: the paper's blob scenes (built in), their contact sheet, the stent scan."""

from __future__ import annotations

import argparse

from ..data.scans import available
from ..examples import demo
from ..plugins import register
from .common import check_counts, output_folder


def add_parser(sub) -> None:
    """The ``demo`` subcommand's options."""
    parser = sub.add_parser("demo", help="render the paper's blob scenes (built in)")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder")
    parser.add_argument("--spp", type=int, metavar="N", help=f"samples per pixel (default {demo.DEFAULT_SPP})")
    parser.add_argument("--res", type=int, metavar="N", help=f"image width and height (default {demo.DEFAULT_RES})")
    parser.add_argument("--variant", metavar="V", help="Mitsuba variant")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Render the demo into ``args.out``, printing a line per file written."""
    check_counts(args, "spp", "res")
    register(args.variant)
    res = args.res or demo.DEFAULT_RES
    spp = args.spp or demo.DEFAULT_SPP
    out = output_folder(args.out)
    scan = " and the stent CT scan" if available("stent") else ""
    print(f"rendering {len(demo.demo_jobs())} images ({res}x{res}, {spp} spp), their contact sheet{scan} into {out}")
    demo.run_demo(out, res=res, spp=spp, report=lambda line: print(f"wrote {line}", flush=True))
    return 0
