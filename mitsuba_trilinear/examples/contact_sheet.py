"""The demo's contact sheet: rendered images on a grid, each labelled in a strip below it.

Labels are drawn by matplotlib (extra ``data``; imported only when a label is
drawn) in DejaVu Sans, the font matplotlib ships, so a sheet looks the same
everywhere. Without labels (``labels=False``, for a machine without
matplotlib) the tiles sit edge to edge.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..io.atomic import atomic_write_bytes
from ..io.images import png_bytes, read_png

LABEL_INK = (28, 28, 28)
LABEL_PAPER = (244, 244, 244)
#: The labels' font: it ships with matplotlib, so no system font is looked up.
LABEL_FONT = "DejaVu Sans"
#: Text size range of the labels in pixels (an em); within it the longest line fills the tile's width.
LABEL_SIZES = (6.0, 16.0)
LINE_SPACING = 1.2
# matplotlib sizes text in points; at 72 dots per inch a point is a pixel
_DPI = 72


def _margin(size: float) -> int:
    """Space around a label's text, in pixels."""
    return max(1, round(size / 4))


def _canvas(width: int, height: int):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor="white")
    return figure, FigureCanvasAgg(figure)


def _text(figure, x: float, y: float, text: str, size: float):
    """``text`` with its top left corner at pixel ``(x, y)`` from the figure's top left."""
    width, height = figure.bbox.width, figure.bbox.height
    return figure.text(x / width, 1 - y / height, text, fontsize=size, family=LABEL_FONT, color="black",
                       ha="left", va="top", linespacing=LINE_SPACING)


def label_layout(tile_width: int, labels: Iterable[str]) -> tuple[float, int]:
    """``(text size, strip height)`` in pixels for ``labels`` under tiles ``tile_width`` wide.

    The size is the largest in :data:`LABEL_SIZES` at which every line fits the
    tile with its margin (the smallest, and lines clipped, on tiny tiles); the
    strip holds the tallest label and a margin above and below.
    """
    labels = list(labels) or [""]
    low, high = LABEL_SIZES
    figure, canvas = _canvas(max(1, tile_width), 100)
    renderer = canvas.get_renderer()

    def extent(size: float) -> tuple[float, float]:
        boxes = []
        for label in labels:
            text = _text(figure, 0, 0, label or " ", size)
            boxes.append(text.get_window_extent(renderer))
            text.remove()
        return max(b.width for b in boxes), max(b.height for b in boxes)

    width, _ = extent(high)
    # text width grows in proportion to its size (up to hinting, hence the floor)
    size = float(np.clip(math.floor(high * (tile_width - 2 * _margin(high)) / max(width, 1.0)), low, high))
    _, height = extent(size)
    return size, math.ceil(height) + 2 * _margin(size)


def draw_label(text: str, width: int, height: int, size: float) -> np.ndarray:
    """Coverage (0 = paper, 1 = ink) of ``text`` drawn in a ``(height, width)`` strip, a margin
    from its top left corner; what does not fit is cut off."""
    figure, canvas = _canvas(width, height)
    _text(figure, _margin(size), _margin(size), text, size)
    canvas.draw()
    grey = np.asarray(canvas.buffer_rgba())[:height, :width, 0]
    return 1.0 - grey.astype(np.float64) / 255.0


def contact_sheet(rows: Sequence[Sequence[tuple[np.ndarray | None, str]]], labels: bool = True) -> np.ndarray:
    """Tiles on a grid, each label in a strip under its tile: ``rows[r][c] = (image, label)``.

    Images are ``(H, W, 3)`` uint8, all the same size; ``None`` leaves a blank
    tile. Tile ``(r, c)`` occupies rows ``r * (H + band) ... + H`` and columns
    ``c * W ... + W`` unchanged, ``band`` being :func:`label_layout`'s strip
    height (0 with ``labels=False``: no labels, no matplotlib).
    """
    images = [img for row in rows for img, _ in row if img is not None]
    if not images:
        raise ValueError("contact sheet: no images")
    h, w = images[0].shape[:2]
    for img in images:
        if img.shape != (h, w, 3) or img.dtype != np.uint8:
            raise ValueError(f"contact sheet: tiles must all be the same size, ({h}, {w}, 3) uint8; "
                             f"got {img.shape} {img.dtype}")
    size, band = label_layout(w, [label for row in rows for _, label in row]) if labels else (0.0, 0)
    n_cols = max(len(row) for row in rows)
    sheet = np.empty((len(rows) * (h + band), n_cols * w, 3), np.uint8)
    sheet[...] = LABEL_PAPER
    paper, ink = np.array(LABEL_PAPER, np.float64), np.array(LABEL_INK, np.float64)
    for r, row in enumerate(rows):
        for c, (img, label) in enumerate(row):
            y, x = r * (h + band), c * w
            if img is not None:
                sheet[y:y + h, x:x + w] = img
            if band:
                cover = draw_label(label, w, band, size)[..., None]
                sheet[y + h:y + h + band, x:x + w] = np.round(paper + cover * (ink - paper)).astype(np.uint8)
    return sheet


def tile_label(arrangement: str, iso: float) -> str:
    """Label of a blob tile: the arrangement, then the iso value on a second line."""
    return f"{arrangement}\niso {iso:g}"


def write_contact_sheet(path: str | os.PathLike, pngs: Sequence[tuple[str, float, str | os.PathLike]],
                        labels: bool = True) -> Path:
    """Contact sheet of ``(arrangement, iso, png_path)`` images: a row per arrangement (in
    order of appearance), a column per iso value within it; written atomically as PNG."""
    rows: dict[str, list[tuple[np.ndarray, str]]] = {}
    for arrangement, iso, png in pngs:
        img = read_png(png)[..., :3]
        rows.setdefault(arrangement, []).append((np.ascontiguousarray(img), tile_label(arrangement, iso)))
    atomic_write_bytes(path, png_bytes(contact_sheet(list(rows.values()), labels)))
    return Path(path)
