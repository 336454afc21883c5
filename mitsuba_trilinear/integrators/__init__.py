"""Isosurface-aware Python integrators (``iso_path``, ``iso_direct``, ``iso_aov``)."""

from __future__ import annotations


def register_all(fresh) -> None:
    """Register the integrators; ``fresh(module_name)`` imports a module for the active variant."""
