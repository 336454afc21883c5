"""The ``mitsuba-trilinear`` command: the parser, :func:`main`, and how failures become one line.

Each command lives in its own module (:mod:`.render`, :mod:`.animate`, :mod:`.demo`,
:mod:`.bench`, :mod:`.info`, :mod:`.inverse`), which adds its options and runs it.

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

``mitsuba-trilinear animate SCENE.xml -o OUTDIR (--turntable N | --iso-sweep [NAME=]START:STOP:N ... | --time-series) [--frame K ...] [--resume] [--video OUT.mp4 [--fps F]] [--ray [ADDRESS] [--workers K] [--retries R]]`` and render's ``--spp``, ``-D``, ``--iso``, ``--res``, ``--aovs``, ``--seed``, ``--quiet``, ...
    Render an animation as OUTDIR/frame_0000.exr (+ .png), ... (metadata: frame,
    frames, animation, animated_value, seed): the first sensor orbiting the
    scene's bounding-box centre about its up axis, iso values swept from START
    to STOP, or the volumes of a time series. Frame k uses seed S+k (``--seed
    S``, default 0), so ``--frame k`` alone reproduces it. Each frame is
    written atomically; Ctrl-C keeps the finished frames (status 130) and
    ``--resume`` skips complete ones. ``--video`` adds an H.264 MP4 (the
    ``video`` extra); ``--ray`` renders on a local Ray cluster of ``--workers``
    processes, or on the cluster at ADDRESS (the ``ray`` extra).

``mitsuba-trilinear demo --out DIR [--spp N] [--res N]``
    Render the paper's blob scenes (built in, no data files) into DIR, their
    contact sheet, and the stent CT scan when visvis is installed.

``mitsuba-trilinear bench [--quick] --out DIR [--volumes A,B] [--methods M,M:opt=v] [--families F,G]``
    Speed against accuracy of the intersection methods and the sdfgrid /
    marching-cubes baselines: results.json, results.md,
    accuracy_vs_speed.png and failures.png in DIR (needs the ``bench``
    extra). ``--perf``: speed only, ours vs sdfgrid vs a marching-cubes mesh
    (perf.json, perf.md). ``--tet``: tetrahedral meshes, our walk vs a
    marching-tetrahedra mesh (tet.json, tet.md). ``--gradient [--integrator NAME]``:
    a gradient step vs a primal render, time and memory (gradient.json, gradient.md).

``mitsuba-trilinear info FILE [--json]``
    Size, placement, value statistics and suggested iso values of a volume file.

``mitsuba-trilinear topology FILE [--range LO:HI] [--json]`` and info's loader options
    The critical values where the isosurface's topology changes (components, loops, closed
    surfaces within the grid box), the stable intervals between them, and iso values in the
    middle of the longest ones (:mod:`mitsuba_trilinear.topo`).

``mitsuba-trilinear inverse --out DIR [--quick] [--problems iso,data] [--integrator NAME]``
    The inverse-rendering example (:mod:`mitsuba_trilinear.examples.inverse`): recover the
    iso value, then the samples, of the blobs from a ring of views; writes loss.png,
    iso_views.png / data_views.png (target, start, result) and inverse.json into DIR.

Every failure prints one line ``mitsuba-trilinear: error: ...`` to stderr and
exits with status 1 for bad input (a file, scene, output or the machine), 2 for
a usage error (what the command line alone decides, see :class:`.common.UsageError`)
and 130 when interrupted, leaving no output file; ``--debug`` shows the traceback. Notices (e.g. an integrator replaced by its
isosurface-aware version) are printed as ``mitsuba-trilinear: note: ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
import traceback
import warnings
from typing import Iterator, Sequence

from . import animate, bench, demo, info, inverse, render, topology
from .common import INTERRUPTED, PROG, CliError, UsageError, say

_SOURCE_TAG = re.compile(r"\[[A-Za-z0-9_]+\.(?:cpp|h|py):\d+\] ")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print usage and exit 2
        raise UsageError(f"{message} (see '{self.prog} --help')")


def build_parser() -> argparse.ArgumentParser:
    """The command's parser: one subcommand per command module."""
    parser = _Parser(
        prog=PROG,
        description="Direct ray tracing of trilinear isosurfaces in Mitsuba 3.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for command in (render, animate, demo, info, topology, bench, inverse):
        command.add_parser(sub)
    for subparser in sub.choices.values():  # --debug also after the command
        subparser.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    return parser


def _one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if isinstance(exc, KeyError) and exc.args:
        text = str(exc.args[0])
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    text = " ".join(text.split())
    return _SOURCE_TAG.sub("", text)  # Mitsuba's "[parser.cpp:451] " prefixes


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
                    say("note", text)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default: ``sys.argv[1:]``); return the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        args = build_parser().parse_args(argv)
        debug = debug or args.debug
        if args.command is None:
            raise UsageError(f"missing command: render, animate, demo, bench, info, topology or inverse "
                             f"(see '{PROG} --help')")
        with _notices():
            return args.run(args)
    except KeyboardInterrupt:
        say("error", "interrupted")
        return INTERRUPTED
    except SystemExit as exc:  # --help prints and exits 0
        return exc.code if isinstance(exc.code, int) else 0
    except Exception as exc:
        if debug:
            traceback.print_exc()
        say("error", _one_line(exc))
        return exc.status if isinstance(exc, CliError) else 1
