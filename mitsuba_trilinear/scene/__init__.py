"""Loading and rendering scenes that contain isosurface shapes (``trilinear``, ``tetrahedral``).

The modules, by job:

* :mod:`.policy`: which integrators see isosurfaces, the substitutions
  (``path`` -> ``iso_path``, ...) and refusals, and the errors;
* :mod:`.xml`: XML scenes: :func:`load_file`, :func:`load_string`, and
  :func:`load_file_with` (film size and AOV edits);
* :mod:`.dicts`: scene dicts, numpy data and Python objects in them:
  :func:`load_dict`;
* :mod:`.rendering`: :func:`render`, :func:`render_passes` (progress,
  Ctrl-C) and :func:`render_image`, with metadata.

This package only re-exports their public names.
"""

from __future__ import annotations

from .dicts import load_dict, rewrite_dict
from .policy import (
    ISO_INTEGRATORS,
    ISO_REPLACEMENTS,
    ISO_SHAPE_TYPES,
    IntegratorSubstitution,
    IsoIntegratorError,
    SceneFileError,
    integrator_name,
)
from .rendering import (
    MIN_PASSES,
    PassesResult,
    RenderBar,
    RenderProgress,
    SinglePassNote,
    check_renderable,
    iso_metadata,
    plan_passes,
    render,
    render_image,
    render_metadata,
    render_passes,
)
from .xml import load_file, load_file_with, load_string, rewrite_xml

__all__ = [
    "ISO_INTEGRATORS",
    "ISO_REPLACEMENTS",
    "ISO_SHAPE_TYPES",
    "MIN_PASSES",
    "IntegratorSubstitution",
    "IsoIntegratorError",
    "PassesResult",
    "RenderBar",
    "RenderProgress",
    "SceneFileError",
    "SinglePassNote",
    "check_renderable",
    "integrator_name",
    "iso_metadata",
    "load_dict",
    "load_file",
    "load_file_with",
    "load_string",
    "plan_passes",
    "render",
    "render_image",
    "render_metadata",
    "render_passes",
    "rewrite_dict",
    "rewrite_xml",
]
