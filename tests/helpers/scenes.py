"""A small scene around one isosurface shape, shared by the scene-parameter and time-series tests."""

from __future__ import annotations

import mitsuba as mi

import mitsuba_trilinear as mt


def blob_scene(shape: dict) -> mi.Scene:
    """``shape`` (as the scene entry ``blob``) under a constant sky, seen by a 24x24 camera, ``iso_path``."""
    return mt.load_dict({
        "type": "scene", "integrator": {"type": "iso_path", "max_depth": 3},
        "sensor": {"type": "perspective",
                   "to_world": mi.ScalarTransform4f().look_at([2.2, 1.6, 2.6], [0.5, 0.5, 0.5], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24}},
        "light": {"type": "constant"},
        "blob": shape,
    })
