"""The demo: the paper's blob scenes (built in), a contact sheet of them, and a real CT scan.

:func:`paper_scene` returns a Mitsuba scene dict (the volume data is computed
by :func:`mitsuba_trilinear.data.blobs`, nothing is read from disk). The XML
files ``scenes/blobs_cube.xml`` and ``scenes/blobs_tetrahedron.xml`` describe
the same scenes; a test renders both and compares them. :func:`stent_scene`
is ``scenes/ct_stent.xml`` as a dict (the visvis stent CT, see
:mod:`mitsuba_trilinear.data.scans`).

:func:`run_demo` renders the six blob images, puts them on one contact sheet
(:mod:`.contact_sheet`: a row per arrangement, a column per iso value, each
tile labelled by matplotlib), and renders the stent when visvis is installed.
matplotlib and visvis come with the extra ``data`` (the README's demo command
installs it); without matplotlib the sheet has no labels, without visvis there
is no stent, and each time a :class:`DemoNote` warning names the install command.

``python -m mitsuba_trilinear.examples.demo --write-data DIR`` writes the data
the XML scenes read (``DIR/blobs_cube.npy``, ``DIR/blobs_tetrahedron.npy``, and
``DIR/blobs_scattered.vtu`` for ``scenes/tet_blobs.xml``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
import warnings
from pathlib import Path
from typing import Callable, Iterable, Sequence

import mitsuba as mi
import numpy as np

from .. import data
from ..checks import as_int
from ..data import scans
from ..io.atomic import atomic_path
from ..io.images import film_channels, write_outputs
from ..plugins.base import iso_shapes
from ..scene import load_dict, render, render_metadata
from ..tet.build import from_scattered
from .contact_sheet import write_contact_sheet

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

#: The stent scene (scenes/ct_stent.xml): the scan stands on the floor, its z axis up.
STENT_CAMERA_ORIGIN = (1.8, 0.7, 3.3)
STENT_CAMERA_TARGET = (0.0, -0.15, 0.0)
STENT_CAMERA_FOV = 30.0
STENT_ALPHA = 0.2
#: World height of the stent scan's grid box (its 255 cells along z).
STENT_HEIGHT = 2.0

#: File names the demo writes besides the blob images.
SCAN_STEM = "ct_stent"
CONTACT_SHEET = "contact_sheet.png"


class DemoNote(UserWarning):
    """A part of the demo was left out (e.g. the package shipping a scan is not installed)."""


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
    d = _stage(res, spp, CAMERA_ORIGIN, CAMERA_TARGET, CAMERA_FOV)  # first: checks res and spp
    values = blob_volume(arrangement) if volume is None else volume
    T = mi.ScalarTransform4f
    d["blobs"] = {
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
    }
    return d


def look_at(origin, target, up=(0.0, 1.0, 0.0)) -> mi.ScalarTransform4f:
    """Mitsuba's ``look_at`` camera transform, computed in double precision like the XML parser's.

    ``ScalarTransform4f.look_at`` works in float32; the 1e-7 differences in
    ray directions flip hits on sub-pixel wires, so the dict scenes would not
    match their XML versions.
    """
    o, t, u = (np.asarray(v, dtype=np.float64) for v in (origin, target, up))
    forward = (t - o) / np.linalg.norm(t - o)
    left = np.cross(u, forward)
    left /= np.linalg.norm(left)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = left, np.cross(forward, left), forward, o
    return mi.ScalarTransform4f(matrix)


def _stage(res: int, spp: int, origin, target, fov: float) -> dict:
    """Everything but the isosurface: integrator, camera, floor, area light, sky."""
    res, spp = as_int(res, "res", minimum=1), as_int(spp, "spp", minimum=1)
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "iso_path", "max_depth": MAX_DEPTH},
        "sensor": {
            "type": "perspective",
            "fov": fov,
            "to_world": look_at(origin, target),
            "film": {"type": "hdrfilm", "width": res, "height": res, "pixel_format": "rgba"},
            "sampler": {"type": "independent", "sample_count": spp},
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


def stent_to_world(shape_zyx: Sequence[int]) -> mi.ScalarTransform4f:
    """Object space ``[0, 1]^3`` (the grid box) to world: z up, standing on the floor, centred.

    The box keeps the scan's proportions (unit spacing) and is ``STENT_HEIGHT`` tall.
    """
    nz, ny, nx = (int(n) for n in shape_zyx)
    s = STENT_HEIGHT / (nz - 1)
    sx, sy, sz = (nx - 1) * s, (ny - 1) * s, (nz - 1) * s
    # written out rather than rotate(-90): float32 cos(90 deg) would leave 1e-10 terms
    # that move thin wires by a sample against the XML scene's transform
    return mi.ScalarTransform4f(np.array([
        [sx, 0.0, 0.0, -0.5 * sx],           # scan x -> world x, centred
        [0.0, 0.0, sz, FLOOR_HEIGHT],        # scan z (feet to head) -> world y, on the floor
        [0.0, -sy, 0.0, 0.5 * sy],           # scan y (to the back) -> world -z, centred
        [0.0, 0.0, 0.0, 1.0],
    ]))


def stent_scene(
    iso: float = scans.STENT_ISO,
    res: int = DEFAULT_RES,
    spp: int = DEFAULT_SPP,
    volume: np.ndarray | None = None,
) -> dict:
    """Scene dict of ``scenes/ct_stent.xml``: the stent's metal surface in gold on the blob scenes' floor.

    ``volume`` replaces the scan (``[z, y, x]``); without it the scan is read
    with :func:`mitsuba_trilinear.data.scans.load` (raises ``DatasetUnavailable``
    when visvis is missing).
    """
    d = _stage(res, spp, STENT_CAMERA_ORIGIN, STENT_CAMERA_TARGET, STENT_CAMERA_FOV)  # first: checks res and spp
    values = scans.load("stent").values if volume is None else np.asarray(volume)
    d["stent"] = {
        "type": "trilinear",
        "data": mi.TensorXf(np.ascontiguousarray(values, dtype=np.float32)),
        "iso": float(iso),
        "normals": "smooth",
        "to_world": stent_to_world(values.shape),
        "bsdf": {"type": "roughconductor", "material": "Au", "distribution": "ggx", "alpha": STENT_ALPHA},
    }
    return d


def write_scene_data(folder: str | os.PathLike, n: int = GRID_SIZE) -> list[Path]:
    """Write ``blobs_<arrangement>.npy`` for each arrangement into ``folder`` (atomically),
    and ``blobs_scattered.vtu`` (see :func:`scattered_blobs`; needs meshio and scipy)."""
    written = []
    for arrangement in ARRANGEMENTS:
        target = Path(folder) / f"blobs_{arrangement}.npy"
        with atomic_path(target) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, blob_volume(arrangement, n), allow_pickle=False)
        written.append(target)
    try:
        import meshio
    except ImportError:
        raise RuntimeError('writing blobs_scattered.vtu needs meshio: pip install "mitsuba-trilinear[tet]"') from None
    mesh = scattered_blobs()
    target = Path(folder) / "blobs_scattered.vtu"
    with atomic_path(target) as tmp:
        meshio.write(str(tmp), meshio.Mesh(mesh.points, [("tetra", mesh.tets)], point_data={"f": mesh.values}),
                     file_format="vtu")
    written.append(target)
    return written


#: Samples of the tetrahedral scene's mesh (random points plus the box corners).
SCATTERED_POINTS = 3000


def scattered_blobs(seed: int = 5):
    """The mesh of ``scenes/tet_blobs.xml``: the tetrahedron blob function at random points of
    ``[-1, 1]^3`` and the box corners, Delaunay-tetrahedralised (a TetMesh)."""
    rng = np.random.default_rng(seed)
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], dtype=float)
    points = np.vstack([corners, rng.uniform(-1, 1, (SCATTERED_POINTS, 3))])
    return from_scattered(points, data.blob_function("tetrahedron", points))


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
    scan: bool = True,
) -> list[Path]:
    """Render the demo into ``out``; return the EXR paths (blob images, then the scan).

    Every blob image is written as EXR + PNG (each scene is loaded once per
    arrangement and re-rendered with ``shape.set_iso``), then
    ``contact_sheet.png`` of their PNGs (unlabelled, with a :class:`DemoNote`,
    without matplotlib). With ``scan`` the stent CT is rendered
    too (``ct_stent.exr`` + ``.png``) when visvis is installed; otherwise a
    :class:`DemoNote` warning names the install command. ``report(line)``
    hears about every file written.
    """
    out = Path(out)
    written = []
    tiles = []
    scenes: dict[str, mi.Scene] = {}

    def render_to(scene: mi.Scene, stem: str, label: str, description: str) -> Path:
        start = time.perf_counter()
        render(scene)
        seconds = time.perf_counter() - start
        metadata = render_metadata(scene, spp, seconds, scene=description)
        exr_path = out / f"{stem}.exr"
        write_outputs(exr_path, film_channels(scene.sensors()[0].film()), metadata=metadata)
        written.append(exr_path)
        if report is not None:
            report(f"{exr_path} (+ .png): {label}, {seconds:.1f} s")
        return exr_path

    for arrangement, iso in demo_jobs() if jobs is None else jobs:
        if arrangement not in scenes:
            scenes[arrangement] = load_dict(paper_scene(arrangement, iso, res=res, spp=spp))
        scene = scenes[arrangement]
        (shape,) = iso_shapes(scene)
        shape.set_iso(iso)
        exr_path = render_to(scene, output_stem(arrangement, iso), f"{arrangement}, iso {iso:g}",
                             f"mitsuba_trilinear.examples.demo.paper_scene({arrangement!r}, {iso:g})")
        tiles.append((arrangement, iso, exr_path.with_suffix(".png")))
    if tiles:
        labels = importlib.util.find_spec("matplotlib") is not None
        if not labels:
            warnings.warn(f"demo: the contact sheet has no labels: they need matplotlib: {scans.PIP_DATA}",
                          DemoNote, stacklevel=2)
        sheet = write_contact_sheet(out / CONTACT_SHEET, tiles, labels=labels)
        if report is not None:
            report(f"{sheet}: {len(tiles)} images, a row per arrangement, a column per iso value")
    if scan:
        try:
            volume = scans.load("stent").values
        except scans.DatasetUnavailable as exc:
            warnings.warn(f"demo: the stent CT scan is left out: {exc}", DemoNote, stacklevel=2)
        else:
            scene = load_dict(stent_scene(res=res, spp=spp, volume=volume))
            render_to(scene, SCAN_STEM, f"stent CT scan, iso {scans.STENT_ISO:g}",
                      "mitsuba_trilinear.examples.demo.stent_scene() (scenes/ct_stent.xml)")
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mitsuba_trilinear.examples.demo",
        description="Write the blob data that scenes/*.xml read.",
    )
    parser.add_argument("--write-data", metavar="DIR", required=True,
                        help="folder for blobs_<arrangement>.npy and blobs_scattered.vtu")
    args = parser.parse_args(argv)
    for path in write_scene_data(args.write_data):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
