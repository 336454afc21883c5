"""Texture plugins (``colormap``: colour by a second field) and the scene loader's check
that a colormap texture's field overlaps the isosurface shape that uses it."""

from __future__ import annotations

import numpy as np

#: Plugin name -> (module, class) of each texture.
PLUGINS = {
    "colormap": (".textures.colormap", "ColormapTexture"),
}


def register_all(fresh) -> None:
    """Register the textures; ``fresh(module_name)`` imports a module for the active variant."""
    import mitsuba as mi

    for plugin, (module_name, class_name) in PLUGINS.items():
        cls = getattr(fresh(module_name), class_name)
        mi.register_texture(plugin, lambda props, cls=cls: cls(props))


def colormap_textures(obj) -> list:
    """The colormap textures that ``obj`` (a BSDF, ...) holds, at any depth, each once."""
    import mitsuba as mi

    found: dict[int, object] = {}
    for _, (_, _, node, _) in mi.traverse(obj).properties.items():
        if getattr(node, "IS_COLORMAP", False):
            found.setdefault(id(node), node)
    return list(found.values())


def _box(lo, hi) -> str:
    return "[" + ", ".join(f"{a:.4g}" for a in lo) + "] - [" + ", ".join(f"{b:.4g}" for b in hi) + "]"


def check_overlap(scene) -> None:
    """``ValueError`` for a colormap texture on an isosurface shape's BSDF whose field box
    (world space) does not overlap the shape's world bounding box: every hit would read
    the field's boundary (or ``nan_color``), which is never what was meant."""
    for shape in scene.shapes():
        if not getattr(shape, "IS_ISOSURFACE", False) or shape.bsdf() is None:
            continue
        box = shape.bbox()
        s_lo, s_hi = np.array(box.min, dtype=np.float64), np.array(box.max, dtype=np.float64)
        for texture in colormap_textures(shape.bsdf()):
            t_lo, t_hi = texture.world_box()
            # a margin of 1e-5 of the boxes' size: touching boxes overlap in float32
            tol = 1e-5 * max(float(np.max(s_hi - s_lo)), float(np.max(t_hi - t_lo)), 1e-30)
            if np.any(t_lo > s_hi + tol) or np.any(t_hi < s_lo - tol):
                raise ValueError(f"{texture.describe()} (field {texture.source}): its box {_box(t_lo, t_hi)} "
                                 f"does not overlap {shape.describe()}'s bounding box {_box(s_lo, s_hi)} (world "
                                 "space); check its 'placement' and 'to_world'")
