"""Python objects handed to scene dicts (a Volume, a TetMesh), by reference token.

Mitsuba properties cannot hold Python objects, so :func:`mitsuba_trilinear.load_dict`
puts a token in their place, and the shape resolves it. This module holds no
Mitsuba classes and is never re-imported, so tokens survive a change of variant.
"""

from __future__ import annotations

import itertools
import weakref

import mitsuba as mi

_REFS: "weakref.WeakValueDictionary[str, object]" = weakref.WeakValueDictionary()


_HELD: dict[str, object] = {}  # objects made while rewriting a scene dict, until a shape takes them
_COUNT = itertools.count()


def object_reference(obj, hold: bool = False) -> str:
    """A token for ``obj`` that a shape's ``*_ref`` property resolves while ``obj`` lives;
    ``hold=True`` keeps ``obj`` alive until a shape has resolved the token.

    Each call gives a new token: Mitsuba's loader merges entries whose properties are
    equal, and two entries that refer to one object are still two shapes."""
    token = f"{type(obj).__name__}-{id(obj):x}-{next(_COUNT)}"
    _REFS[token] = obj
    if hold:
        _HELD[token] = obj
    return token


def resolve_reference(props: mi.Properties, name: str, kind: type, describe: str):
    """The live object of type ``kind`` that property ``name`` refers to, or raise."""
    token = str(props[name])
    obj = _REFS.get(token)
    _HELD.pop(token, None)
    if not isinstance(obj, kind):
        raise ValueError(f"{describe}: '{name}' names no live {kind.__name__} (use mitsuba_trilinear.load_dict)")
    return obj


