"""Mitsuba ``gridvolume`` entries that read this package's volumes (scene dicts).

Mitsuba's ``gridvolume`` reads only its own ``.vol`` files or a ``data``
tensor. So that a scan can be a medium's density (``heterogeneous``) exactly
where the isosurface of the same scan lies, :func:`convert_gridvolumes`
rewrites every ``gridvolume`` entry of a scene dict whose ``data`` is a numpy
array or a :class:`~mitsuba_trilinear.Volume`, or whose ``filename`` is one of
this package's formats (anything but ``.vol``), or that names a ``dataset``,
into a ``data`` tensor with a ``to_world`` that puts sample ``[k, j, i]``
where a ``trilinear`` shape with the same source, ``placement`` and
``to_world`` puts it (the shape's sample box; Mitsuba's texel centres sit half
a voxel inside the grid's box, which this accounts for). The properties are
those of the shape (:mod:`mitsuba_trilinear.plugins.sources`); the
gridvolume's own (``filter_type``, ``wrap_mode``, ``raw``, ...) pass through.

Entries Mitsuba reads itself (a ``.vol`` ``filename``, a ``mi.TensorXf``
``data``) are left unchanged, with Mitsuba's placement.
"""

from __future__ import annotations

from typing import Any, Mapping

import mitsuba as mi
import numpy as np

from ..plugins.sources import LOADER_OPTIONS, grid_to_object_matrix, placement_from_props, volume_from_props
from ..volume import Volume

#: Keys this rewrite reads (and removes) besides ``to_world``.
_OWN_KEYS = frozenset({"filename", "data", "dataset", "placement", *LOADER_OPTIONS})


def needs_conversion(entry: Mapping) -> bool:
    """Is ``entry`` a ``gridvolume`` that Mitsuba cannot read as given (see the module notes)?"""
    if not isinstance(entry, Mapping) or entry.get("type") != "gridvolume":
        return False
    data, filename = entry.get("data"), entry.get("filename")
    if isinstance(data, (np.ndarray, Volume)) or "dataset" in entry:
        return True
    return isinstance(filename, str) and not filename.lower().endswith(".vol")


def texel_to_world(volume: Volume, placement: str, to_world: np.ndarray) -> np.ndarray:
    """4x4 ``to_world`` of a Mitsuba ``gridvolume`` over ``volume``'s samples that puts texel
    ``(i, j, k)`` (centred at ``((i + 0.5) / nx, ...)`` in Mitsuba's unit cube) where a
    ``trilinear`` shape with this ``placement`` and ``to_world`` puts sample ``(i, j, k)``."""
    nz, ny, nx = volume.shape
    unit_to_index = np.diag([nx, ny, nz, 1.0])
    unit_to_index[:3, 3] = -0.5
    return np.asarray(to_world, dtype=np.float64) @ grid_to_object_matrix(volume, placement) @ unit_to_index


def gridvolume_entry(entry: Mapping, owner: str = "gridvolume") -> dict:
    """``entry`` (a ``gridvolume`` dict, see :func:`needs_conversion`) as Mitsuba loads it."""
    data = entry.get("data")
    if isinstance(data, Volume):
        if "filename" in entry or "dataset" in entry:
            raise ValueError(f"{owner}: give exactly one of 'filename', 'data' or 'dataset' (got several)")
        volume, placed = data, True
    else:
        volume, placed = volume_from_props(entry, owner)
    placement = placement_from_props(entry, placed, owner)
    to_world = entry.get("to_world", mi.ScalarTransform4f())
    try:
        world = np.array(to_world.matrix, dtype=np.float64).reshape(4, 4)
    except (AttributeError, ValueError):
        raise ValueError(f"{owner}: 'to_world' must be a 4x4 transform, got {to_world!r}") from None
    values = np.ascontiguousarray(volume.values, dtype=np.float32)[..., None]  # [z, y, x, 1]
    out: dict[str, Any] = {k: v for k, v in entry.items() if k not in _OWN_KEYS}
    out["data"] = mi.TensorXf(values)
    out["to_world"] = mi.ScalarTransform4f(texel_to_world(volume, placement, world).astype(np.float32))
    return out


def convert_gridvolumes(d: Mapping, where: str = "scene") -> dict:
    """A copy of dict ``d`` with every nested ``gridvolume`` that needs it rewritten
    (:func:`gridvolume_entry`); nested dicts are copied shallowly, other values shared."""
    if needs_conversion(d):  # a lone gridvolume
        return gridvolume_entry(d, f"gridvolume ({where})")
    out = dict(d)
    for key, value in d.items():
        if not isinstance(value, Mapping):
            continue
        if needs_conversion(value):
            out[key] = gridvolume_entry(value, f"gridvolume '{key}' ({where})")
        else:
            out[key] = convert_gridvolumes(value, f"{where}, entry '{key}'")
    return out
