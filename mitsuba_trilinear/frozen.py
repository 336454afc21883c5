"""Standalone kernel launches that replay recordings (``dr.freeze``), kept safe from the
garbage collector.

Freeing a Mitsuba scene enqueues a host callback, which drjit cannot record:
if Python's cycle collector frees a garbage scene (one in a reference cycle,
common in notebooks and test suites) while a frozen function records, the
process aborts ("enqueue_host_func(): this function cannot be recorded",
drjit 1.5). The collector is therefore paused around every frozen call.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import threading
from typing import Callable, Iterator

import drjit as dr

_LOCK = threading.Lock()
_ACTIVE = 0  # frozen calls in progress (any thread)
_WAS_ENABLED = False  # the collector's state before the first of them


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """Pause the cycle collector for the duration; nested and concurrent uses resume
    it (if it was running) when the last one ends."""
    global _ACTIVE, _WAS_ENABLED
    with _LOCK:
        if _ACTIVE == 0:
            _WAS_ENABLED = gc.isenabled()
            gc.disable()
        _ACTIVE += 1
    try:
        yield
    finally:
        with _LOCK:
            _ACTIVE -= 1
            if _ACTIVE == 0 and _WAS_ENABLED:
                gc.enable()


def frozen_kernel(**options) -> Callable[[Callable], Callable]:
    """``dr.freeze(**options)`` whose calls run with the collector paused: the decorator of
    every standalone launch of the package."""

    def wrap(fn: Callable) -> Callable:
        recorded = dr.freeze(**options)(fn)

        @functools.wraps(fn)
        def call(*args, **kwargs):
            with collector_paused():
                return recorded(*args, **kwargs)

        return call

    return wrap
