"""What the command's modules share: the program name, the one-line failure, option checks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..checks import as_int

PROG = "mitsuba-trilinear"

#: Exit status after Ctrl-C (128 + SIGINT, as shells report it).
INTERRUPTED = 130


class CliError(Exception):
    """A failure reported to the user as one line; ``status`` is the exit status."""

    def __init__(self, message: str, status: int = 1) -> None:
        super().__init__(message)
        self.status = status


def say(kind: str, text: str) -> None:
    """Print ``mitsuba-trilinear: KIND: TEXT`` as one line on stderr."""
    print(f"{PROG}: {kind}: {' '.join(str(text).split())}", file=sys.stderr)


def check_counts(args: argparse.Namespace, *dests: str) -> None:
    """Check that the integer options ``dests`` that were given are >= 1 (messages name the option)."""
    for dest in dests:
        value = getattr(args, dest)
        if value is not None:
            as_int(value, "--" + dest.replace("_", "-"), minimum=1)


def output_folder(text: str) -> Path:
    """An ``--out DIR`` folder: absent (it is made) or a directory."""
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: exists and is not a directory")
    return out
