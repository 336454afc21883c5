"""Shared test setup: import paths, the package under test, cached volumes."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

_TESTS = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_TESTS)
for _p in (_ROOT, _TESTS):
    if _p not in sys.path:
        sys.path.insert(0, _p)


@pytest.fixture(scope="session")
def mt():
    """The package under test (imported lazily so reference self-tests run without it)."""
    import mitsuba_trilinear
    import mitsuba_trilinear.data  # noqa: F401

    return mitsuba_trilinear


_VOLUME_CACHE: dict = {}


@pytest.fixture(scope="session")
def volumes(mt):
    """``volumes(name, **kw)`` -> cached synthetic Volume from ``mitsuba_trilinear.data``."""

    def get(name: str, **kw):
        key = (name, tuple(sorted(kw.items())))
        if key not in _VOLUME_CACHE:
            _VOLUME_CACHE[key] = getattr(mt.data, name)(**kw)
        return _VOLUME_CACHE[key]

    return get


@pytest.fixture
def rng(request):
    """A numpy Generator seeded from the test's node id (reproducible per test)."""
    seed = sum(ord(c) * (i + 1) for i, c in enumerate(request.node.nodeid)) % (2**32)
    return np.random.default_rng(seed)
