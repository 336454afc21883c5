"""What the command's modules share: the program name, the one-line failure, option checks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..checks import as_int

PROG = "mitsuba-trilinear"

#: Exit status of bad input: a file, scene or output path that does not work.
BAD_INPUT = 1

#: Exit status of a usage error: a command line wrong in itself.
USAGE = 2

#: Exit status after Ctrl-C (128 + SIGINT, as shells report it).
INTERRUPTED = 130


class CliError(Exception):
    """A failure reported to the user as one line; ``status`` is the exit status."""

    def __init__(self, message: str, status: int = BAD_INPUT) -> None:
        super().__init__(message)
        self.status = status


class UsageError(CliError):
    """A command line that is wrong in itself (exit status 2).

    The rule: an error is a usage error when the command line alone decides it,
    before any file is read -- an unknown command or option, a value that does
    not parse, a count out of range, options that do not go together. An error
    that needs a file, a scene or the machine to decide (a missing file, an
    ``--iso NAME=`` naming no shape of the scene, an unwritable output) is bad
    input (status 1).
    """

    def __init__(self, message: str) -> None:
        super().__init__(message, USAGE)


def say(kind: str, text: str) -> None:
    """Print ``mitsuba-trilinear: KIND: TEXT`` as one line on stderr."""
    print(f"{PROG}: {kind}: {' '.join(str(text).split())}", file=sys.stderr)


def check_counts(args: argparse.Namespace, *dests: str, minimum: int = 1, maximum: int | None = None) -> None:
    """Check that the integer options ``dests`` that were given (each a number or a list of
    them) are in ``[minimum, maximum]`` (a :class:`UsageError` naming the option)."""
    for dest in dests:
        given = getattr(args, dest)
        if given is None:
            continue
        for value in given if isinstance(given, (list, tuple)) else (given,):
            try:
                as_int(value, "--" + dest.replace("_", "-"), minimum=minimum, maximum=maximum)
            except ValueError as exc:
                raise UsageError(str(exc)) from None


def check_aovs(args: argparse.Namespace) -> None:
    """Check ``--aovs`` before the scene loads (a :class:`UsageError` naming the entry)."""
    if args.aovs is None:
        return
    from ..plugins.integrators.aovs import parse_aovs

    try:
        parse_aovs(args.aovs, "--aovs", required=True)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _dims(text: str) -> tuple[int, int, int]:
    from ..io.formats import parse_dims

    try:
        return parse_dims(text)  # the scene XML's parser too
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


#: The loader options of :func:`add_volume_options`, as ``load_volume`` names them.
VOLUME_OPTIONS = ("key", "volume", "dims", "dtype", "byte_order", "header_bytes")


def add_volume_options(parser: argparse.ArgumentParser) -> None:
    """``FILE`` and the options that say how to read it (those of ``load_volume``)."""
    parser.add_argument("file", metavar="FILE", help="volume file (.npy, .npz, .raw, .vol, .nii, .nii.gz, .dcm) or "
                        "DICOM folder; a 4-D NIfTI or a quoted glob pattern ('frames/*.npy') is a time series")
    parser.add_argument("--key", help=".npz: which array")
    parser.add_argument("--volume", type=int, metavar="N", help="4-D NIfTI: which volume (default: the series)")
    parser.add_argument("--dims", type=_dims, metavar="NX,NY,NZ", help=".raw: samples per axis")
    parser.add_argument("--dtype", help=".raw: sample type, e.g. uint16")
    parser.add_argument("--byte-order", choices=("little", "big"), help=".raw: byte order (default little)")
    parser.add_argument("--header-bytes", type=int, metavar="N", help=".raw: bytes to skip")


def volume_options(args: argparse.Namespace) -> dict:
    """The loader options given on the command line, for ``load_volume``."""
    return {name: getattr(args, name) for name in VOLUME_OPTIONS if getattr(args, name) is not None}


def output_folder(text: str) -> Path:
    """An ``--out DIR`` folder: absent (it is made) or a directory."""
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: exists and is not a directory")
    return out


#: ``--ray`` without an address: start a local cluster.
LOCAL_RAY = "local"


def add_ray_options(parser: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]``, ``--workers K`` and ``--retries R``, for a command that renders on Ray."""
    parser.add_argument("--ray", nargs="?", const=LOCAL_RAY, metavar="ADDRESS",
                        help="render on Ray: a local cluster, or the one at ADDRESS (HOST:PORT of 'ray start --head')")
    parser.add_argument("--workers", type=int, metavar="K",
                        help="Ray workers (default: a local cluster's cores, or the cluster's CPUs)")
    parser.add_argument("--retries", type=int, default=2, metavar="R",
                        help="tries again of a failed task on Ray (default 2)")


def check_ray_options(args: argparse.Namespace) -> None:
    """The Ray options of :func:`add_ray_options`: counts, Ray installed, the address reachable
    (a short TCP connect, before anything is loaded, so a wrong address fails in seconds)."""
    check_counts(args, "workers")
    check_counts(args, "retries", minimum=0)
    if args.ray is None:
        if args.workers is not None:
            raise UsageError("--workers: needs --ray")
        return
    from ..distributed.cluster import ClusterError, check_reachable, import_ray

    try:
        import_ray()
        if args.ray not in (LOCAL_RAY, "auto"):
            check_reachable(args.ray)
    except ClusterError as exc:
        raise CliError(str(exc)) from None


def ray_address(args: argparse.Namespace) -> str | None:
    """The address for :func:`mitsuba_trilinear.distributed.cluster.cluster`: ``None`` for a local cluster."""
    return None if args.ray == LOCAL_RAY else args.ray
