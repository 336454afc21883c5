"""Loading and rendering scenes that contain ``trilinear`` isosurface shapes.

Mitsuba's C++ integrators never call Python intersection code, so a scene
with a ``trilinear`` shape rendered by the built-in ``path``, ``direct`` or
``aov`` integrator would silently lack its isosurfaces. :func:`load_file` and
:func:`load_dict` therefore rewrite such scenes before Mitsuba loads them:

* a ``path`` / ``direct`` / ``aov`` integrator becomes ``iso_path`` /
  ``iso_direct`` / ``iso_aov`` with the same parameters (also integrators
  nested inside an ``aov``), and an :class:`IntegratorSubstitution` warning
  says so;
* a scene without an integrator gets ``iso_path``;
* any other integrator (``volpath``, ``prb``, ...) is refused with
  :class:`IsoIntegratorError`, since it cannot see isosurfaces.

Scenes without trilinear shapes are passed to Mitsuba unchanged.
:func:`render` refuses to render trilinear shapes with an integrator that is
not one of this package's.
"""

from __future__ import annotations

import os
import re
import warnings
import xml.etree.ElementTree as ET
import xml.parsers.expat
from pathlib import Path
from typing import Any, Mapping

import drjit as dr
import mitsuba as mi

from .shape import iso_shapes

#: Built-in integrators and the isosurface-aware integrator that replaces each.
ISO_REPLACEMENTS = {"path": "iso_path", "direct": "iso_direct", "aov": "iso_aov"}

#: This package's integrators (they see trilinear shapes).
ISO_INTEGRATORS = frozenset(ISO_REPLACEMENTS.values())

#: Integrator plugins written in Python by Mitsuba itself; the plugin manager
#: does not know their kind until they are first instantiated.
_PYTHON_INTEGRATORS = frozenset(
    {"prb", "prb_basic", "prb_projective", "prbvolpath", "direct_projective", "volprim_rf_basic"}
)

#: Plugins that hold other objects (possibly trilinear shapes) as children.
_CONTAINERS = frozenset({"shapegroup"})

SHAPE_TYPE = "trilinear"


class IntegratorSubstitution(UserWarning):
    """A built-in integrator was replaced by its isosurface-aware counterpart."""


class IsoIntegratorError(ValueError):
    """The scene has trilinear shapes and an integrator that cannot see them."""


class SceneFileError(ValueError):
    """A scene file is missing, not well-formed XML, or not a Mitsuba scene."""


def _refusal(kind: str, where: str = "") -> IsoIntegratorError:
    place = f" ({where})" if where else ""
    return IsoIntegratorError(
        f"integrator {kind!r}{place} cannot see trilinear isosurfaces (only this package's "
        "integrators can); use 'path', 'direct' or 'aov', which are replaced by "
        f"{', '.join(ISO_REPLACEMENTS.values())}, or one of those directly"
    )


def _notice(old: str, new: str, where: str = "") -> None:
    place = f" ({where})" if where else ""
    warnings.warn(
        f"integrator '{old}'{place} replaced by '{new}' with the same parameters, "
        f"because Mitsuba's '{old}' cannot see trilinear isosurfaces",
        IntegratorSubstitution,
        stacklevel=2,
    )


def _register() -> None:
    from . import register

    register()


# --------------------------------------------------------------------------
# XML scenes
# --------------------------------------------------------------------------

_PARAM = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")


def _substitute(text: str, values: Mapping[str, str]) -> str:
    """Replace ``$name`` by ``values[name]`` where known (as Mitsuba does for attributes)."""
    return _PARAM.sub(lambda m: values.get(m.group(1), m.group(0)), text)


def _read_scene_file(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SceneFileError(f"{path}: no such scene file") from None
    except IsADirectoryError:
        raise SceneFileError(f"{path}: is a directory, expected a scene file") from None
    except OSError as exc:
        raise SceneFileError(f"{path}: cannot read ({exc.strerror or exc})") from None


class _RootFound(Exception):
    pass


def _root_line(text: bytes | str) -> int:
    """Line on which the root element starts (1 if it cannot be told)."""
    parser = xml.parsers.expat.ParserCreate()
    line = [1]

    def start(name, attrs):
        line[0] = parser.CurrentLineNumber
        raise _RootFound

    parser.StartElementHandler = start
    try:
        parser.Parse(text, True)
    except (_RootFound, xml.parsers.expat.ExpatError):
        pass
    return line[0]


def _parse_xml(text: bytes | str, label: str) -> tuple[ET.Element, int]:
    """Parse XML keeping comments; also return the line on which the root element starts."""
    parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True, insert_pis=True))
    try:
        parser.feed(text)
        root = parser.close()
    except ET.ParseError as exc:
        raise SceneFileError(f"{label}: not well-formed XML ({exc})") from None
    return root, _root_line(text)


def _defaults(root: ET.Element) -> dict[str, str]:
    return {
        el.get("name"): el.get("value", "")
        for el in root.iter("default")
        if el.get("name") is not None
    }


def _type_of(el: ET.Element, values: Mapping[str, str]) -> str:
    return _substitute(el.get("type", ""), values)


def _includes(root: ET.Element, values: Mapping[str, str], folder: Path, resolver_dirs) -> list[Path]:
    found = []
    for el in root.iter("include"):
        name = _substitute(el.get("filename", ""), values)
        if not name:
            continue
        candidates = [Path(name)] if Path(name).is_absolute() else [folder / name] + [
            Path(d) / name for d in resolver_dirs
        ]
        for candidate in candidates:
            if candidate.is_file():
                found.append(candidate)
                break
    return found


def _scan_xml(root, values, folder, resolver_dirs, seen) -> tuple[bool, list[tuple[str, Path]]]:
    """Does the tree (with its includes) hold trilinear shapes? Integrators found in includes."""
    has_iso = any(_type_of(el, values) == SHAPE_TYPE for el in root.iter("shape"))
    included_integrators: list[tuple[str, Path]] = []
    for inc in _includes(root, values, folder, resolver_dirs):
        key = inc.resolve()
        if key in seen:
            continue
        seen.add(key)
        try:
            sub, _ = _parse_xml(_read_scene_file(inc), str(inc))
        except SceneFileError:
            continue  # Mitsuba reports it when it loads the include
        sub_values = {**_defaults(sub), **values}
        included_integrators += [(_type_of(el, sub_values), inc) for el in sub.iter("integrator")]
        sub_iso, sub_integrators = _scan_xml(sub, sub_values, inc.parent, resolver_dirs, seen)
        has_iso |= sub_iso
        included_integrators += sub_integrators
    return has_iso, included_integrators


def _rewrite_integrator(el: ET.Element, values: Mapping[str, str], where: str) -> None:
    kind = _type_of(el, values)
    if kind in ISO_REPLACEMENTS:
        el.set("type", ISO_REPLACEMENTS[kind])
        _notice(kind, ISO_REPLACEMENTS[kind], where)
    elif kind not in ISO_INTEGRATORS:
        raise _refusal(kind, where)
    for child in el.findall("integrator"):
        _rewrite_integrator(child, values, f"nested in '{kind}'")


def _referenced(root: ET.Element) -> set[str]:
    """Names of the ``$name`` parameters that attributes of the tree refer to."""
    used = set()
    for el in root.iter():
        for value in el.attrib.values():
            used.update(_PARAM.findall(value))
    return used


def rewrite_xml(root: ET.Element, params: Mapping[str, Any], folder: Path, where: str = "") -> bool:
    """Rewrite the integrators of a parsed scene in place; return whether it has trilinear shapes.

    ``params`` are the ``-D``-style parameters; ``folder`` is where relative
    ``<include>`` file names are looked up first.
    """
    if root.tag != "scene":
        return False
    values = {**_defaults(root), **_param_strings(params)}
    resolver_dirs = [str(d) for d in mi.file_resolver()]
    has_iso, included = _scan_xml(root, values, folder, resolver_dirs, set())
    if not has_iso:
        return False
    for kind, inc in included:
        if kind not in ISO_INTEGRATORS:
            raise IsoIntegratorError(
                f"integrator {kind!r} is defined in the included file {inc}, which cannot be "
                "rewritten for trilinear isosurfaces; move the integrator into the main scene "
                f"file or use one of {', '.join(sorted(ISO_INTEGRATORS))} there"
            )
    integrators = root.findall("integrator")
    for el in integrators:
        _rewrite_integrator(el, values, where)
    if not integrators and not included:
        # appended last, so the line numbers in Mitsuba's messages stay right
        root.append(ET.Element("integrator", {"type": "iso_path"}))
    return True


_TRACEBACK = re.compile(r"Traceback \(most recent call last\):\n(?:[ \t]+[^\n]*\n)*")


def _mitsuba_message(exc: BaseException, path: Path) -> str:
    """Mitsuba's error text naming the scene file, without embedded Python tracebacks."""
    text = _TRACEBACK.sub("", str(exc))
    text = text.replace("Error while loading string", f'Error while loading "{path}"')
    text = text.replace("At string (", f'At "{path}" (')
    return text


def _to_xml_text(root: ET.Element, root_line: int) -> str:
    # blank lines in place of the prolog keep Mitsuba's line numbers right
    return "\n" * (root_line - 1) + ET.tostring(root, encoding="unicode")


def _prepare_xml(root: ET.Element, params: dict, folder: Path) -> tuple[bool, dict]:
    before = _referenced(root)
    has_iso = rewrite_xml(root, params, folder)
    if has_iso:
        # a parameter used only as a rewritten integrator type is now unused,
        # which Mitsuba would report; parameters unused from the start stay
        dropped = before - _referenced(root)
        params = {k: v for k, v in params.items() if k not in dropped}
    return has_iso, params


def _param_string(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _param_strings(params: Mapping[str, Any]) -> dict[str, str]:
    return {k: _param_string(v) for k, v in params.items()}


def load_file(path: str | os.PathLike, **params) -> mi.Scene:
    """Load a Mitsuba XML scene, making its trilinear shapes renderable.

    ``params`` replace the scene's ``<default>`` values (``$name``), like
    ``mitsuba -D name=value``. Relative file names resolve against the scene
    file's folder. A scene without trilinear shapes goes to ``mi.load_file``
    unchanged.
    """
    _register()
    path = Path(path)
    root, root_line = _parse_xml(_read_scene_file(path), str(path))
    folder = path.resolve().parent
    has_iso, params = _prepare_xml(root, dict(params), folder)
    params = _param_strings(params)
    try:
        if not has_iso:
            return mi.load_file(str(path), **params)
        resolver = mi.file_resolver()
        saved = list(resolver)
        resolver.prepend(str(folder))
        try:
            return mi.load_string(_to_xml_text(root, root_line), **params)
        finally:
            resolver.clear()
            for entry in saved:
                resolver.append(str(entry))
    except RuntimeError as exc:
        raise RuntimeError(_mitsuba_message(exc, path)) from exc


def load_string(text: str, **params) -> mi.Scene:
    """Like :func:`load_file` for an XML string (relative file names use Mitsuba's resolver)."""
    _register()
    root, root_line = _parse_xml(text, "scene string")
    has_iso, params = _prepare_xml(root, dict(params), Path.cwd())
    if has_iso:
        text = _to_xml_text(root, root_line)
    return mi.load_string(text, **_param_strings(params))


# --------------------------------------------------------------------------
# Dictionary scenes
# --------------------------------------------------------------------------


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


def _is_ours(obj) -> bool:
    return type(obj).__module__.startswith(__package__ + ".integrators")


def _is_iso_shape_object(obj) -> bool:
    return type(obj).__module__.startswith(__package__ + ".shape")


def _dict_has_iso(d: Mapping) -> bool:
    for key, value in d.items():
        if key == "type":
            continue
        if isinstance(value, Mapping):
            kind = value.get("type")
            if kind == SHAPE_TYPE:
                return True
            if kind in _CONTAINERS and _dict_has_iso(value):
                return True
        elif _is_iso_shape_object(value):
            return True
    return False


def _convert_shape_data(d: Mapping) -> dict:
    """Copies of the trilinear shape entries whose ``data`` is a numpy array, as a TensorXf.

    ``mi.load_dict`` accepts Dr.Jit tensors but not numpy arrays.
    """
    import numpy as np

    out = dict(d)
    for key, value in d.items():
        if not isinstance(value, Mapping):
            continue
        kind = value.get("type")
        data = value.get("data")
        if kind == SHAPE_TYPE and isinstance(data, np.ndarray) and data.dtype.kind in "biuf":
            out[key] = {**value, "data": mi.TensorXf(np.ascontiguousarray(data, dtype=np.float32))}
        elif kind in _CONTAINERS:
            out[key] = _convert_shape_data(value)
    return out


def _rewrite_integrator_dict(value: Mapping, where: str) -> dict:
    kind = value["type"]
    out = dict(value)
    if kind in ISO_REPLACEMENTS:
        out["type"] = ISO_REPLACEMENTS[kind]
        _notice(kind, out["type"], where)
    elif kind not in ISO_INTEGRATORS:
        raise _refusal(kind, where)
    for key, child in value.items():
        if key != "type" and _is_integrator_dict("", child):
            out[key] = _rewrite_integrator_dict(child, f"'{key}' nested in '{kind}'")
        elif isinstance(child, mi.Integrator) and not _is_ours(child):
            raise _refusal(integrator_name(child), f"'{key}' nested in '{kind}'")
    return out


def rewrite_dict(d: Mapping) -> tuple[dict, bool]:
    """Return a copy of a scene dict with its integrators made isosurface-aware, and whether it has trilinear shapes.

    Only the entries that change are copied; numpy ``data`` of trilinear
    shapes becomes a ``mi.TensorXf`` (which ``mi.load_dict`` accepts).
    """
    if not isinstance(d, Mapping):
        raise TypeError(f"scene: expected a dict, got {type(d).__name__}")
    if d.get("type") == SHAPE_TYPE:  # a lone shape: no integrator to look at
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
            if not _is_ours(value):
                raise _refusal(integrator_name(value), where)
            found = True
    if not found:
        name = "integrator"
        while name in out:
            name += "_"
        out[name] = {"type": "iso_path"}
    return out, True


def load_dict(d: Mapping, **kwargs) -> mi.Scene:
    """``mi.load_dict`` for scene dicts with trilinear shapes (see the module notes).

    ``kwargs`` go to ``mi.load_dict`` (e.g. ``parallel=False``).
    """
    _register()
    scene_dict, _ = rewrite_dict(d)
    return mi.load_dict(scene_dict, **kwargs)


# --------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------


def integrator_name(integrator) -> str:
    """Plugin name of one of this package's integrators, else Mitsuba's class name."""
    if integrator is None:
        return "none"
    if _is_ours(integrator):
        from .integrators import PLUGINS

        for plugin, (_, class_name) in PLUGINS.items():
            if type(integrator).__name__ == class_name:
                return plugin
        return type(integrator).__name__
    try:
        return integrator.class_name()
    except Exception:
        return type(integrator).__name__


def iso_metadata(scene: mi.Scene) -> dict[str, str]:
    """Strings describing the scene's trilinear shapes, for image metadata.

    ``iso``, ``method``, ``normals`` and ``inside`` are comma-separated, one
    entry per shape; ``iso_shapes`` names the shapes. Empty without shapes.
    """
    shapes = iso_shapes(scene)
    if not shapes:
        return {}

    def join(values) -> str:
        return ", ".join(str(v) for v in values)

    return {
        "iso_shapes": join(getattr(s, "shape_id", s.id()) for s in shapes),
        "iso": join(f"{s.iso:g}" for s in shapes),
        "method": join(getattr(s.isosurface, "method", "") for s in shapes),
        "normals": join(getattr(s.isosurface, "options", {}).get("normals", "") for s in shapes),
        "inside": join(getattr(s, "inside", "") for s in shapes),
    }


def render_metadata(scene: mi.Scene, spp: int, seconds: float, /, **extra) -> dict[str, str]:
    """Image metadata of a finished render: ``extra`` (e.g. ``scene=...``), spp, time, versions, shapes."""
    from . import __version__

    return {
        **{k: _param_string(v) for k, v in extra.items()},
        "spp": str(spp),
        "render_time_s": f"{seconds:.3f}",
        "integrator": integrator_name(scene.integrator()),
        "variant": mi.variant(),
        "mitsuba_trilinear_version": __version__,
        "mitsuba_version": mi.__version__,
        **iso_metadata(scene),
    }


def check_renderable(scene: mi.Scene) -> None:
    """Raise :class:`IsoIntegratorError` if trilinear shapes meet an integrator that cannot see them."""
    if not isinstance(scene, mi.Scene):
        raise TypeError(f"scene: expected a mitsuba Scene, got {type(scene).__name__}")
    if not iso_shapes(scene):
        return
    integrator = scene.integrator()
    if integrator is None or not _is_ours(integrator):
        raise _refusal(integrator_name(integrator))


def render(scene: mi.Scene, spp: int | None = None, seed: int = 0, sensor: int | mi.Sensor = 0) -> mi.TensorXf:
    """Render ``scene`` with its own integrator; refuse one that cannot see its isosurfaces.

    ``spp=None`` keeps the sensor's sample count.
    """
    _register()
    check_renderable(scene)
    if spp is not None and (isinstance(spp, bool) or int(spp) != spp or int(spp) < 1):
        raise ValueError(f"spp: expected a positive integer, got {spp!r}")
    if isinstance(sensor, int) and not 0 <= sensor < len(scene.sensors()):
        raise ValueError(f"sensor: index {sensor} out of range; the scene has {len(scene.sensors())} sensor(s)")
    image = mi.render(scene, spp=0 if spp is None else int(spp), seed=int(seed), sensor=sensor)
    dr.eval(image)  # render now, not at the first use of the result
    dr.sync_thread()
    return image
