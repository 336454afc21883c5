"""Shared fixtures: the package under test, cached synthetic volumes, per-test random
generators. Shared builders that are not fixtures live in ``tests.helpers``."""

from __future__ import annotations

import numpy as np
import pytest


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
