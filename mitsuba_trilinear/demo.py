"""The paper's blob scenes, built in: exponential blobs on a floor, lit by an area light and the sky.

:func:`paper_scene` returns a Mitsuba scene dict (the volume data is computed
by :func:`mitsuba_trilinear.data.blobs`, nothing is read from disk). The XML
files ``scenes/blobs_cube.xml`` and ``scenes/blobs_tetrahedron.xml`` describe
the same scenes; a test renders both and compares them.

``python -m mitsuba_trilinear.demo --write-data DIR`` writes the volumes
those XML files read (``DIR/blobs_cube.npy``, ``DIR/blobs_tetrahedron.npy``).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Callable, Iterable

import mitsuba as mi
import numpy as np

from . import data

#: Samples per axis of the blob volumes.
GRID_SIZE = 64

#: Default image size (pixels per side) and samples per pixel of the demo.
DEFAULT_RES = 384
DEFAULT_SPP = 64

ARRANGEMENTS = ("cube", "tetrahedron")

# Scene layout, shared by the dicts below and (by hand) by scenes/*.xml.
CAMERA_ORIGIN = (3.0, 2.2, 4.2)
CAMERA_TARGET = (0.0, -0.25, 0.0)
CAMERA_FOV = 36.0
FLOOR_HEIGHT = -1.0
BLOB_COLOUR = (0.72, 0.24, 0.10)
FLOOR_COLOUR = (0.55, 0.55, 0.55)
LIGHT_RADIANCE = (14.0, 13.0, 11.5)
SKY_RADIANCE = (0.22, 0.26, 0.33)
MAX_DEPTH = 6


def blob_volume(arrangement: str, n: int = GRID_SIZE) -> np.ndarray:
    """The blob samples ``[z, y, x]`` (float32) that a scene of ``arrangement`` uses."""
    return data.blobs(arrangement, n).values


def output_stem(arrangement: str, iso: float) -> str:
    """File name stem of a demo image, e.g. ``blobs_cube_iso0.6``."""
    return f"blobs_{arrangement}_iso{iso:g}"


def paper_scene(
    arrangement: str = "cube",
    iso: float = 0.6,
    res: int = DEFAULT_RES,
    spp: int = DEFAULT_SPP,
    volume: np.ndarray | None = None,
) -> dict:
    """Scene dict of Fig. 2 (``"cube"``: 8 blobs) or Fig. 3 (``"tetrahedron"``: 4 blobs).

    The blobs fill the box ``[-1, 1]^3`` above a floor at ``y = -1``; an area
    light above and a constant sky light them; the camera looks down at the
    blobs. ``volume`` replaces the computed blob samples (``[z, y, x]``).
    """
    if arrangement not in ARRANGEMENTS:
        raise ValueError(f"arrangement: expected one of {', '.join(ARRANGEMENTS)}, got {arrangement!r}")
    for name, value in (("res", res), ("spp", spp)):
        if isinstance(value, bool) or int(value) != value or int(value) < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    values = blob_volume(arrangement) if volume is None else volume
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "iso_path", "max_depth": MAX_DEPTH},
        "sensor": {
            "type": "perspective",
            "fov": CAMERA_FOV,
            "to_world": T().look_at(origin=CAMERA_ORIGIN, target=CAMERA_TARGET, up=(0, 1, 0)),
            "film": {"type": "hdrfilm", "width": int(res), "height": int(res), "pixel_format": "rgba"},
            "sampler": {"type": "independent", "sample_count": int(spp)},
        },
        "blobs": {
            "type": "trilinear",
            "data": mi.TensorXf(np.ascontiguousarray(values, dtype=np.float32)),
            "iso": float(iso),
            "normals": "smooth",
            # object space [0, 1]^3 is the grid box; the blob data spans [-1, 1]^3
            "to_world": T().translate([-1.0, -1.0, -1.0]).scale(2.0),
            "bsdf": {
                "type": "roughplastic",
                "distribution": "ggx",
                "alpha": 0.12,
                "diffuse_reflectance": {"type": "rgb", "value": BLOB_COLOUR},
            },
        },
        "floor": {
            "type": "rectangle",
            "to_world": T().translate([0.0, FLOOR_HEIGHT, 0.0]).rotate([1, 0, 0], -90).scale(20.0),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": FLOOR_COLOUR}},
        },
        "light": {
            "type": "rectangle",
            "to_world": T().translate([-1.0, 4.0, 1.5]).rotate([1, 0, 0], 90).scale(1.2),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": LIGHT_RADIANCE}},
        },
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": SKY_RADIANCE}},
    }


def write_scene_data(folder: str | os.PathLike, n: int = GRID_SIZE) -> list[Path]:
    """Write ``blobs_<arrangement>.npy`` for each arrangement into ``folder`` (atomically)."""
    from .output import atomic_path

    written = []
    for arrangement in ARRANGEMENTS:
        target = Path(folder) / f"blobs_{arrangement}.npy"
        with atomic_path(target) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, blob_volume(arrangement, n), allow_pickle=False)
        written.append(target)
    return written


def demo_jobs(isos: dict | None = None) -> list[tuple[str, float]]:
    """``(arrangement, iso)`` of every demo image, in render order."""
    isos = data.BLOB_ISO_VALUES if isos is None else isos
    return [(arrangement, float(iso)) for arrangement in ARRANGEMENTS for iso in isos[arrangement]]


def run_demo(
    out: str | os.PathLike,
    res: int = DEFAULT_RES,
    spp: int = DEFAULT_SPP,
    jobs: Iterable[tuple[str, float]] | None = None,
    report: Callable[[str], None] | None = None,
) -> list[Path]:
    """Render every demo image into ``out`` as EXR + PNG; return the EXR paths.

    Each scene is loaded once per arrangement and re-rendered with
    ``shape.set_iso``; ``report(line)`` hears about every finished image.
    """
    from .image import film_channels, write_outputs
    from .scene import load_dict, render, render_metadata
    from .shape import iso_shapes

    out = Path(out)
    written = []
    scenes: dict[str, mi.Scene] = {}
    for arrangement, iso in demo_jobs() if jobs is None else jobs:
        if arrangement not in scenes:
            scenes[arrangement] = load_dict(paper_scene(arrangement, iso, res=res, spp=spp))
        scene = scenes[arrangement]
        (shape,) = iso_shapes(scene)
        shape.set_iso(iso)
        start = time.perf_counter()
        render(scene)
        seconds = time.perf_counter() - start
        film = scene.sensors()[0].film()
        metadata = render_metadata(
            scene, spp, seconds, scene=f"mitsuba_trilinear.demo.paper_scene({arrangement!r}, {iso:g})"
        )
        exr_path = out / f"{output_stem(arrangement, iso)}.exr"
        write_outputs(exr_path, film_channels(film), metadata=metadata)
        written.append(exr_path)
        if report is not None:
            report(f"{exr_path} (+ .png): {arrangement}, iso {iso:g}, {seconds:.1f} s")
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mitsuba_trilinear.demo",
        description="Write the blob volumes that scenes/*.xml read.",
    )
    parser.add_argument("--write-data", metavar="DIR", required=True, help="folder for blobs_<arrangement>.npy")
    args = parser.parse_args(argv)
    for path in write_scene_data(args.write_data):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
