"""The demo: the paper's blob scenes (built in), a contact sheet of them, and a real CT scan.

:func:`paper_scene` returns a Mitsuba scene dict (the volume data is computed
by :func:`mitsuba_trilinear.data.blobs`, nothing is read from disk). The XML
files ``scenes/blobs_cube.xml`` and ``scenes/blobs_tetrahedron.xml`` describe
the same scenes; a test renders both and compares them. :func:`stent_scene`
is ``scenes/ct_stent.xml`` as a dict (the visvis stent CT, see
:mod:`mitsuba_trilinear.data.scans`).

:func:`run_demo` renders the six blob images, puts them on one contact sheet
(:func:`contact_sheet`: a row per arrangement, a column per iso value, each
tile labelled by a small built-in bitmap font, so no imaging package is
needed), and renders the stent when visvis is installed; otherwise it warns
(:class:`DemoNote`) with the install command.

``python -m mitsuba_trilinear.examples.demo --write-data DIR`` writes the volumes
those XML files read (``DIR/blobs_cube.npy``, ``DIR/blobs_tetrahedron.npy``).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path
from typing import Callable, Iterable, Sequence

import mitsuba as mi
import numpy as np

from .. import data
from ..data import scans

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
    _check_image_size(res, spp)
    values = blob_volume(arrangement) if volume is None else volume
    T = mi.ScalarTransform4f
    d = _stage(res, spp, CAMERA_ORIGIN, CAMERA_TARGET, CAMERA_FOV)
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


def _check_image_size(res: int, spp: int) -> None:
    for name, value in (("res", res), ("spp", spp)):
        if isinstance(value, bool) or int(value) != value or int(value) < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")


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
    _check_image_size(res, spp)
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "iso_path", "max_depth": MAX_DEPTH},
        "sensor": {
            "type": "perspective",
            "fov": fov,
            "to_world": look_at(origin, target),
            "film": {"type": "hdrfilm", "width": int(res), "height": int(res), "pixel_format": "rgba"},
            "sampler": {"type": "independent", "sample_count": int(spp)},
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
    _check_image_size(res, spp)
    values = scans.load("stent").values if volume is None else np.asarray(volume)
    d = _stage(res, spp, STENT_CAMERA_ORIGIN, STENT_CAMERA_TARGET, STENT_CAMERA_FOV)
    d["stent"] = {
        "type": "trilinear",
        "data": mi.TensorXf(np.ascontiguousarray(values, dtype=np.float32)),
        "iso": float(iso),
        "normals": "smooth",
        "to_world": stent_to_world(values.shape),
        "bsdf": {"type": "roughconductor", "material": "Au", "distribution": "ggx", "alpha": STENT_ALPHA},
    }
    return d


# --------------------------------------------------------------------------
# Contact sheet
# --------------------------------------------------------------------------

# A 5 x 7 pixel font for the tile labels, drawn for this package: rows top to
# bottom, '#' = ink. Upper case prints as lower case; anything else as a box.
_GLYPH_ROWS = {
    "a": "...../...../.###./....#/.####/#...#/.####",
    "b": "#..../#..../####./#...#/#...#/#...#/####.",
    "c": "...../...../.###./#..../#..../#..../.###.",
    "d": "....#/....#/.####/#...#/#...#/#...#/.####",
    "e": "...../...../.###./#...#/#####/#..../.###.",
    "f": "..##./.#.../####./.#.../.#.../.#.../.#...",
    "g": "...../.####/#...#/#...#/.####/....#/.###.",
    "h": "#..../#..../####./#...#/#...#/#...#/#...#",
    "i": "..#../...../.##../..#../..#../..#../.###.",
    "j": "...#./...../..##./...#./...#./#..#./.##..",
    "k": "#..../#..../#..#./#.#../##.../#.#../#..#.",
    "l": ".##../..#../..#../..#../..#../..#../.###.",
    "m": "...../...../##.#./#.#.#/#.#.#/#.#.#/#.#.#",
    "n": "...../...../####./#...#/#...#/#...#/#...#",
    "o": "...../...../.###./#...#/#...#/#...#/.###.",
    "p": "...../####./#...#/#...#/####./#..../#....",
    "q": "...../.####/#...#/#...#/.####/....#/....#",
    "r": "...../...../#.##./##..#/#..../#..../#....",
    "s": "...../...../.####/#..../.###./....#/####.",
    "t": ".#.../.#.../####./.#.../.#.../.#..#/..##.",
    "u": "...../...../#...#/#...#/#...#/#..##/.##.#",
    "v": "...../...../#...#/#...#/#...#/.#.#./..#..",
    "w": "...../...../#...#/#...#/#.#.#/#.#.#/.#.#.",
    "x": "...../...../#...#/.#.#./..#../.#.#./#...#",
    "y": "...../#...#/#...#/#...#/.####/....#/.###.",
    "z": "...../...../#####/...#./..#../.#.../#####",
    "0": ".###./#...#/#..##/#.#.#/##..#/#...#/.###.",
    "1": "..#../.##../..#../..#../..#../..#../.###.",
    "2": ".###./#...#/....#/...#./..#../.#.../#####",
    "3": "####./....#/....#/.###./....#/....#/####.",
    "4": "...#./..##./.#.#./#..#./#####/...#./...#.",
    "5": "#####/#..../####./....#/....#/#...#/.###.",
    "6": "..##./.#.../#..../####./#...#/#...#/.###.",
    "7": "#####/....#/...#./..#../.#.../.#.../.#...",
    "8": ".###./#...#/#...#/.###./#...#/#...#/.###.",
    "9": ".###./#...#/#...#/.####/....#/...#./.##..",
    ".": "...../...../...../...../...../.##../.##..",
    ",": "...../...../...../...../.##../..#../.#...",
    "=": "...../...../#####/...../#####/...../.....",
    "-": "...../...../...../#####/...../...../.....",
    "_": "...../...../...../...../...../...../#####",
    ":": "...../.##../.##../...../.##../.##../.....",
    " ": "...../...../...../...../...../...../.....",
}
_UNKNOWN_GLYPH = "#####/#...#/#...#/#...#/#...#/#...#/#####"
GLYPH_WIDTH, GLYPH_HEIGHT = 5, 7
#: Distance between the tops of two lines of text (before scaling).
LINE_HEIGHT = 9
_GLYPHS = {c: np.array([[ch == "#" for ch in row] for row in rows.split("/")]) for c, rows in _GLYPH_ROWS.items()}
_UNKNOWN = np.array([[ch == "#" for ch in row] for row in _UNKNOWN_GLYPH.split("/")])

LABEL_INK = (28, 28, 28)
LABEL_PAPER = (244, 244, 244)


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """Boolean ink mask of ``text`` in the built-in font, lines split at ``\\n``.

    Each character is 6 x 7 pixels (a blank column after the glyph), each
    further line starts 9 pixels lower, all times ``scale``.
    """
    if isinstance(scale, bool) or int(scale) != scale or scale < 1:
        raise ValueError(f"scale: expected a positive integer, got {scale!r}")
    lines = text.lower().split("\n")
    width = (GLYPH_WIDTH + 1) * max(len(line) for line in lines)
    mask = np.zeros((LINE_HEIGHT * (len(lines) - 1) + GLYPH_HEIGHT, width), bool)
    for row, line in enumerate(lines):
        for col, char in enumerate(line):
            y, x = row * LINE_HEIGHT, col * (GLYPH_WIDTH + 1)
            mask[y:y + GLYPH_HEIGHT, x:x + GLYPH_WIDTH] = _GLYPHS.get(char, _UNKNOWN)
    return np.kron(mask, np.ones((int(scale), int(scale)), bool)).astype(bool)


def label_scale(tile_width: int, labels: Iterable[str]) -> int:
    """Font scale for labels under tiles ``tile_width`` wide: the longest line and a margin
    of one scaled pixel either side fit (1x at least, 3x at most)."""
    longest = max((len(line) for t in labels for line in t.split("\n")), default=1)
    return int(max(1, min(3, tile_width // ((GLYPH_WIDTH + 1) * longest + 2))))


def label_band_height(scale: int, lines: int = 1) -> int:
    """Height of the label strip under each tile: ``lines`` of text and a margin of ``scale + 1`` above and below."""
    return (LINE_HEIGHT * (lines - 1) + GLYPH_HEIGHT) * scale + 2 * (scale + 1)


def contact_sheet(rows: Sequence[Sequence[tuple[np.ndarray | None, str]]]) -> np.ndarray:
    """Tiles on a grid, a label strip under each: ``rows[r][c] = (image, label)``.

    Images are ``(H, W, 3)`` uint8, all the same size; ``None`` leaves a blank
    tile. Tile ``(r, c)`` occupies rows ``r * (H + band) ... + H`` and columns
    ``c * W ... + W`` unchanged (``band`` = :func:`label_band_height` for the
    most lines a label has); its label is written into the strip below it,
    clipped to the tile.
    """
    images = [img for row in rows for img, _ in row if img is not None]
    if not images:
        raise ValueError("contact sheet: no images")
    h, w = images[0].shape[:2]
    for img in images:
        if img.shape != (h, w, 3) or img.dtype != np.uint8:
            raise ValueError(f"contact sheet: tiles must all be the same size, ({h}, {w}, 3) uint8; "
                             f"got {img.shape} {img.dtype}")
    labels = [label for row in rows for _, label in row]
    scale = label_scale(w, labels)
    band = label_band_height(scale, max(label.count("\n") + 1 for label in labels))
    n_cols = max(len(row) for row in rows)
    sheet = np.empty((len(rows) * (h + band), n_cols * w, 3), np.uint8)
    sheet[...] = LABEL_PAPER
    for r, row in enumerate(rows):
        for c, (img, label) in enumerate(row):
            y, x = r * (h + band), c * w
            if img is not None:
                sheet[y:y + h, x:x + w] = img
            ink = text_mask(label, scale)[:, : max(0, w - 2 * scale)]
            top, left = y + h + scale + 1, x + scale
            region = sheet[top:top + ink.shape[0], left:left + ink.shape[1]]
            region[ink] = LABEL_INK
    return sheet


def tile_label(arrangement: str, iso: float) -> str:
    """Label of a blob tile: the arrangement, then the iso value on a second line."""
    return f"{arrangement}\niso {iso:g}"


def write_contact_sheet(path: str | os.PathLike, pngs: Sequence[tuple[str, float, str | os.PathLike]]) -> Path:
    """Contact sheet of ``(arrangement, iso, png_path)`` images: a row per arrangement (in
    order of appearance), a column per iso value within it; written atomically as PNG."""
    from ..io.images import read_png
    from ..io.atomic import atomic_write_bytes

    rows: dict[str, list[tuple[np.ndarray, str]]] = {}
    for arrangement, iso, png in pngs:
        img = read_png(png)[..., :3]
        rows.setdefault(arrangement, []).append((np.ascontiguousarray(img), tile_label(arrangement, iso)))
    sheet = contact_sheet(list(rows.values()))
    bitmap = mi.Bitmap(sheet, pixel_format=mi.Bitmap.PixelFormat.RGB)
    bitmap.set_srgb_gamma(True)
    stream = mi.MemoryStream()
    bitmap.write(stream, mi.Bitmap.FileFormat.PNG)
    atomic_write_bytes(path, bytes(stream.raw_buffer()))
    return Path(path)


def write_scene_data(folder: str | os.PathLike, n: int = GRID_SIZE) -> list[Path]:
    """Write ``blobs_<arrangement>.npy`` for each arrangement into ``folder`` (atomically),
    and ``blobs_scattered.vtu`` (see :func:`scattered_blobs`; needs meshio and scipy)."""
    from ..io.atomic import atomic_path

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
    from ..tet.build import from_scattered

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
    ``contact_sheet.png`` of their PNGs. With ``scan`` the stent CT is rendered
    too (``ct_stent.exr`` + ``.png``) when visvis is installed; otherwise a
    :class:`DemoNote` warning names the install command. ``report(line)``
    hears about every file written.
    """
    from ..io.images import film_channels, write_outputs
    from ..scene import load_dict, render, render_metadata
    from ..plugins.base import iso_shapes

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
        sheet = write_contact_sheet(out / CONTACT_SHEET, tiles)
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
        description="Write the blob volumes that scenes/*.xml read.",
    )
    parser.add_argument("--write-data", metavar="DIR", required=True, help="folder for blobs_<arrangement>.npy")
    args = parser.parse_args(argv)
    for path in write_scene_data(args.write_data):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
