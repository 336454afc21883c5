"""``mitsuba-trilinear info``: what is in a volume file (the summary itself is
:mod:`mitsuba_trilinear.analysis.summary`)."""

from __future__ import annotations

import argparse
import json

from ..analysis.summary import describe, describe_series, format_description
from ..io.formats import parse_dims
from ..io.series import is_series_file, load_series
from ..io.volumes import load as load_volume


def _dims(text: str) -> tuple[int, int, int]:
    try:
        return parse_dims(text)  # the scene XML's parser too
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_parser(sub) -> None:
    """The ``info`` subcommand's options."""
    info = sub.add_parser("info", help="what is in a volume file: size, spacing, values, suggested iso values")
    info.add_argument("file", metavar="FILE", help="volume file (.npy, .npz, .raw, .vol, .nii, .nii.gz, .dcm) or DICOM "
                      "folder; a 4-D NIfTI or a quoted glob pattern ('frames/*.npy') is a time series")
    info.add_argument("--key", help=".npz: which array")
    info.add_argument("--volume", type=int, metavar="N", help="4-D NIfTI: which volume (default: the series)")
    info.add_argument("--dims", type=_dims, metavar="NX,NY,NZ", help=".raw: samples per axis")
    info.add_argument("--dtype", help=".raw: sample type, e.g. uint16")
    info.add_argument("--byte-order", choices=("little", "big"), help=".raw: byte order (default little)")
    info.add_argument("--header-bytes", type=int, metavar="N", help=".raw: bytes to skip")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the summary of ``args.file`` (text, or JSON with ``--json``)."""
    options = {name: getattr(args, name) for name in ("key", "volume", "dims", "dtype", "byte_order", "header_bytes")
               if getattr(args, name) is not None}
    if is_series_file(args.file, options):
        info = describe_series(load_series(args.file, **options))
    else:
        info = describe(load_volume(args.file, **options))
    print(json.dumps(info, indent=1) if args.json else format_description(info))
    return 0
