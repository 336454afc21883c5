"""The ``mitsuba-trilinear`` command.

``mitsuba-trilinear render SCENE.xml -o OUT.exr [--spp N] [-D name=value ...] [--variant V]``
    Render a Mitsuba XML scene (with ``trilinear`` shapes) to OUT.exr and a
    PNG preview OUT.png.

``mitsuba-trilinear demo --out DIR [--spp N] [--res N]``
    Render the paper's blob scenes (built in, no data files) into DIR.

``mitsuba-trilinear bench [--quick] --out DIR [--volumes A,B] [--methods M,M:opt=v] [--families F,G]``
    Speed against accuracy of the intersection methods and the sdfgrid /
    marching-cubes baselines: results.json, results.md,
    accuracy_vs_speed.png and failures.png in DIR (needs the ``bench``
    extra).

Every failure prints one line ``mitsuba-trilinear: error: ...`` to stderr and
exits with status 1, leaving no output file; ``--debug`` shows the traceback.
Notices (e.g. an integrator replaced by its isosurface-aware version) are
printed as ``mitsuba-trilinear: note: ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
import time
import traceback
import warnings
from pathlib import Path
from typing import Iterator, Sequence

PROG = "mitsuba-trilinear"

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_SOURCE_TAG = re.compile(r"\[[A-Za-z0-9_]+\.(?:cpp|h|py):\d+\] ")


class CliError(Exception):
    """A failure reported to the user as one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print usage and exit 2
        raise CliError(f"{message} (see '{self.prog} --help')")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _define(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or not _NAME.match(name):
        raise argparse.ArgumentTypeError(f"expected name=value, got {text!r}")
    return name, value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Direct ray tracing of trilinear isosurfaces in Mitsuba 3.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    render = sub.add_parser("render", help="render an XML scene to EXR + PNG")
    render.add_argument("scene", metavar="SCENE.xml", help="Mitsuba XML scene file")
    render.add_argument("-o", "--output", metavar="OUT.exr", required=True, help="output EXR (the PNG goes next to it)")
    render.add_argument("--spp", type=_positive_int, metavar="N", help="samples per pixel (default: the scene's sampler)")
    render.add_argument(
        "-D",
        dest="defines",
        action="append",
        type=_define,
        default=[],
        metavar="name=value",
        help="set a scene parameter ($name / <default>), repeatable",
    )
    render.add_argument("--variant", metavar="V", help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb)")
    render.add_argument("--exposure", type=float, default=0.0, metavar="EV", help="PNG preview exposure in stops (default 0)")
    render.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    render.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    demo = sub.add_parser("demo", help="render the paper's blob scenes (built in)")
    demo.add_argument("--out", metavar="DIR", required=True, help="output folder")
    demo.add_argument("--spp", type=_positive_int, metavar="N", help="samples per pixel (default 64)")
    demo.add_argument("--res", type=_positive_int, metavar="N", help="image width and height (default 384)")
    demo.add_argument("--variant", metavar="V", help="Mitsuba variant")
    demo.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    info = sub.add_parser("info", help="what is in a volume file: size, spacing, values, suggested iso values")
    info.add_argument("file", metavar="FILE", help="volume file (.npy, .npz, .raw, .vol, .nii, .nii.gz, .dcm) or DICOM folder")
    info.add_argument("--key", help=".npz: which array")
    info.add_argument("--volume", type=int, metavar="N", help="4-D NIfTI: which volume")
    info.add_argument("--dims", type=_dims, metavar="NX,NY,NZ", help=".raw: samples per axis")
    info.add_argument("--dtype", help=".raw: sample type, e.g. uint16")
    info.add_argument("--byte-order", choices=("little", "big"), help=".raw: byte order (default little)")
    info.add_argument("--header-bytes", type=int, metavar="N", help=".raw: bytes to skip")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    bench = sub.add_parser("bench", help="speed against accuracy of the methods and baselines")
    bench.add_argument("--out", metavar="DIR", required=True, help="output folder")
    bench.add_argument("--quick", action="store_true", help="a smaller suite (a few minutes)")
    bench.add_argument("--perf", action="store_true",
                       help="speed only: ours vs sdfgrid vs a marching-cubes mesh, iso changes, a render (perf.json, perf.md)")
    bench.add_argument("--sizes", type=_sizes, metavar="N,M", help="--perf: blob grid sizes (default 64,128,256,512)")
    bench.add_argument("--no-render", action="store_true", help="--perf: leave out the render comparison")
    bench.add_argument("--no-ct", action="store_true", help="--perf: leave out the CT volume")
    bench.add_argument("--volumes", type=_names, metavar="A,B", help="volumes to run (default: the suite)")
    bench.add_argument("--methods", type=_names, metavar="M,M:opt=v",
                       help="methods (each with its parameter sweep) or method:option=value configurations")
    bench.add_argument("--baselines", type=_names, metavar="B,C", help="baselines (sdfgrid, mesh, mesh_lorensen; 'none')")
    bench.add_argument("--families", type=_names, metavar="F,G", help="ray families (default: all)")
    bench.add_argument("--rays", type=_positive_int, metavar="N", help="rays per family (camera: --camera-rays)")
    bench.add_argument("--camera-rays", type=_positive_int, metavar="N", help="camera rays per volume")
    bench.add_argument("--rounds", type=_positive_int, metavar="N", help="timed rounds per method")
    bench.add_argument("--seed", type=int, default=0, help="ray seed (default 0)")
    bench.add_argument("--variant", metavar="V", help="Mitsuba variant")
    bench.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    return parser


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not sizes or any(n < 3 for n in sizes):
        raise argparse.ArgumentTypeError(f"expected grid sizes >= 3, got {text!r}")
    return sizes


def _dims(text: str) -> tuple[int, int, int]:
    try:
        dims = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three integers NX,NY,NZ, got {text!r}") from None
    if len(dims) != 3:
        raise argparse.ArgumentTypeError(f"expected three integers NX,NY,NZ, got {text!r}")
    return dims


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


def _one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if isinstance(exc, KeyError) and exc.args:
        text = str(exc.args[0])
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    text = " ".join(text.split())
    return _SOURCE_TAG.sub("", text)  # Mitsuba's "[parser.cpp:451] " prefixes


def _say(kind: str, text: str) -> None:
    print(f"{PROG}: {kind}: {' '.join(str(text).split())}", file=sys.stderr)


@contextlib.contextmanager
def _notices() -> Iterator[None]:
    """Print every Python warning raised inside as one ``note`` line."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            seen = set()
            for w in caught:
                if issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning)):
                    continue  # for developers, not for users of the command
                text = str(w.message)
                if text not in seen:
                    seen.add(text)
                    _say("note", text)


def _select_variant(variant: str | None) -> None:
    """Activate ``variant`` before the package chooses one on import."""
    import mitsuba as mi

    if variant is not None:
        if variant not in mi.variants():
            raise CliError(f"unknown Mitsuba variant {variant!r}; available: {', '.join(mi.variants())}")
        import drjit as dr

        backends = {"cuda": dr.JitBackend.CUDA, "llvm": dr.JitBackend.LLVM}
        backend = backends.get(variant.split("_", 1)[0])
        if backend is not None and not dr.has_backend(backend):
            raise CliError(f"Mitsuba variant {variant!r} needs the {backend.name} backend, which is not usable here")
        if mi.variant() != variant:
            mi.set_variant(variant)
    import mitsuba_trilinear

    mitsuba_trilinear.register(variant)


def _check_output(path: Path) -> None:
    if path.suffix.lower() != ".exr":
        raise CliError(f"{path}: the output must be an .exr file")
    if path.is_dir():
        raise CliError(f"{path}: is a directory")


def _render(args) -> int:
    scene_path = Path(args.scene)
    out = Path(args.output)
    _check_output(out)
    if not scene_path.is_file():
        raise CliError(f"{scene_path}: no such scene file")
    _select_variant(args.variant)

    import mitsuba as mi

    from .image import film_channels, write_outputs
    from .scene import load_file, render, render_metadata

    params = dict(args.defines)
    scene = load_file(scene_path, **params)
    if not isinstance(scene, mi.Scene):
        raise CliError(f"{scene_path}: describes a {type(scene).__name__}, not a <scene>")
    if not scene.sensors():
        raise CliError(f"{scene_path}: the scene has no sensor")
    sensor = scene.sensors()[0]
    spp = args.spp or sensor.sampler().sample_count()
    start = time.perf_counter()
    render(scene, spp=args.spp, seed=args.seed)
    seconds = time.perf_counter() - start
    metadata = render_metadata(
        scene,
        spp,
        seconds,
        scene=scene_path,
        parameters=" ".join(f"{k}={v}" for k, v in params.items()),
        seed=args.seed,
    )
    exr, png = write_outputs(out, film_channels(sensor.film()), metadata=metadata, exposure=args.exposure)
    print(f"wrote {exr} and {png} ({seconds:.1f} s, {spp} spp)")
    return 0


def _demo(args) -> int:
    _select_variant(args.variant)
    from . import demo

    res = args.res or demo.DEFAULT_RES
    spp = args.spp or demo.DEFAULT_SPP
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: exists and is not a directory")
    print(f"rendering {len(demo.demo_jobs())} images ({res}x{res}, {spp} spp) into {out}")
    demo.run_demo(out, res=res, spp=spp, report=lambda line: print(f"wrote {line}", flush=True))
    return 0


def _bench(args) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: exists and is not a directory")
    _select_variant(args.variant)
    from .bench import run as bench_run

    if args.perf:
        return _bench_perf(args, out)
    for flag in ("sizes", "no_render", "no_ct"):
        if getattr(args, flag):
            raise CliError(f"--{flag.replace('_', '-')}: only with --perf")
    baselines = args.baselines
    if baselines is not None and [b.lower() for b in baselines] == ["none"]:
        baselines = []
    try:
        results = bench_run.run(
            out, quick=args.quick, volumes_=args.volumes, methods=args.methods, families=args.families,
            baselines=baselines, n_rays=args.rays, n_camera=args.camera_rays, rounds=args.rounds,
            seed=args.seed,
        )
    except bench_run.BenchError as exc:
        raise CliError(str(exc)) from None
    for note in results["notes"]:
        _say("note", note)
    elapsed = results["settings"]["elapsed_s"]
    print(f"wrote results.json, results.md, accuracy_vs_speed.png and failures.png into {out} "
          f"({len(results['results'])} records, {elapsed:.0f} s)")
    return 0


def _bench_perf(args, out: Path) -> int:
    from .bench import perf
    from .bench.run import BenchError

    for flag in ("volumes", "methods", "baselines", "families", "rays", "camera_rays"):
        if getattr(args, flag) is not None:
            raise CliError(f"--{flag.replace('_', '-')}: not used with --perf")
    try:
        results = perf.run_perf(out, quick=args.quick, sizes=args.sizes, rounds=args.rounds, ct=not args.no_ct,
                                render=not args.no_render, seed=args.seed)
    except BenchError as exc:
        raise CliError(str(exc)) from None
    for note in results["notes"]:
        _say("note", note)
    print(perf.perf_markdown(results))
    print(f"wrote perf.json and perf.md into {out} ({results['settings']['elapsed_s']:.0f} s)")
    return 0


def _info(args) -> int:
    import json

    from .info import describe, format_description
    from .volume import load_volume

    options = {name: getattr(args, name) for name in ("key", "volume", "dims", "dtype", "byte_order", "header_bytes")
               if getattr(args, name) is not None}
    info = describe(load_volume(args.file, **options))
    print(json.dumps(info, indent=1) if args.json else format_description(info))
    return 0


_COMMANDS = {"render": _render, "demo": _demo, "bench": _bench, "info": _info}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        debug = debug or args.debug
        if args.command is None:
            raise CliError(f"missing command: render, demo, bench or info (see '{PROG} --help')")
        with _notices():
            return _COMMANDS[args.command](args)
    except KeyboardInterrupt:
        _say("error", "interrupted")
        return 1
    except SystemExit as exc:  # --help prints and exits 0
        return exc.code if isinstance(exc.code, int) else 0
    except Exception as exc:
        if debug:
            traceback.print_exc()
        _say("error", _one_line(exc))
        return 1


if __name__ == "__main__":
    sys.exit(main())
