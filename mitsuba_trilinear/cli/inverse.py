"""``mitsuba-trilinear inverse``: recover an isosurface's iso value and samples from images."""

from __future__ import annotations

import argparse

from ..examples import inverse
from ..plugins import register
from .common import CliError, UsageError, output_folder


def add_parser(sub) -> None:
    """The ``inverse`` subcommand's options."""
    parser = sub.add_parser("inverse", help="inverse rendering example: recover iso value and samples from views")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder")
    parser.add_argument("--quick", action="store_true", help="a reduced run (seconds; what the tests run)")
    parser.add_argument("--problems", default="iso,data", metavar="P,Q",
                        help="which problems to solve: iso, data (default both)")
    parser.add_argument("--integrator", default=inverse.INTEGRATOR, metavar="NAME",
                        help=f"differentiable integrator (default {inverse.INTEGRATOR}; iso_prb has no silhouette terms)")
    parser.add_argument("--variant", metavar="V", help="Mitsuba variant (an _ad_ one)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the example into ``args.out``, printing the loss and volume error per iteration."""
    problems = tuple(p.strip() for p in args.problems.split(",") if p.strip())
    unknown = sorted(set(problems) - {"iso", "data"})
    if unknown or not problems:
        raise UsageError(f"--problems: expected iso and/or data, got {args.problems!r}")
    if args.integrator not in ("iso_prb", "iso_prb_projective"):
        raise UsageError(f"--integrator: expected iso_prb or iso_prb_projective, got {args.integrator!r}")
    needs_ad = "--variant: inverse rendering needs an AD variant (e.g. llvm_ad_rgb), got {!r}"
    if args.variant is not None and "_ad_" not in args.variant:
        raise UsageError(needs_ad.format(args.variant))
    variant = register(args.variant)
    if "_ad_" not in variant:  # the machine's default
        raise CliError(needs_ad.format(variant))
    settings = inverse.Settings.quick(args.integrator) if args.quick else inverse.Settings(integrator=args.integrator)
    out = output_folder(args.out)
    for path in inverse.run_inverse(out, settings, problems, report=lambda line: print(line, flush=True)):
        print(f"wrote {path}", flush=True)
    return 0
