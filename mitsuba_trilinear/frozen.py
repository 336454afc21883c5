"""Standalone kernel launches that replay recordings (``dr.freeze``), kept safe from the
garbage collector and from other threads.

Freeing a Mitsuba scene enqueues a host callback, which drjit cannot record:
if Python's cycle collector frees a garbage scene (one in a reference cycle,
common in notebooks and test suites) while a frozen function records, the
process aborts ("enqueue_host_func(): this function cannot be recorded",
drjit 1.5). The collector is therefore paused around every frozen call.

Threads (drjit 1.5): a frozen call holds drjit's global lock while it runs
Python code and while it evaluates with the GIL released. Another thread that
calls drjit meanwhile spins on that lock holding the GIL, which the frozen call
needs back: both hang for ever. One frozen function called from two threads at
once also corrupts its recordings (wrong results, or "jit_var(rN): unknown
variable!" and an abort). So a frozen call replays only while no other thread
is inside the package (:func:`package_call`), and keeps the others out until
it is done; otherwise it traces its function as plain drjit code, which is
thread-safe, compiles nothing new (drjit's kernel cache) and gives the same
results, only slower. Drjit code of your own in another thread is not seen:
run it inside ``with package_call():`` while other threads call the package's
``intersect`` (or ``intersect_kernel(frozen=True)``).
"""

from __future__ import annotations

import contextlib
import functools
import gc
import threading
from typing import Callable, Iterator

import drjit as dr

_LOCK = threading.Lock()
_ACTIVE = 0  # frozen calls and renders in progress (any thread)
_WAS_ENABLED = False  # the collector's state before the first of them

_GATE = threading.Condition()
_INSIDE: dict[int, int] = {}  # thread id -> depth of its package calls in progress
_REPLAYING: int | None = None  # the thread replaying a frozen call, if any


@contextlib.contextmanager
def package_call() -> Iterator[None]:
    """Mark the calling thread as inside the package (calling drjit) for the duration;
    it first waits while another thread replays a frozen call. Nested uses are free.
    Also a decorator."""
    me = threading.get_ident()
    with _GATE:
        if me not in _INSIDE:
            while _REPLAYING is not None:
                _GATE.wait()
        _INSIDE[me] = _INSIDE.get(me, 0) + 1
    try:
        yield
    finally:
        with _GATE:
            _INSIDE[me] -= 1
            if not _INSIDE[me]:
                del _INSIDE[me]


@contextlib.contextmanager
def _replaying() -> Iterator[bool]:
    """True (and the other threads kept out) if this thread may replay a frozen call now:
    no other thread is inside the package."""
    global _REPLAYING
    me = threading.get_ident()
    with _GATE:
        alone = _REPLAYING is None and all(t == me for t in _INSIDE)
        if alone:
            _REPLAYING = me
            _INSIDE[me] = _INSIDE.get(me, 0) + 1
    if not alone:
        yield False
        return
    try:
        yield True
    finally:
        with _GATE:
            _REPLAYING = None
            _INSIDE[me] -= 1
            if not _INSIDE[me]:
                del _INSIDE[me]
            _GATE.notify_all()


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """Pause the cycle collector for the duration; nested and concurrent uses resume
    it (if it was running) when the last one ends. The thread is inside the package
    meanwhile (:func:`package_call`)."""
    global _ACTIVE, _WAS_ENABLED
    with package_call():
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


#: ``warn_after`` of :func:`frozen_kernel` unless given: never. The package's kernels
#: record anew for new layouts of their inputs (a new iso value's occupancy, a tet
#: boundary's new scene), which costs no more than tracing them plainly.
NEVER_WARN = 2**31 - 1


def frozen_kernel(**options) -> Callable[[Callable], Callable]:
    """``dr.freeze(**options)`` whose calls run with the collector paused, alone in the
    package (else traced, and evaluated, as plain drjit code; see the module docstring):
    the decorator of every standalone launch of the package. Re-recording is not warned
    about unless ``warn_after`` says so (:data:`NEVER_WARN`)."""
    options.setdefault("warn_after", NEVER_WARN)

    def wrap(fn: Callable) -> Callable:
        recorded = dr.freeze(**options)(fn)

        @functools.wraps(fn)
        def call(*args, **kwargs):
            with _replaying() as alone:
                if alone:
                    with collector_paused():
                        return recorded(*args, **kwargs)
            with package_call():
                result = fn(*args, **kwargs)
                dr.eval(result)  # evaluated on return, as a replay's outputs are
                return result

        return call

    return wrap
