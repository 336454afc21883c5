"""The animate tests' shared pieces: a small copy of scenes/blobs_cube.xml, running the command,
comparing EXR pixel data exactly (tests/test_animate.py, tests/test_ray.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

from mitsuba_trilinear import cli
from mitsuba_trilinear.io.images import read_exr

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["--res", "24", "--spp", "4", "--quiet"]


def copy_scene(folder: Path) -> Path:
    """scenes/blobs_cube.xml and its volume in ``folder``."""
    (folder / "data").mkdir(parents=True, exist_ok=True)
    shutil.copy(ROOT / "scenes" / "data" / "blobs_cube.npy", folder / "data")
    path = folder / "blobs_cube.xml"
    shutil.copy(ROOT / "scenes" / "blobs_cube.xml", path)
    return path


def run_cli(capsys, *args) -> tuple[int, str, str]:
    rc = cli.main([str(a) for a in args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def pixels(path: Path) -> dict[str, bytes]:
    """The EXR's pixel data, channel by channel, as bytes (exact comparisons)."""
    return {name: plane.tobytes() for name, plane in read_exr(path).items()}


def files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []
