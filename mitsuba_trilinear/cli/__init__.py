"""The ``mitsuba-trilinear`` command line (see :mod:`.main`); its entry point is :func:`main`."""

from __future__ import annotations

from .main import main

__all__ = ["main"]
