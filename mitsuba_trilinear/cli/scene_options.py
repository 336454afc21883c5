"""The scene options ``render`` and ``animate`` share: ``-D`` defines, ``--iso`` overrides,
``--res``, and loading a scene with them (empty surfaces refused unless allowed)."""

from __future__ import annotations

import argparse
import contextlib
import math
import re
import warnings
from pathlib import Path
from typing import Iterator, Sequence

import mitsuba as mi

from ..plugins.base import iso_shapes
from ..scene import load_file_with
from ..volume import EmptySurfaceWarning
from .common import CliError

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def parse_define(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or not _NAME.match(name):
        raise argparse.ArgumentTypeError(f"expected name=value, got {text!r}")
    return name, value


def parse_iso_override(text: str) -> tuple[str | None, float]:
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


def parse_resolution(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        sizes = [int(part) for part in parts]
    except ValueError:
        sizes = []
    if len(sizes) not in (1, 2) or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected W or WxH with positive integers, got {text!r}")
    return sizes[0], sizes[-1]


@contextlib.contextmanager
def held_warnings(category: type[Warning]) -> Iterator[list[str]]:
    """Collect the messages of ``category`` warnings raised inside; pass the others on (to the notices)."""
    held: list[str] = []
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


def apply_iso(scene: mi.Scene, overrides: Sequence[tuple[str | None, float]]) -> list:
    """Set the ``--iso`` values in order; return the shapes that got one."""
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


def load_scene(args: argparse.Namespace, scene_path: Path, params: dict) -> mi.Scene:
    """Load the scene with the command's edits and iso values; refuse empty surfaces unless allowed."""
    with held_warnings(EmptySurfaceWarning) as at_load:
        scene = load_file_with(scene_path, params, film_size=args.res, aovs=args.aovs)
    if not isinstance(scene, mi.Scene):
        raise CliError(f"{scene_path}: describes a {type(scene).__name__}, not a <scene>")
    if not scene.sensors():
        raise CliError(f"{scene_path}: the scene has no sensor")
    with held_warnings(EmptySurfaceWarning) as at_override:
        changed = apply_iso(scene, args.iso)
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
        warnings.warn(text, EmptySurfaceWarning)  # a note, through the notices
    return scene
