"""``mitsuba-trilinear info``: what is in a volume file (the summary itself is
:mod:`mitsuba_trilinear.analysis.summary`)."""

from __future__ import annotations

import argparse
import json

from ..analysis.summary import describe, describe_series, format_description
from ..io.series import is_series_file, load_series
from ..io.volumes import load as load_volume
from .common import add_volume_options, volume_options


def add_parser(sub) -> None:
    """The ``info`` subcommand's options."""
    info = sub.add_parser("info", help="what is in a volume file: size, spacing, values, suggested iso values")
    add_volume_options(info)
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the summary of ``args.file`` (text, or JSON with ``--json``)."""
    options = volume_options(args)
    if is_series_file(args.file, options):
        info = describe_series(load_series(args.file, **options))
    else:
        info = describe(load_volume(args.file, **options))
    print(json.dumps(info, indent=1) if args.json else format_description(info))
    return 0
