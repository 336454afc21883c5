"""Registers the package's Mitsuba plugins for the active variant.

Plugin classes derive from variant-specific Mitsuba classes (``mi.Mesh``,
``mi.SamplingIntegrator``), so their modules are re-imported for every newly
selected variant, as Mitsuba does for its own Python integrators.
"""

from __future__ import annotations

import importlib

import mitsuba as mi

_seen_variant: str | None = None


def _fresh(name: str):
    module = importlib.import_module(name, package=__package__)
    if _seen_variant is not None and _seen_variant != mi.variant():
        module = importlib.reload(module)
    return module


def register_all() -> None:
    global _seen_variant
    _fresh(".base")  # first, so that the shapes derive from its fresh copy
    shape = _fresh(".trilinear")
    mi.register_shape("trilinear", lambda props: shape.TrilinearShape(props))
    tet_shape = _fresh(".tetrahedral")
    mi.register_shape("tetrahedral", lambda props: tet_shape.TetrahedralShape(props))
    integrators = _fresh(".integrators")
    integrators.register_all(_fresh)
    _seen_variant = mi.variant()
