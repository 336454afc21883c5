"""``mitsuba-trilinear animate``: a turntable, an iso-value sweep or a time series as numbered frames.

The frames and how they change the scene come from
:mod:`mitsuba_trilinear.scene.animation`; with ``--ray`` they are rendered by
:mod:`mitsuba_trilinear.distributed` workers. Frame ``k`` is rendered with seed
``S + k`` (``--seed S``, default 0), so ``--frame k`` alone gives the same image.
"""

from __future__ import annotations

import argparse
import functools
import time
import warnings
from pathlib import Path
from typing import Any

from ..io.atomic import ensure_writable
from ..io.images import Image, read_exr, read_exr_header, read_png
from ..plugins import register
from ..plugins.base import iso_shapes
from ..progress import Progress, duration
from ..scene.animation import MAX_SEED, Animator, Frame, Plan, Sweep, iso_sweep_plan, render_frame, series_length, \
    time_series_plan, topology_sweep_plan, turntable_plan
from ..volume import EmptySurfaceWarning
from .common import INTERRUPTED, CliError, UsageError, add_ray_options, check_aovs, check_counts, check_ray_options, \
    output_folder, ray_address, say
from .scene_options import held_warnings, load_scene, parse_define, parse_iso_override, parse_resolution

_MODES = {"turntable": "--turntable", "iso_sweep": "--iso-sweep", "time_series": "--time-series"}
#: The subjects of the library's messages, as options.
_OPTIONS = {"seed": "--seed", "turntable": "--turntable", "iso sweep": "--iso-sweep", "time series": "--time-series"}


def _sweep(text: str) -> Sweep:
    name, sep, spec = text.rpartition("=")
    name = name.strip()
    parts = spec.split(":")
    try:
        if (sep and not name) or len(parts) != 3:
            raise ValueError
        start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected [NAME=]START:STOP:N, got {text!r}") from None
    try:
        return Sweep(name if sep else None, start, stop, count)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_parser(sub) -> None:
    """The ``animate`` subcommand's options."""
    p = sub.add_parser(
        "animate", help="render a turntable, an iso sweep or a time series as numbered frames",
        epilog="Writes OUTDIR/frame_0000.exr (+ .png), ... Frame k is rendered with seed S+k (--seed S, "
               "default 0), so --frame k alone reproduces it. Ctrl-C keeps the finished frames and exits "
               "with status 130; --resume then renders only the missing ones.",
    )
    p.add_argument("scene", metavar="SCENE.xml", help="Mitsuba XML scene file")
    p.add_argument("-o", "--output", metavar="OUTDIR", required=True, help="folder for the frames (made if absent)")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--turntable", type=int, metavar="N",
                      help="N frames of the first sensor orbiting the scene's centre about its up axis (360 deg)")
    mode.add_argument("--iso-sweep", type=_sweep, action="append", metavar="[NAME=]START:STOP:N",
                      help="N iso values from START to STOP (inclusive), for every isosurface shape or shape NAME; "
                           "repeatable (one N)")
    mode.add_argument("--time-series", action="store_true", help="one frame per volume of the shapes' time series")
    p.add_argument("--at-changes", action="store_true",
                   help="with one --iso-sweep of one trilinear shape: frames just before and after each value "
                        "in START:STOP where its isosurface changes topology (N caps the frames)")
    p.add_argument("--frame", type=int, action="append", metavar="K",
                   help="render only frame K (repeatable); it equals frame K of the full run")
    p.add_argument("--resume", action="store_true", help="skip frames already complete in OUTDIR")
    p.add_argument("--video", metavar="OUT.mp4", help="also write an H.264 video of the frames (needs the video extra)")
    p.add_argument("--fps", type=float, default=24.0, help="video frame rate (default 24)")
    p.add_argument("--spp", type=int, metavar="N", help="samples per pixel (default: the scene's sampler)")
    p.add_argument("-D", dest="defines", action="append", type=parse_define, default=[], metavar="name=value",
                   help="set a scene parameter ($name / <default>), repeatable")
    p.add_argument("--variant", metavar="V", help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb)")
    p.add_argument("--exposure", type=float, default=0.0, metavar="EV", help="PNG preview exposure in stops (default 0)")
    p.add_argument("--seed", type=int, default=0, help="frame k uses seed S+k (default 0)")
    p.add_argument("--iso", type=parse_iso_override, action="append", default=[], metavar="[NAME=]VALUE",
                   help="iso values to start from, as for render")
    p.add_argument("--res", type=parse_resolution, metavar="W[xH]", help="film width and height (W alone: square)")
    p.add_argument("--aovs", metavar="A,B", help="extra EXR channels, as for render")
    p.add_argument("--allow-empty", action="store_true", help="render frames whose iso value leaves a surface empty")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ray_options(p)
    p.set_defaults(run=run)


def frame_path(out: Path, plan: Plan, index: int) -> Path:
    """``OUT/frame_0007.exr``: four digits, more for longer animations."""
    return out / f"frame_{index:0{max(4, len(str(len(plan) - 1)))}d}.exr"


def _plan(args: argparse.Namespace, scene) -> tuple[Plan, str]:
    given = [dest for dest in _MODES if getattr(args, dest) not in (None, False)]
    (mode,) = given  # argparse's group allows one; exactly one is required
    option = _MODES[mode]
    try:
        if mode == "turntable":
            return turntable_plan(args.turntable, args.seed), option
        if mode == "iso_sweep":
            if args.at_changes:
                return topology_sweep_plan(args.iso_sweep[0], _changes(scene, args.iso_sweep[0]), args.seed), option
            return iso_sweep_plan(args.iso_sweep, args.seed), option
        return time_series_plan(series_length(scene), args.seed), option
    except ValueError as exc:  # the library's messages start with what they are about
        head, _, rest = str(exc).partition(": ")
        # turntable and sweep plans come from the command line alone; a series and the
        # topology changes need the scene
        error = CliError if mode == "time_series" or args.at_changes else UsageError
        raise error(f"{_OPTIONS.get(head, option)}: {rest}") from None


def _changes(scene, sweep: Sweep) -> list:
    """Where the isosurface of the sweep's trilinear shape changes topology."""
    from ..grid.isosurface import Isosurface
    from ..topo import topology

    shapes = [s for s in iso_shapes(scene) if sweep.shape in (None, s.shape_id)
              and isinstance(getattr(s, "isosurface", None), Isosurface)]
    if len(shapes) != 1:
        found = ", ".join(s.shape_id for s in shapes) or "none"
        raise ValueError(f"iso sweep: --at-changes needs one trilinear shape to follow, got {found}; "
                         "name it: --iso-sweep NAME=START:STOP:N")
    return topology(shapes[0].isosurface.volume).changes


def _chosen(args: argparse.Namespace, plan: Plan) -> list[Frame]:
    if not args.frame:
        return list(plan.frames)
    error = CliError if plan.from_scene else UsageError  # a count the scene set is not a usage error
    for k in args.frame:
        if not 0 <= k < len(plan):
            raise error(f"--frame {k}: expected a frame index in [0, {len(plan) - 1}] "
                           f"(the {plan.mode} has {len(plan)} frames)")
    return [plan.frames[k] for k in sorted(set(args.frame))]


def _check_empty(args: argparse.Namespace, animator: Animator, plan: Plan, option: str) -> None:
    """Set each frame's iso values once, before rendering anything: an empty surface is an error."""
    if plan.mode != "iso-sweep":
        return
    with held_warnings(EmptySurfaceWarning) as problems:
        for frame in plan.frames:
            animator.apply(frame)
    problems = list(dict.fromkeys(problems))
    if problems and not args.allow_empty:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise CliError(f"{option}: {problems[0]}{more}; --allow-empty renders it anyway")
    for text in problems:
        warnings.warn(text, EmptySurfaceWarning)


def _finished(path: Path, plan: Plan, frame: Frame) -> bool:
    """True for a complete frame of this animation; False for none or an unreadable leftover."""
    if not (path.is_file() and path.with_suffix(".png").is_file()):
        return False
    try:
        header = read_exr_header(path)
        read_exr(path)  # all of its pixels, not just a header
        read_png(path.with_suffix(".png"))
    except Exception:
        return False
    got = (header.get("animation"), header.get("frame"), header.get("seed"))
    want = (plan.description, str(frame.index), str(frame.seed))
    if got != want:
        raise CliError(f"--resume: {path} is another animation's frame (animation {got[0]!r}, frame {got[1]}, "
                       f"seed {got[2]}; expected {want[0]!r}, frame {want[1]}, seed {want[2]}); "
                       "use another OUTDIR or leave out --resume")
    return True


class _FrameBar(Progress):
    """Frames done of the frames to render, the last one's value, time and ETA."""

    def __init__(self, total: int, show: bool | None, stream=None) -> None:
        super().__init__("animating", "frames", total=total, show=show, stream=stream)
        self.update(0, "ETA --")
        self._first_s: float | None = None

    def frame_done(self, frame: Frame) -> None:
        done = self.done + 1
        if self._first_s is None:
            self._first_s = self.elapsed  # includes loading kernels: not used for the ETA
        eta = "ETA --" if done < 2 else f"ETA {duration((self.elapsed - self._first_s) / (done - 1) * (self.total - done))}"
        self.update(done, f"frame {frame.index} ({frame.value()}), {duration(self.elapsed)}, {eta}")


def _worker_scene(options: dict[str, Any]) -> tuple[Animator, dict]:
    """A Ray worker's ``setup``: load the scene as the driver did."""
    args = argparse.Namespace(**options)
    scene = load_scene(args, Path(args.scene_file), dict(args.defines))
    return Animator(scene), args.metadata


def _write_video(args: argparse.Namespace, out: Path, plan: Plan) -> Path:
    from ..io.video import write_video

    paths = [frame_path(out, plan, f.index).with_suffix(".png") for f in plan.frames]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise CliError(f"--video: {len(missing)} frames are not in {out} ({missing[0]}, ...); "
                       "render them (--resume) before making the video")
    return write_video(args.video, (read_png(p) for p in paths), fps=args.fps)


def _check_options(args: argparse.Namespace) -> tuple[Path, Path]:
    # usage errors first: the command line alone decides them
    check_counts(args, "spp", "turntable")
    check_counts(args, "seed", minimum=0, maximum=MAX_SEED)
    check_aovs(args)
    if args.video is not None:
        if Path(args.video).suffix.lower() != ".mp4":
            raise UsageError(f"--video {args.video}: expected an .mp4 file")
        if not args.fps > 0:
            raise UsageError(f"--fps: expected a positive number, got {args.fps:g}")
    if args.at_changes and (not args.iso_sweep or len(args.iso_sweep) != 1):
        raise UsageError("--at-changes: needs exactly one --iso-sweep")
    check_ray_options(args)  # its usage checks, then whether Ray is there
    scene_path = Path(args.scene)
    out = output_folder(args.output)
    if not scene_path.is_file():
        raise CliError(f"{scene_path}: no such scene file")
    if args.video is not None:
        from ..io.video import import_ffmpeg

        try:
            import_ffmpeg()
        except ImportError as exc:
            raise CliError(str(exc)) from None
    return scene_path, out


def run(args: argparse.Namespace) -> int:
    """Render the chosen frames of the animation into ``args.output``; 130 when Ctrl-C cut it short."""
    scene_path, out = _check_options(args)
    register(args.variant)
    params = dict(args.defines)
    scene = load_scene(args, scene_path, params)
    animator = Animator(scene)
    plan, option = _plan(args, scene)
    try:
        animator.check(plan, option)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    frames = _chosen(args, plan)
    _check_empty(args, animator, plan, option)
    todo = [f for f in frames if not (args.resume and _finished(frame_path(out, plan, f.index), plan, f))]
    if args.video is not None and len(frames) < len(plan):
        absent = [f.index for f in plan.frames if f not in frames and not _finished(frame_path(out, plan, f.index), plan, f)]
        if absent:
            raise CliError(f"--video: needs every frame; {len(absent)} of them (frame {absent[0]}, ...) are neither "
                           f"in {out} nor chosen by --frame")
    metadata = {"scene": str(scene_path), "parameters": " ".join(f"{k}={v}" for k, v in params.items())}
    # a write that would fail fails now, not after the frames
    for path in ([frame_path(out, plan, todo[0].index)] if todo else []) + ([Path(args.video)] if args.video else []):
        ensure_writable(path)

    start = time.perf_counter()
    written: list[int] = []
    started: dict = {}
    bar = _FrameBar(len(todo), show=False if args.quiet else None)

    def write(frame: Frame, image: Image) -> None:
        image.write(frame_path(out, plan, frame.index), exposure=args.exposure)
        written.append(frame.index)
        bar.frame_done(frame)

    try:
        with bar:
            if args.ray is None:
                for frame in todo:
                    write(frame, render_frame(animator, plan, frame, spp=args.spp, **metadata))
            elif todo:
                _render_on_ray(args, scene_path, params, plan, todo, metadata, write, started)
    except KeyboardInterrupt:
        raise CliError(f"interrupted; {out} holds the {len(written)} frames finished in this run "
                       "(--resume renders the rest)", INTERRUPTED) from None
    seconds = time.perf_counter() - start
    rendering = seconds - started.get("s", 0.0)  # on Ray: from the workers' start
    rate = f", {len(written) / rendering:.2f} frames/s" if written and rendering > 0 else ""
    if "s" in started:
        threads = started["threads"]
        counts = sorted(set(threads))
        rate += (f" after {started['s']:.1f} s to start {len(threads)} Ray worker{'' if len(threads) == 1 else 's'}"
                 f" of {'/'.join(map(str, counts))} thread{'' if counts == [1] else 's'}")
    skipped = len(frames) - len(todo)
    note = f", {skipped} already there" if skipped else ""
    print(f"wrote {len(written)} frame{'' if len(written) == 1 else 's'} to {out} ({seconds:.1f} s{rate}{note})")
    if args.video is not None:
        print(f"wrote {_write_video(args, out, plan)}")
    return 0


def _render_on_ray(args, scene_path: Path, params: dict, plan: Plan, todo: list[Frame], metadata: dict,
                   write, started: dict) -> None:
    """Render ``todo`` on Ray workers, ``write`` each frame; ``started`` gets the seconds until the
    workers were ready (cluster start and scene loads) and their thread counts."""
    from ..distributed.cluster import ClusterError, TaskFailed, cluster
    from ..distributed.frames import render_frames

    options = {**vars(args), "scene_file": str(scene_path.resolve()), "metadata": metadata}
    options.pop("run", None)  # the command's function: not needed by the workers
    setup = functools.partial(_worker_scene, options)

    def retry(label: str, tries: int, error: str) -> None:
        say("note", f"{label} failed on try {tries} ({error}); trying again")

    start = time.perf_counter()

    def ready(threads: list[int]) -> None:
        started["s"] = time.perf_counter() - start
        started["threads"] = threads

    try:
        with cluster(ray_address(args), args.workers) as running:
            render_frames(setup, plan, todo, workers=min(running.worker_count, len(todo)), spp=args.spp,
                          retries=args.retries, on_frame=write, on_retry=retry, on_ready=ready)
    except (ClusterError, TaskFailed) as exc:
        raise CliError(str(exc)) from None
