"""Mitsuba ``gridvolume`` entries that read this package's volumes (scene dicts).

Mitsuba's ``gridvolume`` reads only its own ``.vol`` files or a ``data``
tensor. So that a scan can be a medium's density (``heterogeneous``) exactly
where the isosurface of the same scan lies, :func:`convert_gridvolumes`
rewrites every ``gridvolume`` entry of a scene dict whose ``data`` is a numpy
array or a :class:`~mitsuba_trilinear.Volume`, or whose ``filename`` is one of
this package's formats (anything but ``.vol``), or that names a ``dataset``,
into a ``data`` tensor (one channel: a scalar volume) with a ``to_world``
that puts sample ``[k, j, i]`` where a ``trilinear`` shape with the same
source, ``placement`` and
``to_world`` puts it (the shape's sample box; Mitsuba's texel centres sit half
a voxel inside the grid's box, which this accounts for). The properties are
those of the shape (:mod:`mitsuba_trilinear.plugins.sources`); the
gridvolume's own (``filter_type``, ``wrap_mode``, ``raw``, ...) pass through.

Entries Mitsuba reads itself (a ``.vol`` ``filename``, a ``mi.TensorXf``
``data``) are left unchanged, with Mitsuba's placement.

XML scenes cannot hold a tensor: :func:`rewrite_xml_gridvolumes` writes such a
``filename``'s volume as a ``.vol`` file (for the time of the load) whose box
places it likewise, through Mitsuba's ``use_grid_bbox``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Callable, Mapping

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
        return gridvolume_entry(d, "gridvolume")
    out = dict(d)
    for key, value in d.items():
        if not isinstance(value, Mapping):
            continue
        if needs_conversion(value):
            out[key] = gridvolume_entry(value, f"gridvolume '{key}' ({where})")
        else:
            out[key] = convert_gridvolumes(value, f"{where}, entry '{key}'")
    return out


# --------------------------------------------------------------------------
# XML: a gridvolume ``filename`` in one of this package's formats
# --------------------------------------------------------------------------

#: XML tags of the properties a gridvolume rewrite reads.
_XML_TAGS = ("string", "integer", "float", "vector", "point")


def _xml_value(el: ET.Element, text: Callable[[str], str]):
    """The Python value of an XML property element (``$name`` substituted by ``text``)."""
    if el.tag in ("vector", "point"):
        if el.get("value") is not None:
            parts = text(el.get("value", "")).replace(",", " ").split()
        else:
            parts = [text(el.get(axis, "0")) for axis in "xyz"]
        return [float(p) for p in parts] if len(parts) != 1 else float(parts[0])
    value = text(el.get("value", ""))
    return {"integer": int, "float": float}.get(el.tag, str)(value)


def texel_box_volume(volume: Volume, placement: str, owner: str) -> Volume:
    """``volume`` with the spacing and offset that make :func:`~mitsuba_trilinear.io.formats.write_vol`
    store, as the ``.vol`` bounding box, the object-space box of Mitsuba's texels (half a voxel
    beyond the samples), so that a ``use_grid_bbox`` gridvolume puts its samples where a
    ``trilinear`` shape with this ``placement`` does. Axis-aligned placements only."""
    g = grid_to_object_matrix(volume, placement)
    linear = g[:3, :3]
    if not np.array_equal(linear, np.diag(np.diag(linear))):
        raise ValueError(f"{owner}: an oblique grid cannot be placed from XML (the .vol box is axis-aligned); "
                         "use placement 'unit', or give the volume as 'data' from Python")
    n = np.array(volume.resolution, dtype=np.float64)
    step = np.diag(linear)
    return Volume(volume.values, spacing=step * n / (n - 1), offset=g[:3, 3] - 0.5 * step, source=volume.source)


def rewrite_xml_gridvolumes(root: ET.Element, text: Callable[[str], str], folder: Path, out_dir: Path) -> bool:
    """Point every ``<volume type="gridvolume">`` of the tree whose ``filename`` is not a ``.vol``
    file, or that names a ``dataset``, at a ``.vol`` copy written into ``out_dir`` (valid while the scene loads), with
    ``use_grid_bbox`` placing it as the ``trilinear`` shape places the same file (its
    ``placement``, loader options and ``to_world``); return whether any changed.
    ``text`` substitutes ``$name`` parameters; relative names resolve against ``folder`` first."""
    from ..io.formats import write_vol

    changed = False
    for number, el in enumerate(root.iter("volume")):
        if text(el.get("type", "")) != "gridvolume":
            continue
        props = {child.get("name"): child for child in el if child.tag in _XML_TAGS}
        entry = {key: _xml_value(child, text) for key, child in props.items() if key in _OWN_KEYS}
        name = str(entry.get("filename", ""))
        if "dataset" not in entry and (not name or name.lower().endswith(".vol")):
            continue
        label = text(el.get("name") or el.get("id") or "")
        source = f"filename {name!r}" if name else f"dataset {entry['dataset']!r}"
        owner = f"gridvolume{' ' + repr(label) if label else ''} ({source})"
        if name:
            path = Path(name) if Path(name).is_absolute() else folder / name
            if not path.exists():
                path = Path(str(mi.file_resolver().resolve(name)))
            entry["filename"] = str(path)
        volume, placed = volume_from_props(entry, owner)
        placement = placement_from_props(entry, placed, owner)
        target = out_dir / f"gridvolume_{number}.vol"
        write_vol(target, texel_box_volume(volume, placement, owner))
        for key, child in props.items():
            if key in _OWN_KEYS:
                el.remove(child)
        # appended without whitespace, so that Mitsuba's line numbers stay right
        ET.SubElement(el, "string", {"name": "filename", "value": str(target)})
        ET.SubElement(el, "boolean", {"name": "use_grid_bbox", "value": "true"})
        changed = True
    return changed
