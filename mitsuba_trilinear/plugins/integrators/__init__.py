"""Isosurface-aware Python integrators (``iso_path``, ``iso_direct``, ``iso_aov``; with media:
``iso_volpath``; differentiable:
``iso_prb``, ``iso_prb_projective``).

Mitsuba's C++ integrators cannot see the ``trilinear`` shape (its ray tracer
never calls Python intersection code), so these integrators trace every ray
against both the scene and the trilinear shapes (see :mod:`.common`).
"""

from __future__ import annotations

#: Plugin name -> (module, class) of each integrator.
PLUGINS = {
    "iso_path": (".integrators.iso_path", "IsoPathIntegrator"),
    "iso_direct": (".integrators.iso_direct", "IsoDirectIntegrator"),
    "iso_aov": (".integrators.iso_aov", "IsoAOVIntegrator"),
    "iso_prb": (".integrators.iso_prb", "IsoPRBIntegrator"),
    "iso_prb_projective": (".integrators.iso_prb_projective", "IsoPRBProjectiveIntegrator"),
    "iso_volpath": (".integrators.iso_volpath", "IsoVolpathIntegrator"),
}


def register_all(fresh) -> None:
    """Register the integrators; ``fresh(module_name)`` imports a module for the active variant."""
    import mitsuba as mi

    # The shared modules first, so the plugin modules bind to their fresh copies.
    fresh(".integrators.wavefront")
    fresh(".integrators.common")
    for plugin, (module_name, class_name) in PLUGINS.items():
        cls = getattr(fresh(module_name), class_name)
        mi.register_integrator(plugin, lambda props, cls=cls: cls(props))
