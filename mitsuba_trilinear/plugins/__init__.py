"""Registers the package's Mitsuba plugins for the active variant (:func:`register`).

Plugin classes derive from variant-specific Mitsuba classes (``mi.Mesh``,
``mi.SamplingIntegrator``), so their modules are re-imported for every newly
selected variant, as Mitsuba does for its own Python integrators.
"""

from __future__ import annotations

import importlib

import mitsuba as mi

from .._variant import ensure_variant

_seen_variant: str | None = None
_registered: set[str] = set()


def _fresh(name: str):
    module = importlib.import_module(name, package=__package__)
    if _seen_variant is not None and _seen_variant != mi.variant():
        module = importlib.reload(module)
    return module


#: Shape plugin name -> (module, class) of each isosurface shape (only this package's
#: integrators see them; the scene loader recognises them in dicts and XML by these names).
SHAPES = {
    "trilinear": (".trilinear", "TrilinearShape"),
    "tetrahedral": (".tetrahedral", "TetrahedralShape"),
}


def register_all() -> None:
    global _seen_variant
    _fresh(".base")  # first, so that the shapes derive from its fresh copy
    for plugin, (module_name, class_name) in SHAPES.items():
        cls = getattr(_fresh(module_name), class_name)
        mi.register_shape(plugin, lambda props, cls=cls: cls(props))
    integrators = _fresh(".integrators")
    integrators.register_all(_fresh)
    textures = _fresh(".textures")
    textures.register_all(_fresh)
    _seen_variant = mi.variant()


def register(variant: str | None = None) -> str:
    """Select/check the variant (see :func:`~mitsuba_trilinear._variant.ensure_variant`) and
    register this package's plugins for it, once per variant; return the active variant."""
    active = ensure_variant(variant)
    if active not in _registered:
        register_all()
        _registered.add(active)
    return active
