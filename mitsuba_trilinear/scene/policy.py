"""The integrator policy of scenes with isosurface shapes, and the errors it raises.

Mitsuba's C++ integrators never call Python intersection code, so a scene
with a ``trilinear`` or ``tetrahedral`` shape rendered by the built-in
``path``, ``direct``, ``aov``, ``prb``, ``prb_projective`` or ``volpath``
integrator would silently lack its isosurfaces. The loaders (:mod:`.xml`,
:mod:`.dicts`) therefore replace those by ``iso_path`` / ``iso_direct`` /
``iso_aov`` / ``iso_prb`` / ``iso_prb_projective`` / ``iso_volpath`` with the same
parameters (with an :class:`IntegratorSubstitution` warning), give a scene
without an integrator ``iso_path``, and refuse any other integrator with
:class:`IsoIntegratorError`.

Isosurface shapes are recognised by their registered plugin names in dicts
and XML (:data:`ISO_SHAPE_TYPES`) and by ``IS_ISOSURFACE`` on objects
(:func:`~mitsuba_trilinear.plugins.base.iso_shapes`); this package's
integrators by their ``PLUGIN`` class attribute (:func:`is_ours`).
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping

from ..plugins import SHAPES
from ..plugins.integrators import PLUGINS

#: Built-in integrators and the isosurface-aware integrator that replaces each.
ISO_REPLACEMENTS = {"path": "iso_path", "direct": "iso_direct", "aov": "iso_aov", "prb": "iso_prb",
                    "prb_projective": "iso_prb_projective", "volpath": "iso_volpath"}

#: This package's integrators (they see isosurface shapes).
ISO_INTEGRATORS = frozenset(PLUGINS)

#: Shape plugins that only this package's integrators can see.
ISO_SHAPE_TYPES = frozenset(SHAPES)

class IntegratorSubstitution(UserWarning):
    """A built-in integrator was replaced by its isosurface-aware counterpart."""


class IsoIntegratorError(ValueError):
    """The scene has isosurface shapes and an integrator that cannot see them."""


class SceneFileError(ValueError):
    """A scene file is missing, not well-formed XML, or not a Mitsuba scene."""


def refusal(kind: str, where: str = "") -> IsoIntegratorError:
    """The error for integrator ``kind`` (found ``where``) in a scene with isosurface shapes."""
    place = f" ({where})" if where else ""
    return IsoIntegratorError(
        f"integrator {kind!r}{place} cannot see trilinear isosurfaces (only this package's "
        "integrators can); use one of "
        f"{', '.join(repr(k) for k in ISO_REPLACEMENTS)}, which are replaced by "
        f"{', '.join(ISO_REPLACEMENTS.values())}, or one of those directly"
    )


def notice(old: str, new: str, where: str = "") -> None:
    """Warn that integrator ``old`` became ``new``."""
    place = f" ({where})" if where else ""
    warnings.warn(
        f"integrator '{old}'{place} replaced by '{new}' with the same parameters, "
        f"because Mitsuba's '{old}' cannot see trilinear isosurfaces",
        IntegratorSubstitution,
        stacklevel=2,
    )


def is_ours(integrator) -> bool:
    """Is ``integrator`` (an object) one of this package's integrators?"""
    return isinstance(getattr(type(integrator), "PLUGIN", None), str)


def integrator_name(integrator) -> str:
    """Plugin name of one of this package's integrators, else Mitsuba's class name."""
    if integrator is None:
        return "none"
    if is_ours(integrator):
        return type(integrator).PLUGIN
    try:
        return integrator.class_name()
    except Exception:
        return type(integrator).__name__


def param_string(value: Any) -> str:
    """A scene parameter or metadata value as Mitsuba's XML spells it (``true``, ``0.5``)."""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def param_strings(params: Mapping[str, Any]) -> dict[str, str]:
    return {k: param_string(v) for k, v in params.items()}
