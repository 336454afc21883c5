"""The ``mitsuba-trilinear`` command.

``mitsuba-trilinear render SCENE.xml -o OUT.exr [--spp N] [-D name=value ...] [--iso [NAME=]VALUE ...] [--res W[xH]] [--aovs depth,position,normal,cell] [--allow-empty] [--keep-partial] [--quiet] [--seed S] [--exposure EV] [--variant V]``
    Render a Mitsuba XML scene (with ``trilinear`` / ``tetrahedral`` shapes) to OUT.exr (float32
    RGB(A) and AOV channels, metadata: iso values, method, spp, passes, render
    time, versions) and a PNG preview OUT.png. The samples are rendered in
    equal passes (at least 16 when spp allows, with the ``independent``
    sampler) and averaged; on a terminal a progress bar with ETA is redrawn
    on stderr (``--quiet``: none; when stderr is not a terminal nothing is
    drawn). ``--iso VALUE`` sets every trilinear shape's iso value,
    ``--iso NAME=VALUE`` the shape with that id; ``--res`` sets the first
    sensor's film size and ``--aovs`` wraps the integrator in ``iso_aov``
    (both edit the XML before loading). An iso value that gives an empty
    surface is an error unless ``--allow-empty``.

    Ctrl-C stops the render between passes and exits with status 130,
    writing nothing; with ``--keep-partial`` the passes done so far are
    written (metadata ``spp`` = samples rendered, ``interrupted = true``)
    and the status is still 130, so scripts can tell the image is not the
    one asked for.

``mitsuba-trilinear demo --out DIR [--spp N] [--res N]``
    Render the paper's blob scenes (built in, no data files) into DIR, their
    contact sheet, and the stent CT scan when visvis is installed.

``mitsuba-trilinear bench [--quick] --out DIR [--volumes A,B] [--methods M,M:opt=v] [--families F,G]``
    Speed against accuracy of the intersection methods and the sdfgrid /
    marching-cubes baselines: results.json, results.md,
    accuracy_vs_speed.png and failures.png in DIR (needs the ``bench``
    extra). ``--perf``: speed only, ours vs sdfgrid vs a marching-cubes mesh
    (perf.json, perf.md). ``--tet``: tetrahedral meshes, our walk vs a
    marching-tetrahedra mesh (tet.json, tet.md).

``mitsuba-trilinear info FILE [--json]``
    Size, placement, value statistics and suggested iso values of a volume file.

Every failure prints one line ``mitsuba-trilinear: error: ...`` to stderr and
exits with status 1 (130 when interrupted), leaving no output file;
``--debug`` shows the traceback. Notices (e.g. an integrator replaced by its
isosurface-aware version) are printed as ``mitsuba-trilinear: note: ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import re
import sys
import traceback
import warnings
from pathlib import Path
from typing import Iterator, Sequence

PROG = "mitsuba-trilinear"

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_SOURCE_TAG = re.compile(r"\[[A-Za-z0-9_]+\.(?:cpp|h|py):\d+\] ")


#: Exit status after Ctrl-C (128 + SIGINT, as shells report it).
INTERRUPTED = 130


class CliError(Exception):
    """A failure reported to the user as one line; ``status`` is the exit status."""

    def __init__(self, message: str, status: int = 1) -> None:
        super().__init__(message)
        self.status = status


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


def _iso_override(text: str) -> tuple[str | None, float]:
    name, sep, value = text.rpartition("=")
    name = name.strip()
    if sep and not name:
        raise argparse.ArgumentTypeError(f"expected VALUE or NAME=VALUE, got {text!r}")
    try:
        iso = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected VALUE or NAME=VALUE with a number, got {text!r}") from None
    if not math.isfinite(iso):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return (name if sep else None), iso


def _resolution(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        sizes = [int(part) for part in parts]
    except ValueError:
        sizes = []
    if len(sizes) not in (1, 2) or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected W or WxH with positive integers, got {text!r}")
    return sizes[0], sizes[-1]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Direct ray tracing of trilinear isosurfaces in Mitsuba 3.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    render = sub.add_parser(
        "render", help="render an XML scene to EXR + PNG",
        epilog="The samples are rendered in equal passes and averaged; a progress bar with ETA is drawn when "
               "stderr is a terminal. Ctrl-C: no file and exit status 130; with --keep-partial the passes done "
               "are written (metadata spp = samples rendered, interrupted = true) and the status is still 130.",
    )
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
    render.add_argument("--seed", type=int, default=0, help="sampler seed (default 0; each pass derives its own)")
    render.add_argument("--iso", type=_iso_override, action="append", default=[], metavar="[NAME=]VALUE",
                        help="iso value of every trilinear shape, or of the shape with id NAME; repeatable, applied in order")
    render.add_argument("--res", type=_resolution, metavar="W[xH]", help="film width and height (W alone: square)")
    render.add_argument("--aovs", metavar="A,B",
                        help="extra EXR channels: depth, position, normal, cell (or any iso_aov type, NAME:TYPE)")
    render.add_argument("--allow-empty", action="store_true",
                        help="render even if an iso value leaves a surface empty (a note instead of an error)")
    render.add_argument("--keep-partial", action="store_true",
                        help="on Ctrl-C, write the passes done so far (exit status still 130)")
    render.add_argument("--quiet", action="store_true", help="no progress bar")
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
    bench.add_argument("--tet", action="store_true",
                       help="tetrahedral meshes: our walk vs a marching-tetrahedra mesh through Embree (tet.json, tet.md)")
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
    from ..io.volumes import parse_dims  # the scene XML's parser too

    try:
        return parse_dims(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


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


@contextlib.contextmanager
def _held_warnings(category: type[Warning] | None) -> Iterator[list[str]]:
    """Collect the messages of ``category`` warnings raised inside; pass the others on (to :func:`_notices`)."""
    held: list[str] = []
    if category is None:
        yield held
        return
    caught: list = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield held
    finally:
        for w in caught:
            if issubclass(w.category, category):
                held.append(str(w.message))
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)


def _apply_iso(scene, overrides: Sequence[tuple[str | None, float]]) -> list:
    """Set the ``--iso`` values in order; return the shapes that got one."""
    from ..plugins.base import iso_shapes

    if not overrides:
        return []
    shapes = iso_shapes(scene)
    if not shapes:
        raise CliError("--iso: the scene has no trilinear shapes")
    by_id = {s.shape_id: s for s in shapes}
    changed = []
    for name, value in overrides:
        if name is not None and name not in by_id:
            raise CliError(f"--iso: no trilinear shape {name!r}; the scene's trilinear shapes: {', '.join(by_id)}")
        for shape in shapes if name is None else [by_id[name]]:
            shape.set_iso(value)
            if shape not in changed:
                changed.append(shape)
    return changed


def _load(args, scene_path: Path, params: dict):
    """Load the scene with the command's edits and iso values; refuse empty surfaces unless allowed."""
    import mitsuba as mi

    from .. import volume
    from ..scene import aov_spec, load_file_with
    from ..plugins.base import iso_shapes

    if args.aovs is not None:
        try:
            aov_spec(args.aovs)
        except ValueError as exc:  # "aovs: ..." becomes "--aovs: ..."
            raise CliError(f"--{exc}") from None
    empty = getattr(volume, "EmptySurfaceWarning", None)
    with _held_warnings(empty) as at_load:
        scene = load_file_with(scene_path, params, film_size=args.res, aovs=args.aovs)
    if not isinstance(scene, mi.Scene):
        raise CliError(f"{scene_path}: describes a {type(scene).__name__}, not a <scene>")
    if not scene.sensors():
        raise CliError(f"{scene_path}: the scene has no sensor")
    with _held_warnings(empty) as at_override:
        changed = _apply_iso(scene, args.iso)
        if changed and at_load:
            # the load-time warning may be about a shape whose iso value was
            # just replaced; setting the others' again tells which are empty
            for shape in iso_shapes(scene):
                if shape not in changed:
                    shape.set_iso(shape.iso)
    problems = list(dict.fromkeys(at_override if changed else at_load))
    if problems and not args.allow_empty:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise CliError(f"{problems[0]}{more}; --allow-empty renders it anyway")
    for text in problems:
        warnings.warn(text, empty)  # a note, through _notices
    return scene


def _render(args) -> int:
    scene_path = Path(args.scene)
    out = Path(args.output)
    _check_output(out)
    if not scene_path.is_file():
        raise CliError(f"{scene_path}: no such scene file")
    _select_variant(args.variant)

    from ..scene import ProgressBar, render_image

    params = dict(args.defines)
    scene = _load(args, scene_path, params)
    bar = None if args.quiet or not sys.stderr.isatty() else ProgressBar(sys.stderr)
    try:
        image = render_image(
            scene, spp=args.spp, seed=args.seed, progress=bar, keep_partial=args.keep_partial,
            scene=scene_path, parameters=" ".join(f"{k}={v}" for k, v in params.items()),
        )
    except KeyboardInterrupt:
        message = ("interrupted before the first pass was done; no file written" if args.keep_partial
                   else "interrupted; no file written (--keep-partial writes the passes done)")
        raise CliError(message, INTERRUPTED) from None
    finally:
        if bar is not None:
            bar.close()
    exr, png = image.write(out, exposure=args.exposure)
    meta = image.metadata
    seconds, spp = float(meta["render_time_s"]), meta["spp"]
    if meta.get("interrupted") == "true":
        passes = f"{meta['passes']} pass" + ("" if meta["passes"] == "1" else "es")
        print(f"wrote {exr} and {png} ({seconds:.1f} s, {spp} spp, {passes}, interrupted)")
        raise CliError(f"interrupted after {passes}; {exr} holds their {spp} spp", INTERRUPTED)
    print(f"wrote {exr} and {png} ({seconds:.1f} s, {spp} spp)")
    return 0


def _demo(args) -> int:
    _select_variant(args.variant)
    from ..examples import demo

    res = args.res or demo.DEFAULT_RES
    spp = args.spp or demo.DEFAULT_SPP
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: exists and is not a directory")
    from ..data.scans import available

    scan = " and the stent CT scan" if available("stent") else ""
    print(f"rendering {len(demo.demo_jobs())} images ({res}x{res}, {spp} spp), their contact sheet{scan} into {out}")
    demo.run_demo(out, res=res, spp=spp, report=lambda line: print(f"wrote {line}", flush=True))
    return 0


def _bench(args) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: exists and is not a directory")
    _select_variant(args.variant)
    from ..bench import run as bench_run

    if args.perf and args.tet:
        raise CliError("--perf and --tet: choose one")
    if args.perf:
        return _bench_perf(args, out)
    if args.tet:
        return _bench_tet(args, out)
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
    from ..bench import perf
    from ..bench.run import BenchError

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


def _bench_tet(args, out: Path) -> int:
    from ..bench import tet

    for flag in ("volumes", "methods", "baselines", "families", "rays", "camera_rays", "sizes"):
        if getattr(args, flag) is not None:
            raise CliError(f"--{flag.replace('_', '-')}: not used with --tet")
    results = tet.run_tet(out, quick=args.quick, rounds=args.rounds, seed=args.seed)
    print(tet.tet_markdown(results))
    print(f"wrote tet.json and tet.md into {out} ({results['settings']['elapsed_s']:.0f} s)")
    return 0


def _info(args) -> int:
    import json

    from .info import describe, format_description
    from ..volume import load_volume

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
        return INTERRUPTED
    except SystemExit as exc:  # --help prints and exits 0
        return exc.code if isinstance(exc.code, int) else 0
    except Exception as exc:
        if debug:
            traceback.print_exc()
        _say("error", _one_line(exc))
        return exc.status if isinstance(exc, CliError) else 1


if __name__ == "__main__":
    sys.exit(main())
