"""``mitsuba-trilinear bench``: speed against accuracy (default), ``--perf`` (speed only), ``--tet``,
``--gradient`` (cost of a gradient step), ``--soak N`` (random volumes and rays against the reference).

Errors that the command line alone decides (counts, names, options that do not go together) are
:class:`~.common.UsageError` (status 2) and come before anything is read or run; those that need
files, data or the machine are :class:`~.common.CliError` (status 1)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..bench import gradient, perf, rays, scale, soak, tet, volumes
from ..bench import run as bench_run
from ..bench.common import BenchError
from ..plugins import register
from .common import CliError, UsageError, check_counts, output_folder, say

#: ``--soak`` without N: this many rays (``--quick``: the second).
SOAK_DEFAULT = (1_000_000, 100_000)


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not sizes or any(n < 3 for n in sizes):
        raise argparse.ArgumentTypeError(f"expected grid sizes >= 3, got {text!r}")
    return sizes


def _names(text: str) -> list[str]:
    # commas separate entries, except inside one method's option list ("march:step=2,refine=4")
    names: list[str] = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        if "=" in item and ":" not in item and names and ":" in names[-1]:
            names[-1] += "," + item
        else:
            names.append(item)
    if not names:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return names


def add_parser(sub) -> None:
    """The ``bench`` subcommand's options."""
    bench = sub.add_parser("bench", help="speed against accuracy of the methods and baselines")
    bench.add_argument("--out", metavar="DIR", required=True, help="output folder")
    bench.add_argument("--quick", action="store_true", help="a smaller suite (a few minutes)")
    bench.add_argument("--perf", action="store_true",
                       help="speed only: ours vs sdfgrid vs a marching-cubes mesh, iso changes, a render (perf.json, perf.md)")
    bench.add_argument("--scale", action="store_true",
                       help="--perf: large synthetic uint16 scans (512^3, 1024^3; --quick 128^3, 256^3) from raw "
                            "files: set-up, peak and steady memory, bytes per voxel, hits (scale.json, scale.md)")
    bench.add_argument("--tet", action="store_true",
                       help="tetrahedral meshes: our walk vs a marching-tetrahedra mesh through Embree (tet.json, tet.md)")
    bench.add_argument("--soak", nargs="?", const="default", type=int, metavar="N",
                       help=f"random volumes of every family and random rays, N rays (default {SOAK_DEFAULT[0]}, "
                            f"--quick {SOAK_DEFAULT[1]}) against the float64 reference; status 1 if a "
                            "well-conditioned ray fails (soak.json, soak.md)")
    bench.add_argument("--gradient", action="store_true",
                       help="a gradient step (render + backward) vs a primal render: time and memory (gradient.json, gradient.md)")
    bench.add_argument("--integrator", metavar="NAME",
                       help=f"--gradient: differentiable integrator ({', '.join(gradient.INTEGRATORS)}; default iso_prb)")
    bench.add_argument("--sizes", type=_sizes, metavar="N,M",
                       help="--perf, --gradient: blob grid sizes (default 64,128,256,512; --gradient 64,256)")
    bench.add_argument("--no-render", action="store_true", help="--perf: leave out the render comparison")
    bench.add_argument("--no-ct", action="store_true", help="--perf: leave out the CT volume")
    bench.add_argument("--volumes", type=_names, metavar="A,B", help="volumes to run (default: the suite)")
    bench.add_argument("--methods", type=_names, metavar="M,M:opt=v",
                       help="methods (each with its parameter sweep) or method:option=value configurations")
    bench.add_argument("--baselines", type=_names, metavar="B,C", help="baselines (sdfgrid, mesh, mesh_lorensen; 'none')")
    bench.add_argument("--families", type=_names, metavar="F,G", help="ray families (default: all)")
    bench.add_argument("--rays", type=int, metavar="N", help="rays per family (camera: --camera-rays)")
    bench.add_argument("--camera-rays", type=int, metavar="N", help="camera rays per volume")
    bench.add_argument("--rounds", type=int, metavar="N", help="timed rounds per method")
    bench.add_argument("--seed", type=int, default=0, help="ray seed (default 0; --soak: volumes too)")
    bench.add_argument("--variant", metavar="V", help="Mitsuba variant")
    bench.set_defaults(run=run)


def _refuse(args: argparse.Namespace, flags: tuple[str, ...], why: str) -> None:
    for flag in flags:
        if getattr(args, flag) not in (None, False):
            raise UsageError(f"--{flag.replace('_', '-')}: {why}")


def _check_usage(args: argparse.Namespace) -> None:
    """Everything the command line alone decides: counts, option combinations, names."""
    check_counts(args, "rays", "camera_rays", "rounds")
    check_counts(args, "seed", minimum=0)
    if args.soak not in (None, "default"):
        check_counts(args, "soak")
    if sum(flag not in (None, False) for flag in (args.perf, args.tet, args.gradient, args.soak)) > 1:
        raise UsageError("--perf, --tet, --gradient and --soak: choose one")
    if args.soak is not None:
        _refuse(args, ("volumes", "methods", "baselines", "families", "rays", "camera_rays", "rounds", "sizes",
                       "no_render", "no_ct", "scale", "integrator"), "not used with --soak")
        if args.quick and args.soak != "default":
            raise UsageError("--quick: not used with --soak N (it picks a smaller default N)")
        return
    if args.gradient:
        _refuse(args, ("volumes", "methods", "baselines", "families", "rays", "camera_rays", "no_render", "no_ct",
                       "scale"), "not used with --gradient")
        if args.integrator is not None and args.integrator not in gradient.INTEGRATORS:
            raise UsageError(f"--integrator: expected one of {', '.join(gradient.INTEGRATORS)}, "
                             f"got {args.integrator!r}")
        return
    _refuse(args, ("integrator",), "only with --gradient")
    if args.perf:
        _refuse(args, ("volumes", "methods", "baselines", "families", "rays", "camera_rays"), "not used with --perf")
        if args.scale:
            _refuse(args, ("no_render", "no_ct"), "not used with --scale")
            check_counts(args, "sizes", minimum=16)  # scans of 16^3 at least
        return
    if args.tet:
        _refuse(args, ("volumes", "methods", "baselines", "families", "rays", "camera_rays", "sizes", "scale"),
                "not used with --tet")
        return
    _refuse(args, ("sizes", "no_render", "no_ct", "scale"), "only with --perf (--sizes also with --gradient)")
    for option, what, names, known in (("volumes", "volume", args.volumes, volumes.NAMES),
                                       ("families", "ray family", args.families, rays.FAMILIES)):
        for name in names or ():
            if name not in known:
                raise UsageError(f"--{option}: unknown {what} {name!r}; known: {', '.join(known)}")


def _baselines(args: argparse.Namespace) -> list[str] | None:
    if args.baselines is not None and [b.lower() for b in args.baselines] == ["none"]:
        return []
    return args.baselines


def run(args: argparse.Namespace) -> int:
    """Run the benchmark that the flags choose; write its outputs into ``args.out``."""
    _check_usage(args)
    register(args.variant)
    accuracy = args.soak is None and not (args.gradient or args.perf or args.tet)
    if accuracy:
        try:
            # the package checks method specs, their options and baselines: all on the command line
            bench_run.configs(args.methods, _baselines(args), args.quick)
        except BenchError as exc:
            raise UsageError(str(exc)) from None
    out = output_folder(args.out)
    if args.soak is not None:
        return _soak(args, out)
    if args.gradient:
        return _gradient(args, out)
    if args.perf:
        return _perf(args, out)
    if args.tet:
        return _tet(args, out)
    try:
        results = bench_run.run(
            out, quick=args.quick, volumes_=args.volumes, methods=args.methods, families=args.families,
            baselines=_baselines(args), n_rays=args.rays, n_camera=args.camera_rays, rounds=args.rounds,
            seed=args.seed,
        )
    except BenchError as exc:
        raise CliError(str(exc)) from None
    for note in results["notes"]:
        say("note", note)
    elapsed = results["settings"]["elapsed_s"]
    print(f"wrote results.json, results.md, accuracy_vs_speed.png and failures.png into {out} "
          f"({len(results['results'])} records, {elapsed:.0f} s)")
    return 0


def _soak(args: argparse.Namespace, out: Path) -> int:
    n = SOAK_DEFAULT[1 if args.quick else 0] if args.soak == "default" else args.soak
    try:
        results = soak.run_soak(n, seed=args.seed, out=out)
    except BenchError as exc:
        raise CliError(str(exc)) from None
    for note in results["notes"]:
        say("note", note)
    print(soak.markdown(results))
    total = results["total"]
    print(f"wrote soak.json and soak.md into {out} ({total['rays']} rays, {total['well_fraction']:.1%} "
          f"well-conditioned, {results['settings']['elapsed_s']:.0f} s)")
    if total["failures"]:
        raise CliError(f"soak: {total['failures']} well-conditioned rays failed (fn {total['fn']}, fp {total['fp']}, "
                       f"wrong {total['wrong']}, over tolerance {total['over_tol']}, outside {total['outside']}); "
                       f"the cases are in {out / 'soak.json'} and {out / 'soak_failures.npz'}")
    return 0


def _perf(args: argparse.Namespace, out: Path) -> int:
    if args.scale:
        try:
            results = scale.run_scale(out, quick=args.quick, sizes=args.sizes, rounds=args.rounds)
        except BenchError as exc:
            raise CliError(str(exc)) from None
        print(scale.scale_markdown(results))
        print(f"wrote scale.json and scale.md into {out} ({results['settings']['elapsed_s']:.0f} s)")
        return 0
    try:
        results = perf.run_perf(out, quick=args.quick, sizes=args.sizes, rounds=args.rounds, ct=not args.no_ct,
                                render=not args.no_render, seed=args.seed)
    except BenchError as exc:
        raise CliError(str(exc)) from None
    for note in results["notes"]:
        say("note", note)
    print(perf.perf_markdown(results))
    print(f"wrote perf.json and perf.md into {out} ({results['settings']['elapsed_s']:.0f} s)")
    return 0


def _tet(args: argparse.Namespace, out: Path) -> int:
    results = tet.run_tet(out, quick=args.quick, rounds=args.rounds, seed=args.seed)
    print(tet.tet_markdown(results))
    print(f"wrote tet.json and tet.md into {out} ({results['settings']['elapsed_s']:.0f} s)")
    return 0


def _gradient(args: argparse.Namespace, out: Path) -> int:
    try:
        results = gradient.run_gradient(out, quick=args.quick, sizes=args.sizes, rounds=args.rounds,
                                        integrator=args.integrator or "iso_prb")
    except BenchError as exc:
        raise CliError(str(exc)) from None
    print(gradient.gradient_markdown(results))
    print(f"wrote gradient.json and gradient.md into {out} ({results['settings']['elapsed_s']:.0f} s)")
    return 0
