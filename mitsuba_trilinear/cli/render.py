"""``mitsuba-trilinear render``: an XML scene to EXR + PNG, with ``--iso``, ``--res``, ``--aovs``."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path
from typing import Iterator

import mitsuba as mi

from ..io.atomic import ensure_writable
from ..plugins import register
from ..scene import RenderBar, render_image
from ..scene.animation import MAX_SEED
from .common import INTERRUPTED, CliError, UsageError, add_ray_options, check_aovs, check_counts, check_ray_options, \
    ray_address, say
from .scene_options import load_scene, parse_define, parse_iso_override, parse_resolution


def add_parser(sub) -> None:
    """The ``render`` subcommand's options."""
    render = sub.add_parser(
        "render", help="render an XML scene to EXR + PNG",
        epilog="The samples are rendered in equal passes and averaged; a progress bar with ETA is drawn when "
               "stderr is a terminal. Ctrl-C: no file and exit status 130; with --keep-partial the passes done "
               "are written (metadata spp = samples rendered, interrupted = true) and the status is still 130.",
    )
    render.add_argument("scene", metavar="SCENE.xml", help="Mitsuba XML scene file")
    render.add_argument("-o", "--output", metavar="OUT.exr", required=True, help="output EXR (the PNG goes next to it)")
    render.add_argument("--spp", type=int, metavar="N", help="samples per pixel (default: the scene's sampler)")
    render.add_argument(
        "-D",
        dest="defines",
        action="append",
        type=parse_define,
        default=[],
        metavar="name=value",
        help="set a scene parameter ($name / <default>), repeatable",
    )
    render.add_argument("--variant", metavar="V", help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb)")
    render.add_argument("--exposure", type=float, default=0.0, metavar="EV", help="PNG preview exposure in stops (default 0)")
    render.add_argument("--seed", type=int, default=0, help="sampler seed (default 0; each pass derives its own)")
    render.add_argument("--iso", type=parse_iso_override, action="append", default=[], metavar="[NAME=]VALUE",
                        help="iso value of every trilinear shape, or of the shape with id NAME; repeatable, applied in order")
    render.add_argument("--res", type=parse_resolution, metavar="W[xH]", help="film width and height (W alone: square)")
    render.add_argument("--aovs", metavar="A,B",
                        help="extra EXR channels: depth, position, normal, cell (or any iso_aov type, NAME:TYPE)")
    render.add_argument("--allow-empty", action="store_true",
                        help="render even if an iso value leaves a surface empty (a note instead of an error)")
    render.add_argument("--keep-partial", action="store_true",
                        help="on Ctrl-C, write the passes done so far (exit status still 130)")
    render.add_argument("--quiet", action="store_true", help="no progress bar")
    render.add_argument("--tiles", type=int, metavar="N",
                        help="render the film as N horizontal bands, stitched into one image equal to the "
                             "whole render (independent sampler; with --ray, on Ray workers)")
    add_ray_options(render)
    render.set_defaults(run=run)




def _worker_scene(options: dict) -> mi.Scene:
    """A Ray worker's ``setup``: load the scene as the driver did."""
    args = argparse.Namespace(**options)
    return load_scene(args, Path(args.scene_file), dict(args.defines))


@contextlib.contextmanager
def _tiles(args: argparse.Namespace, scene: mi.Scene, scene_path: Path) -> Iterator:
    """The ``render_pass`` of ``--tiles`` (``None`` without), on Ray workers with ``--ray``."""
    if args.tiles is None:
        yield None
        return
    from ..scene.tiles import check_tileable, tile_windows, tiled_passes

    sensor = scene.sensors()[0]
    width, height = (int(v) for v in sensor.film().crop_size())
    try:
        windows = tile_windows(width, height, args.tiles)
        check_tileable(scene, sensor)
    except ValueError as exc:
        raise CliError(f"--{exc}" if str(exc).startswith("tiles") else f"--tiles: {exc}") from None
    if args.ray is None:
        yield tiled_passes(scene, sensor, windows)
        return
    import functools

    from ..distributed.cluster import ClusterError, TaskFailed, WorkerPool, cluster
    from ..distributed.tiles import tile_blocks
    from ..scene.rendering import plan_passes

    options = {**vars(args), "scene_file": str(scene_path.resolve())}
    options.pop("run", None)

    def retry(label: str, tries: int, error: str) -> None:
        say("note", f"{label} failed on try {tries} ({error}); trying again")

    try:
        with cluster(ray_address(args), args.workers) as running:
            with WorkerPool(functools.partial(_worker_scene, options), min(running.worker_count, len(windows))) as pool:
                _, passes = plan_passes(args.spp or sensor.sampler().sample_count())
                yield tiled_passes(scene, sensor, windows, tile_blocks(pool, windows, passes, args.retries, retry))
    except (ClusterError, TaskFailed) as exc:
        raise CliError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    """Render ``args.scene`` to ``args.output`` (EXR + PNG); 130 when Ctrl-C cut it short."""
    # usage errors first: the command line alone decides them
    check_counts(args, "spp", "tiles")
    check_counts(args, "seed", minimum=0, maximum=MAX_SEED)
    if args.ray is not None and args.tiles is None:
        raise UsageError("--ray: render needs --tiles N (the bands the workers render)")
    scene_path = Path(args.scene)
    out = Path(args.output)
    if out.suffix.lower() != ".exr":
        raise UsageError(f"{out}: the output must be an .exr file")
    check_aovs(args)
    check_ray_options(args)
    if out.is_dir():
        raise CliError(f"{out}: is a directory")
    if not scene_path.is_file():
        raise CliError(f"{scene_path}: no such scene file")
    register(args.variant)

    params = dict(args.defines)
    scene = load_scene(args, scene_path, params)
    for path in (out, out.with_suffix(".png")):  # a write that would fail fails now, not after the render
        ensure_writable(path)
    extra = {} if args.tiles is None else {"render_tiles": args.tiles}  # "tiles" is an OpenEXR attribute
    try:
        with _tiles(args, scene, scene_path) as render_pass, \
                RenderBar(show=False if args.quiet else None) as bar:  # a bar only on a terminal
            image = render_image(
                scene, spp=args.spp, seed=args.seed, progress=bar, keep_partial=args.keep_partial,
                render_pass=render_pass, scene=scene_path,
                parameters=" ".join(f"{k}={v}" for k, v in params.items()), **extra,
            )
    except KeyboardInterrupt:
        message = ("interrupted before the first pass was done; no file written" if args.keep_partial
                   else "interrupted; no file written (--keep-partial writes the passes done)")
        raise CliError(message, INTERRUPTED) from None
    exr, png = image.write(out, exposure=args.exposure)
    meta = image.metadata
    seconds, spp = float(meta["render_time_s"]), meta["spp"]
    if meta.get("interrupted") == "true":
        passes = f"{meta['passes']} pass" + ("" if meta["passes"] == "1" else "es")
        print(f"wrote {exr} and {png} ({seconds:.1f} s, {spp} spp, {passes}, interrupted)")
        raise CliError(f"interrupted after {passes}; {exr} holds their {spp} spp", INTERRUPTED)
    print(f"wrote {exr} and {png} ({seconds:.1f} s, {spp} spp)")
    return 0
