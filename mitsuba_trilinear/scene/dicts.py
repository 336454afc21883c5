"""Scene dicts with isosurface shapes: rewriting (see :mod:`.policy`) and :func:`load_dict`.

Besides the integrator policy, :func:`rewrite_dict` turns what
``mi.load_dict`` cannot take into what the shapes read: a ``trilinear``
shape's numpy ``data`` and Python objects (a
:class:`~mitsuba_trilinear.Volume` or :class:`~mitsuba_trilinear.VolumeSeries` as ``data``, a
:class:`~mitsuba_trilinear.TetMesh` as ``mesh``, or ``points`` / ``tets`` /
``values`` arrays) become reference tokens (:mod:`~mitsuba_trilinear.plugins.refs`).
``gridvolume`` entries that read this package's volumes become data tensors
(:mod:`.gridvolumes`), in every scene dict.
"""

from __future__ import annotations

from typing import Callable, Mapping

import mitsuba as mi
import numpy as np

from ..io.series import VolumeSeries
from ..plugins import register
from ..plugins.refs import object_reference
from ..plugins.textures import check_overlap
from ..tet.mesh import TetMesh, tet_mesh
from ..volume import Volume
from .gridvolumes import convert_gridvolumes
from .policy import ISO_INTEGRATORS, ISO_REPLACEMENTS, ISO_SHAPE_TYPES, integrator_name, is_ours, notice, refusal

#: Integrator plugins written in Python by Mitsuba itself; the plugin manager
#: does not know their kind until they are first instantiated.
_PYTHON_INTEGRATORS = frozenset(
    {"prb", "prb_basic", "prb_projective", "prbvolpath", "direct_projective", "volprim_rf_basic"}
)

#: Plugins that hold other objects (possibly isosurface shapes) as children.
_CONTAINERS = frozenset({"shapegroup"})


def _plugin_kind(name: str):
    try:
        return mi.PluginManager.instance().plugin_type(name)
    except Exception:
        return None


def _is_integrator_dict(key: str, value) -> bool:
    if not isinstance(value, Mapping) or not isinstance(value.get("type"), str):
        return False
    kind = value["type"]
    if kind in ISO_INTEGRATORS or kind in _PYTHON_INTEGRATORS or key == "integrator":
        return True
    return _plugin_kind(kind) == mi.ObjectType.Integrator


def _dict_has_iso(d: Mapping) -> bool:
    """Does the dict hold isosurface shapes: entries of their plugin types, or shape objects
    (already loaded) that say ``IS_ISOSURFACE``, also inside containers?"""
    for key, value in d.items():
        if key == "type":
            continue
        if isinstance(value, Mapping):
            kind = value.get("type")
            if kind in ISO_SHAPE_TYPES:
                return True
            if kind in _CONTAINERS and _dict_has_iso(value):
                return True
        elif getattr(value, "IS_ISOSURFACE", False):
            return True
    return False


def _grid_data(value: Mapping) -> Mapping:
    """A ``trilinear`` entry whose numpy ``data``, Volume or VolumeSeries becomes a reference."""
    data = value.get("data")
    # Properties cannot hold Python objects: a reference the shape resolves. Numpy samples go
    # so too, in their own type and uncopied (a property would hold them as a float32 tensor,
    # which the shape copies again); they are placed as plain data is.
    if isinstance(data, np.ndarray) and data.dtype.kind in "biuf":
        name, hold = "array_ref", True
    elif isinstance(data, (Volume, VolumeSeries)):
        name, hold = ("volume_ref" if isinstance(data, Volume) else "series_ref"), False
    else:
        return value
    out = {k: v for k, v in value.items() if k != "data"}
    out[name] = object_reference(data, hold=hold)
    return out


def _tet_mesh_reference(value: Mapping) -> Mapping:
    """A ``tetrahedral`` entry whose ``mesh`` (a TetMesh) or ``points``/``tets``/``values``
    arrays become a reference to one TetMesh."""
    out = dict(value)
    if isinstance(value.get("mesh"), TetMesh):
        out["mesh_ref"] = object_reference(out.pop("mesh"))
    elif any(k in value for k in ("points", "tets")) and not isinstance(value.get("values"), str):
        missing = [k for k in ("points", "tets", "values") if k not in value]
        if missing:
            raise ValueError(f"tetrahedral shape: give points, tets and values together (missing {', '.join(missing)})")
        mesh = tet_mesh(out.pop("points"), out.pop("tets"), out.pop("values"))
        out["mesh_ref"] = object_reference(mesh, hold=True)  # nothing else holds it
    return out


#: Shape plugin -> how its dict entry becomes loadable.
_CONVERT: dict[str, Callable[[Mapping], Mapping]] = {"trilinear": _grid_data, "tetrahedral": _tet_mesh_reference}


def _convert_shape_data(d: Mapping) -> dict:
    """A copy of ``d`` with its isosurface shape entries (also in containers) made loadable.

    ``mi.load_dict`` accepts Dr.Jit tensors but neither numpy arrays nor Python objects.
    """
    out = dict(d)
    for key, value in d.items():
        if not isinstance(value, Mapping):
            continue
        kind = value.get("type")
        if kind in _CONVERT:
            out[key] = _CONVERT[kind](value)
        elif kind in _CONTAINERS:
            out[key] = _convert_shape_data(value)
    return out


#: Texture plugins whose ``data`` may be a numpy array or a Volume, as a ``trilinear`` shape's.
_FIELD_TEXTURES = frozenset({"colormap"})


def _convert_textures(d: Mapping) -> Mapping:
    """``d`` with the ``data`` of its field textures (at any depth: in BSDFs, shapes,
    the scene) made loadable as :func:`_grid_data` does; ``d`` itself if none changed."""
    changed = {}
    for key, value in d.items():
        if not isinstance(value, Mapping):
            continue
        new = _convert_textures(value)
        if value.get("type") in _FIELD_TEXTURES:
            new = _grid_data(new)
        if new is not value:
            changed[key] = new
    return {**d, **changed} if changed else d


def _rewrite_integrator_dict(value: Mapping, where: str) -> dict:
    kind = value["type"]
    out = dict(value)
    if kind in ISO_REPLACEMENTS:
        out["type"] = ISO_REPLACEMENTS[kind]
        notice(kind, out["type"], where)
    elif kind not in ISO_INTEGRATORS:
        raise refusal(kind, where)
    for key, child in value.items():
        if key != "type" and _is_integrator_dict("", child):
            out[key] = _rewrite_integrator_dict(child, f"'{key}' nested in '{kind}'")
        elif isinstance(child, mi.Integrator) and not is_ours(child):
            raise refusal(integrator_name(child), f"'{key}' nested in '{kind}'")
    return out


def rewrite_dict(d: Mapping) -> tuple[dict, bool]:
    """Return a copy of a scene dict with its integrators made isosurface-aware, and whether it has isosurface shapes.

    Only the entries that change are copied; shape data become what
    ``mi.load_dict`` accepts (see the module notes). A lone shape dict only
    has its data converted.
    """
    if not isinstance(d, Mapping):
        raise TypeError(f"scene: expected a dict, got {type(d).__name__}")
    d = convert_gridvolumes(_convert_textures(d))
    if d.get("type") in _FIELD_TEXTURES:  # a lone texture
        return dict(_grid_data(d)), False
    if d.get("type") in ISO_SHAPE_TYPES:  # a lone shape: no integrator to look at
        return _convert_shape_data({"shape": d})["shape"], False
    if d.get("type") != "scene" or not _dict_has_iso(d):
        return dict(d), False
    out = _convert_shape_data(d)
    found = False
    for key, value in d.items():
        if key == "type":
            continue
        where = "" if key == "integrator" else f"scene entry '{key}'"
        if _is_integrator_dict(key, value):
            out[key] = _rewrite_integrator_dict(value, where)
            found = True
        elif isinstance(value, mi.Integrator):
            if not is_ours(value):
                raise refusal(integrator_name(value), where)
            found = True
    if not found:
        name = "integrator"
        while name in out:
            name += "_"
        out[name] = {"type": "iso_path"}
    return out, True


def load_dict(d: Mapping, **kwargs) -> mi.Scene:
    """``mi.load_dict`` for scene dicts with isosurface shapes (see :mod:`.policy`).

    ``kwargs`` go to ``mi.load_dict`` (e.g. ``parallel=False``).
    """
    register()
    scene_dict, _ = rewrite_dict(d)
    scene = mi.load_dict(scene_dict, **kwargs)
    if isinstance(scene, mi.Scene):
        check_overlap(scene)
    return scene
