"""Data shared while in use: one cache type, one locking rule.

Volumes loaded from a file or a data set, and the device copy of a Volume's
samples, are each kept in a :class:`SharedCache`, so that every shape of one
file shares one copy. The rule, the same for all: a value is computed outside
the lock, and the first one stored is the one everybody gets. Mitsuba builds a
scene's shapes in parallel, and a thread waiting for a drjit kernel may run
another shape's constructor meanwhile: computing while holding the lock could
deadlock, or serialise the whole scene load.
"""

from __future__ import annotations

import os
import threading
import weakref
from pathlib import Path
from typing import Callable, Generic, Hashable, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class SharedCache(Generic[K, V]):
    """``key -> value``, computed once per key by :meth:`get_or_make`.

    ``weak=True`` (the default) holds values weakly: an entry lasts while
    something else uses its value, so a cache never keeps data alive. Keys are
    held strongly for that long (a Volume used as a key lives as long as the
    value made for it). ``weak=False`` keeps every value (memos of an object
    that itself lives only while used).
    """

    def __init__(self, weak: bool = True) -> None:
        self._values: dict[K, V] | weakref.WeakValueDictionary[K, V] = (
            weakref.WeakValueDictionary() if weak else {})
        self._lock = threading.Lock()

    def get(self, key: K) -> V | None:
        """The value stored for ``key``, or None."""
        return self._values.get(key)

    def get_or_make(self, key: K, make: Callable[[], V]) -> V:
        """The value stored for ``key``; if there is none, ``make()``'s, stored.

        Two threads may both call ``make`` for one key; both get the value
        stored first.
        """
        value = self._values.get(key)
        if value is None:
            made = make()  # outside the lock: see the module docstring
            with self._lock:
                value = self._values.setdefault(key, made)
        return value


def file_identity(path: str | os.PathLike) -> tuple[str, int, int]:
    """``(resolved path, mtime in ns, size)`` of a file: a changed file gets a new key.

    Raises ``OSError`` if the file cannot be read.
    """
    path = Path(path)
    stat = path.stat()
    return str(path.resolve()), stat.st_mtime_ns, stat.st_size
