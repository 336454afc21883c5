"""mitsuba-trilinear: direct ray tracing of trilinear isosurfaces in Mitsuba 3.

Importing the package selects a JIT variant when none is set (``cuda_ad_rgb``
with a GPU, else ``llvm_ad_rgb``), checks it, and registers the plugins
``trilinear`` and ``tetrahedral`` (shapes), ``iso_path``, ``iso_direct`` and ``iso_aov``
(integrators). After switching variants with ``mi.set_variant``, call
:func:`register` again.
"""

from __future__ import annotations

from ._variant import VariantError, ensure_variant

__version__ = "0.1.0"

_registered: set[str] = set()


def register(variant: str | None = None) -> str:
    """Select/check the variant and register this package's plugins for it."""
    active = ensure_variant(variant)
    if active not in _registered:
        from . import plugins

        plugins.register_all()
        _registered.add(active)
    return active


register()

from . import data  # noqa: E402
from .volume import Volume, load_volume  # noqa: E402
from .isosurface import Hits, Isosurface, intersect_rays  # noqa: E402
from .scene import load_dict, load_file, load_string, render, render_image  # noqa: E402

__all__ = [
    "Hits",
    "Isosurface",
    "Volume",
    "VariantError",
    "intersect_rays",
    "load_dict",
    "load_file",
    "load_string",
    "load_volume",
    "register",
    "render",
    "render_image",
]
