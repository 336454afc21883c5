"""Mitsuba XML scenes with isosurface shapes: reading, rewriting (see :mod:`.policy`), editing, loading.

:func:`load_file` and :func:`load_string` rewrite the integrators of a scene
with isosurface shapes (also where the shapes come from ``<include>`` files)
and hand the result to Mitsuba, keeping its line numbers right; scenes
without isosurface shapes go to Mitsuba unchanged. :func:`load_file_with`
also edits the file before loading: the film size, and AOV channels (the
integrator wrapped in ``iso_aov``).
"""

from __future__ import annotations

import os
import re
import tempfile
import xml.etree.ElementTree as ET
import xml.parsers.expat
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import mitsuba as mi

from ..checks import as_int
from ..plugins import register
from ..plugins.integrators.aovs import format_aovs, parse_aovs
from ..plugins.textures import check_overlap
from .gridvolumes import rewrite_xml_gridvolumes
from .policy import (
    ISO_INTEGRATORS,
    ISO_REPLACEMENTS,
    ISO_SHAPE_TYPES,
    IsoIntegratorError,
    SceneFileError,
    notice,
    param_strings,
    refusal,
)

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
        notice(kind, ISO_REPLACEMENTS[kind], where)
    elif kind not in ISO_INTEGRATORS:
        raise refusal(kind, where)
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
    values = {**_defaults(root), **param_strings(params)}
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


def _prepare_xml(root: ET.Element, params: dict, folder: Path, edits: Sequence[_Edit] = (),
                 out_dir: Path | None = None) -> tuple[bool, dict]:
    """Rewrite the integrators, then apply ``edits``; return whether the tree changed, and the parameters to pass.
    With ``out_dir`` (a folder that lasts while the scene loads), gridvolumes that read this
    package's formats are rewritten too (:mod:`.gridvolumes`)."""
    before = _referenced(root)
    changed = rewrite_xml(root, params, folder)
    if out_dir is not None:  # also a lone <volume> root
        values = {**_defaults(root), **param_strings(params)}
        changed |= rewrite_xml_gridvolumes(root, lambda text: _substitute(text, values), folder, out_dir)
    if edits:
        values = {**_defaults(root), **param_strings(params)}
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
    ``aovs`` adds AOV channels, entries ``TYPE`` or ``NAME:TYPE`` such as
    ``"depth,normal"`` (a string or a list; the grammar of ``iso_aov``, see
    :func:`~mitsuba_trilinear.plugins.integrators.aovs.parse_aovs`): the
    scene's integrator becomes the nested integrator of an ``iso_aov``, or,
    if it is one already, gets the entries added to its ``aovs``. Both raise
    :class:`SceneFileError` when the element to edit is in an included
    file or missing. ``params`` are given separately from these so that
    scene parameters may have any name.
    """
    register()
    path = Path(path)
    edits: list[_Edit] = []
    if film_size is not None:
        if len(film_size) != 2:
            raise ValueError(f"film_size: expected (width, height), got {film_size!r}")
        width, height = (as_int(v, f"film_size {axis}", minimum=1) for axis, v in zip(("width", "height"), film_size))
        edits.append(_film_size_edit(width, height, str(path)))
    if aovs is not None:
        text = aovs if isinstance(aovs, str) else ",".join(str(a) for a in aovs)
        edits.append(_aovs_edit(format_aovs(parse_aovs(text, "aovs", required=True)), str(path)))
    root, root_line = _parse_xml(_read_scene_file(path), str(path))
    folder = path.resolve().parent
    with tempfile.TemporaryDirectory(prefix="mitsuba_trilinear_") as out_dir:
        changed, params = _prepare_xml(root, dict(params or {}), folder, edits, Path(out_dir))
        return _load_prepared(path, root, root_line, folder, changed, param_strings(params))


def _load_prepared(path: Path, root: ET.Element, root_line: int, folder: Path, changed: bool,
                   params: dict[str, str]) -> mi.Scene:
    try:
        if not changed:
            scene = mi.load_file(str(path), **params)
        else:
            resolver = mi.file_resolver()
            saved = list(resolver)
            resolver.prepend(str(folder))
            try:
                scene = mi.load_string(_to_xml_text(root, root_line), **params)
            finally:
                resolver.clear()
                for entry in saved:
                    resolver.append(str(entry))
    except RuntimeError as exc:
        raise RuntimeError(_mitsuba_message(exc, path)) from exc
    return _checked(scene, str(path))


def _checked(scene, label: str):
    """``scene`` after the checks that need it built (colormap fields overlap their shapes)."""
    if isinstance(scene, mi.Scene):
        try:
            check_overlap(scene)
        except ValueError as exc:
            raise ValueError(f"{label}: {exc}") from None
    return scene


def load_string(text: str, **params) -> mi.Scene:
    """Like :func:`load_file` for an XML string (relative file names use Mitsuba's resolver)."""
    register()
    root, root_line = _parse_xml(text, "scene string")
    with tempfile.TemporaryDirectory(prefix="mitsuba_trilinear_") as out_dir:
        changed, params = _prepare_xml(root, dict(params), Path.cwd(), out_dir=Path(out_dir))
        if changed:
            text = _to_xml_text(root, root_line)
        return _checked(mi.load_string(text, **param_strings(params)), "scene string")
