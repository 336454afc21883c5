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
:func:`load_file_with` also edits the file before loading: the film size,
and AOV channels (the integrator wrapped in ``iso_aov``).

:func:`render` refuses to render trilinear shapes with an integrator that is
not one of this package's. It is one ``mi.render`` call;
:func:`render_passes` renders the samples in equal passes (progress,
Ctrl-C keeps the passes done) and :func:`render_image` returns the result as
an :class:`~mitsuba_trilinear.io.images.Image` with metadata (what the command
line writes; it shows itself in Jupyter).
"""

from __future__ import annotations

import os
import re
import sys
import time
import warnings
import xml.etree.ElementTree as ET
import xml.parsers.expat
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence, TextIO

import drjit as dr
import mitsuba as mi
import numpy as np

from ..plugins.base import iso_shapes
from ..plugins.refs import object_reference
from ..volume import Volume

if TYPE_CHECKING:
    from ..io.images import Image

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
TET_SHAPE_TYPE = "tetrahedral"
#: Shape plugins that only this package's integrators can see.
ISO_SHAPE_TYPES = frozenset({SHAPE_TYPE, TET_SHAPE_TYPE})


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
    from .. import register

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
    has_iso = any(_type_of(el, values) in ISO_SHAPE_TYPES for el in root.iter("shape"))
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


def _prepare_xml(root: ET.Element, params: dict, folder: Path, edits: Sequence[_Edit] = ()) -> tuple[bool, dict]:
    """Rewrite the integrators, then apply ``edits``; return whether the tree changed, and the parameters to pass."""
    before = _referenced(root)
    changed = rewrite_xml(root, params, folder)
    if edits:
        values = {**_defaults(root), **_param_strings(params)}
        included = root.tag == "scene" and bool(_includes(root, values, folder, [str(d) for d in mi.file_resolver()]))
        for edit in edits:
            edit(root, values, included)
        changed = True
    if changed:
        # a parameter used only where the rewrite replaced a value (an
        # integrator type, a film size) is now unused, which Mitsuba would
        # report; parameters unused from the start stay
        dropped = before - _referenced(root)
        params = {k: v for k, v in params.items() if k not in dropped}
    return changed, params


#: An XML edit: ``edit(root, values, has_includes)`` changes the tree in place or raises ``SceneFileError``.
_Edit = Callable[[ET.Element, Mapping[str, str], bool], None]


def _film_size_edit(width: int, height: int, label: str) -> _Edit:
    def edit(root: ET.Element, values: Mapping[str, str], included: bool) -> None:
        sensor = root.find("sensor")
        if sensor is None:
            why = "it may be in an included file" if included else "Mitsuba's default sensor cannot be resized"
            raise SceneFileError(f"{label}: cannot set the film size: the scene file has no <sensor> ({why})")
        film = sensor.find("film")
        if film is None:
            raise SceneFileError(f"{label}: cannot set the film size: the first <sensor> has no <film> element")
        for name, value in (("width", width), ("height", height)):
            found = [el for el in film.findall("integer") if el.get("name") == name]
            if not found:  # appended without whitespace, so Mitsuba's line numbers stay right
                found = [ET.SubElement(film, "integer", {"name": name})]
            for el in found:
                el.set("value", str(value))

    return edit


#: ``aovs`` entries that are not ``iso_aov`` types: name -> type.
AOV_ALIASES = {"normal": "sh_normal"}


def aov_spec(aovs: str | Sequence[str]) -> str:
    """An ``iso_aov`` ``aovs`` string for entries ``TYPE`` or ``NAME:TYPE`` (``"depth,normal"``).

    A bare ``TYPE`` names its channels after itself (``depth.T``);
    ``normal`` means the shading normal (``normal.X/Y/Z``). Raises
    ``ValueError`` naming a bad entry.
    """
    from ..plugins.integrators.iso_aov import AOV_TYPES

    entries = [e.strip() for e in aovs.split(",")] if isinstance(aovs, str) else [str(e).strip() for e in aovs]
    entries = [e for e in entries if e]
    if not entries:
        raise ValueError("aovs: expected a comma-separated list such as 'depth,normal,cell'")
    known = [*AOV_TYPES, *AOV_ALIASES]
    pairs: list[str] = []
    seen: set[str] = set()
    for entry in entries:
        name, _, kind = entry.rpartition(":")
        name = name or kind
        kind = AOV_ALIASES.get(kind, kind)
        if kind not in AOV_TYPES:
            raise ValueError(f"aovs: unknown AOV {entry!r}; known: {', '.join(known)}")
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise ValueError(f"aovs: {entry!r}: the channel name must be letters, digits and '_'")
        if name in seen:
            raise ValueError(f"aovs: the name {name!r} is used twice")
        seen.add(name)
        pairs.append(f"{name}:{kind}")
    return ",".join(pairs)


def _aovs_edit(spec: str, label: str) -> _Edit:
    def edit(root: ET.Element, values: Mapping[str, str], included: bool) -> None:
        integrators = root.findall("integrator")
        if not integrators:
            if included:
                raise SceneFileError(f"{label}: cannot add AOVs: the scene file has no <integrator> (it may be in an included file)")
            # Mitsuba's default integrator, made explicit so that it can be wrapped
            integrators = [ET.SubElement(root, "integrator", {"type": "path"})]
        el = integrators[0]
        if _type_of(el, values) == "iso_aov":
            strings = [s for s in el.findall("string") if s.get("name") == "aovs"]
            if strings:
                old = strings[0].get("value", "")
                strings[0].set("value", f"{old},{spec}" if old.strip() else spec)
            else:
                el.insert(0, ET.Element("string", {"name": "aovs", "value": spec}))
            return
        # the existing integrator becomes the one nested in a new iso_aov, in
        # its place and on its line
        wrapper = ET.Element("integrator", {"type": "iso_aov"})
        wrapper.tail, el.tail = el.tail, None
        wrapper.append(ET.Element("string", {"name": "aovs", "value": spec}))
        root.insert(list(root).index(el), wrapper)
        root.remove(el)
        wrapper.append(el)

    return edit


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
    return load_file_with(path, params)


def load_file_with(
    path: str | os.PathLike,
    params: Mapping[str, Any] | None = None,
    *,
    film_size: tuple[int, int] | None = None,
    aovs: str | Sequence[str] | None = None,
) -> mi.Scene:
    """:func:`load_file` with the scene file edited before loading.

    ``film_size=(width, height)`` sets the first sensor's film size.
    ``aovs`` (see :func:`aov_spec`) adds AOV channels: the scene's
    integrator becomes the nested integrator of an ``iso_aov``, or, if it
    is one already, gets the entries added to its ``aovs``. Both raise
    :class:`SceneFileError` when the element to edit is in an included
    file or missing. ``params`` are given separately from these so that
    scene parameters may have any name.
    """
    _register()
    path = Path(path)
    edits: list[_Edit] = []
    if film_size is not None:
        width, height = (int(v) for v in film_size)
        if width < 1 or height < 1:
            raise ValueError(f"film_size: expected positive (width, height), got {tuple(film_size)}")
        edits.append(_film_size_edit(width, height, str(path)))
    if aovs is not None:
        edits.append(_aovs_edit(aov_spec(aovs), str(path)))
    root, root_line = _parse_xml(_read_scene_file(path), str(path))
    folder = path.resolve().parent
    changed, params = _prepare_xml(root, dict(params or {}), folder, edits)
    params = _param_strings(params)
    try:
        if not changed:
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
    return isinstance(getattr(type(obj), "PLUGIN", None), str)


def _is_iso_shape_object(obj) -> bool:
    return getattr(obj, "IS_ISOSURFACE", False)


def _dict_has_iso(d: Mapping) -> bool:
    for key, value in d.items():
        if key == "type":
            continue
        if isinstance(value, Mapping):
            kind = value.get("type")
            if kind in ISO_SHAPE_TYPES:
                return True
            if kind in _CONTAINERS and _dict_has_iso(value):
                return True
        elif _is_iso_shape_object(value):
            return True
    return False


def _convert_shape_data(d: Mapping) -> dict:
    """Copies of the trilinear shape entries whose ``data`` is a numpy array (as a TensorXf)
    or a Volume (as a reference to it).

    ``mi.load_dict`` accepts Dr.Jit tensors but neither numpy arrays nor Python objects.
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
        elif kind == SHAPE_TYPE and isinstance(data, Volume):
            # Properties cannot hold Python objects: pass a reference the shape resolves
            out[key] = {k: v for k, v in value.items() if k != "data"}
            out[key]["volume_ref"] = object_reference(data)
        elif kind == TET_SHAPE_TYPE:
            out[key] = _tet_mesh_reference(value)
        elif kind in _CONTAINERS:
            out[key] = _convert_shape_data(value)
    return out


def _tet_mesh_reference(value: Mapping) -> dict:
    """A tetrahedral shape entry whose ``mesh`` (a TetMesh) or ``points``/``tets``/``values``
    arrays become a reference to one TetMesh."""
    from ..tet.mesh import TetMesh, tet_mesh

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
        return type(integrator).PLUGIN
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
    from .. import __version__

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


def _render_arguments(scene: mi.Scene, spp, seed, sensor) -> mi.Sensor:
    """Validate what :func:`render` and :func:`render_passes` are given; return the sensor."""
    _register()
    check_renderable(scene)
    if spp is not None and (isinstance(spp, bool) or int(spp) != spp or int(spp) < 1):
        raise ValueError(f"spp: expected a positive integer, got {spp!r}")
    if isinstance(seed, bool) or int(seed) != seed or not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed: expected an integer in [0, 2**32), got {seed!r}")
    if isinstance(sensor, mi.Sensor):
        return sensor
    if not isinstance(sensor, int) or not 0 <= sensor < len(scene.sensors()):
        raise ValueError(f"sensor: index {sensor} out of range; the scene has {len(scene.sensors())} sensor(s)")
    return scene.sensors()[sensor]


def _render_once(scene: mi.Scene, spp: int, seed: int, sensor: mi.Sensor) -> mi.TensorXf:
    try:
        image = mi.render(scene, spp=spp, seed=seed, sensor=sensor)
        dr.eval(image)  # render now, not at the first use of the result
        dr.sync_thread()
    except Exception as exc:
        # Ctrl-C while Python integrator code runs inside mi.render reaches
        # us wrapped by drjit.custom as a RuntimeError
        if _caused_by_interrupt(exc):
            raise KeyboardInterrupt from None
        raise
    return image


def _caused_by_interrupt(exc: BaseException) -> bool:
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def render(scene: mi.Scene, spp: int | None = None, seed: int = 0, sensor: int | mi.Sensor = 0) -> mi.TensorXf:
    """Render ``scene`` with its own integrator; refuse one that cannot see its isosurfaces.

    ``spp=None`` keeps the sensor's sample count. One ``mi.render`` call;
    :func:`render_passes` splits a render to report progress.
    """
    chosen = _render_arguments(scene, spp, seed, sensor)
    return _render_once(scene, 0 if spp is None else int(spp), int(seed), chosen)


#: A render is split into at least this many passes (fewer only if spp is smaller).
MIN_PASSES = 16

#: Seed stride between passes (odd, so distinct for 2**32 passes; pass 0 uses the seed itself).
_SEED_STRIDE = 0x9E3779B9


class SinglePassNote(UserWarning):
    """A render could not be split into passes (its sampler constrains sample counts)."""


def plan_passes(spp: int, independent: bool = True) -> tuple[int, int]:
    """``(samples per pass, passes)`` for ``spp`` samples per pixel.

    For the ``independent`` sampler: the largest pass size dividing ``spp``
    that gives at least ``min(spp, MIN_PASSES)`` passes. Passes are all the
    same size because each new sample count compiles new kernels. Other
    samplers (stratified, multijitter, ...) tie their sample pattern to the
    total count, so they render in one pass.
    """
    if isinstance(spp, bool) or int(spp) != spp or spp < 1:
        raise ValueError(f"spp: expected a positive integer, got {spp!r}")
    spp = int(spp)
    if not independent:
        return spp, 1
    passes = min(spp, MIN_PASSES)
    while spp % passes:
        passes += 1
    return spp // passes, passes


@dataclass(frozen=True)
class RenderProgress:
    """What :func:`render_passes` reports before the first pass and after each one."""

    passes_done: int
    passes: int
    spp_done: int
    spp: int
    elapsed_s: float
    #: Seconds left, from the passes after the first (which includes JIT
    #: compilation); ``None`` until such a pass is done.
    eta_s: float | None


@dataclass(frozen=True)
class PassesResult:
    """The mean of the passes :func:`render_passes` completed."""

    #: ``(height, width, channels)`` float32: every channel the film develops, AOVs included.
    image: np.ndarray
    names: list[str]
    spp: int
    passes: int
    seconds: float
    #: True when a ``KeyboardInterrupt`` stopped the render early (``keep_partial=True``).
    interrupted: bool = False


def render_passes(
    scene: mi.Scene,
    spp: int | None = None,
    seed: int = 0,
    sensor: int | mi.Sensor = 0,
    progress: Callable[[RenderProgress], None] | None = None,
    keep_partial: bool = False,
) -> PassesResult:
    """Render ``spp`` samples per pixel as equal passes (see :func:`plan_passes`) and average them.

    Pass ``i`` uses its own seed, derived from ``seed`` (pass 0 uses ``seed``
    itself). ``progress`` is called before the first pass and after each.
    A ``KeyboardInterrupt`` propagates, unless ``keep_partial`` is set and a
    pass is done: then the mean of the finished passes comes back with
    ``interrupted=True``. The sensor's sample count is restored afterwards.
    Refuses what :func:`render` refuses.
    """
    chosen = _render_arguments(scene, spp, seed, sensor)
    sampler = chosen.sampler()
    saved_count = sampler.sample_count()
    total = saved_count if spp is None else int(spp)
    independent = sampler.class_name() == "IndependentSampler"
    per_pass, passes = plan_passes(total, independent)
    if not independent and total > 1:
        warnings.warn(f"the {sampler.class_name()} constrains sample counts, so the render is one pass "
                      "(progress shows only its end)", SinglePassNote, stacklevel=2)

    start = time.perf_counter()
    first_pass_s = 0.0
    done = spp_done = 0
    total_image = None
    names: list[str] = []
    interrupted = False

    def report() -> None:
        if progress is None:
            return
        elapsed = time.perf_counter() - start
        eta = None
        if done == passes:
            eta = 0.0
        elif done >= 2:
            eta = (elapsed - first_pass_s) / (done - 1) * (passes - done)
        progress(RenderProgress(done, passes, spp_done, total, elapsed, eta))

    try:
        report()
        for index in range(passes):
            pass_seed = (int(seed) + index * _SEED_STRIDE) % 2**32
            image = _render_once(scene, per_pass, pass_seed, chosen)
            total_image = image if total_image is None else total_image + image
            dr.eval(total_image)
            if index == 0:
                first_pass_s = time.perf_counter() - start
                names = _channel_names(chosen.film(), image.shape[2])
            done += 1
            spp_done += sampler.sample_count()  # what the sampler made of the request
            report()
    except KeyboardInterrupt:
        if not keep_partial or done == 0:
            raise
        interrupted = True
    finally:
        sampler.set_sample_count(saved_count)
    mean = np.array(total_image, dtype=np.float32) / np.float32(done)
    return PassesResult(mean, names, spp_done, done, time.perf_counter() - start, interrupted)


def _channel_names(film: mi.Film, count: int) -> list[str]:
    from ..io.images import film_channel_names

    names = film_channel_names(film)
    # iso_aov without a nested integrator returns only its AOV channels,
    # which come last in the film
    return names[len(names) - count:] if len(names) >= count else names


def render_image(
    scene: mi.Scene,
    /,
    spp: int | None = None,
    seed: int = 0,
    sensor: int | mi.Sensor = 0,
    progress: bool | Callable[[RenderProgress], None] = False,
    keep_partial: bool = False,
    **metadata,
) -> "Image":
    """Render like :func:`render_passes` and return an :class:`~mitsuba_trilinear.io.images.Image`.

    The image shows itself in Jupyter, and ``image.write("out.exr")`` writes
    the EXR and PNG. ``progress=True`` draws a :class:`ProgressBar` on
    stderr; a callable receives each :class:`RenderProgress`. ``metadata``
    entries (e.g. ``scene="x.xml"``) join :func:`render_metadata`'s, with
    ``seed`` and ``passes``, and ``interrupted="true"`` for a render that
    ``keep_partial`` cut short.
    """
    from ..io.images import Image, as_channels

    callback = ProgressBar() if progress is True else (progress or None)
    try:
        result = render_passes(scene, spp, seed, sensor, callback, keep_partial)
    finally:
        if progress is True:
            callback.close()
    extra = {**metadata, "seed": int(seed), "passes": result.passes}
    if result.interrupted:
        extra["interrupted"] = True
    info = render_metadata(scene, result.spp, result.seconds, **extra)
    return Image(as_channels(result.image, result.names), info)


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    return f"{minutes // 60} h {minutes % 60:02d} min"


class ProgressBar:
    """Draws each :class:`RenderProgress` as one line, redrawn in place with ``\\r`` (a terminal, Jupyter)."""

    def __init__(self, stream: TextIO | None = None, width: int = 24) -> None:
        self.stream = stream
        self.width = width
        self._length = 0

    def line(self, p: RenderProgress) -> str:
        """The text drawn for ``p``."""
        filled = self.width * p.passes_done // max(p.passes, 1)
        bar = "#" * filled + "-" * (self.width - filled)
        eta = "ETA --" if p.eta_s is None else f"ETA {_duration(p.eta_s)}"
        if p.passes_done == p.passes:
            eta = "done"
        return (f"rendering [{bar}] {p.passes_done}/{p.passes} passes, {p.spp_done}/{p.spp} spp, "
                f"{_duration(p.elapsed_s)}, {eta}")

    def __call__(self, p: RenderProgress) -> None:
        stream = self.stream or sys.stderr
        text = self.line(p)
        # spaces wipe the rest of a longer previous line
        stream.write("\r" + text + " " * max(0, self._length - len(text)))
        stream.flush()
        self._length = len(text)

    def close(self) -> None:
        """End the line (if anything was drawn)."""
        if self._length:
            stream = self.stream or sys.stderr
            stream.write("\n")
            stream.flush()
            self._length = 0
