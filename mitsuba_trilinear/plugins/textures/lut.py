"""Colour tables from matplotlib's colour maps, for the ``colormap`` texture.

No Mitsuba classes here: the table is plain numpy, so that it is built once per
texture and never re-imported with a new variant.
"""

from __future__ import annotations

import difflib

import numpy as np

#: The pip command that brings matplotlib for this texture.
PIP_COLORMAP = 'pip install "mitsuba-trilinear[colormap]"'


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """The sRGB transfer function undone (IEC 61966-2-1): matplotlib's colours are
    sRGB-encoded, Mitsuba's RGB values linear."""
    rgb = np.asarray(rgb, dtype=np.float64)
    return np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)


def colour_table(name: str, owner: str, raw: bool = False) -> np.ndarray:
    """The colour map ``name`` as an ``(N, 3)`` float64 table: entry ``k`` is the map's
    colour at ``k / (N - 1)`` (``N``: the map's own number of colours, at least 2), linear
    RGB unless ``raw``. Raises a one-line error naming ``owner``'s ``cmap`` for an unknown
    name and for a missing matplotlib."""
    try:
        import matplotlib
    except ImportError:
        raise ImportError(f"{owner}: 'cmap' needs matplotlib, which is not installed: {PIP_COLORMAP}") from None
    names = sorted(matplotlib.colormaps)
    if name not in matplotlib.colormaps:
        close = difflib.get_close_matches(name, names, n=3)
        hint = f"did you mean {', '.join(close)}? " if close else ""
        raise ValueError(f"{owner}: 'cmap' {name!r} is not a matplotlib colour map; {hint}"
                         f"e.g. viridis, magma, plasma, inferno, cividis, coolwarm, gray "
                         f"({len(names)} names in matplotlib.colormaps)")
    cmap = matplotlib.colormaps[name]
    size = max(int(cmap.N), 2)
    rgb = np.asarray(cmap(np.linspace(0.0, 1.0, size)), dtype=np.float64)[:, :3]
    return rgb if raw else srgb_to_linear(rgb)
