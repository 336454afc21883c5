"""Atomic file output: write to a temporary file beside the target, then rename.

A failed or interrupted write therefore never leaves a half-written file at the
target path: the target is either absent (or the old file) or complete. The
temporary file is flushed to the disk before the rename, so that a write error
the file system reports late (a full disk, a quota) fails the write too.

Temporary files are hidden and say whose they are:
``.NAME.HOST~PID~XXXXXXXX.part.SUFFIX`` (``SUFFIX``: the target's, which some
writers read to choose the format). The writer removes its own on failure; a
writer killed outright (SIGKILL, a lost machine) cannot, and the first atomic
write into that folder by a later process of the same host removes those whose
process is gone. Failures are an ``OSError`` naming the target path, not the
temporary file.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import tempfile
import threading
from pathlib import Path
from typing import Callable, Iterator

#: This host in temporary names: ``[A-Za-z0-9_-]`` only (``~`` and ``.`` separate the parts).
HOST = re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname())[:40] or "host"

#: A temporary file of :func:`atomic_path`: target name, host, process id.
TEMPORARY = re.compile(r"^\.(?P<target>.+)\.(?P<host>[A-Za-z0-9_-]+)~(?P<pid>\d+)~[a-z0-9_]+\.part(?:\.[^.]*)?$")

_swept: set[str] = set()  # folders already cleared of dead writers' temporaries (this process)
_swept_lock = threading.Lock()


def temporary_owner(name: str) -> tuple[str, int] | None:
    """``(host, pid)`` of the writer of a temporary file called ``name``, or None if it is none."""
    match = TEMPORARY.match(name)
    return (match["host"], int(match["pid"])) if match else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process, or no right to ask: assume it is alive
        return True
    return True


def sweep_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary files in ``folder`` that writers on this host left when they
    were killed (their process is gone); return those removed. Files of live processes,
    of other hosts, and every other file are left alone."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        owner = temporary_owner(entry.name)
        if owner is None or owner[0] != HOST or owner[1] == os.getpid() or _alive(owner[1]):
            continue
        with contextlib.suppress(OSError):  # gone meanwhile, or not ours to remove
            os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed


def _sweep_once(folder: Path) -> None:
    key = str(folder.resolve())
    with _swept_lock:
        if key in _swept:
            return
        _swept.add(key)
    sweep_temporaries(folder)


def _naming(exc: OSError, path: Path, own: tuple[str, ...]) -> OSError:
    """``exc`` as an OSError about ``path`` when it is about one of the temporary files
    ``own`` or about no file; else ``exc`` itself."""
    if exc.filename is not None and str(exc.filename) not in own:
        return exc
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


def _temporary(path: Path) -> str:
    """Make the folder of ``path`` (if absent) and an empty temporary file beside it; its name."""
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot make its folder {exc.filename or folder}: {exc.strerror or exc}",
                      str(path)) from None
    _sweep_once(folder)
    prefix = f".{path.name}.{HOST}~{os.getpid()}~"
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=f".part{path.suffix}", dir=folder)
    except OSError as exc:  # it names the temporary file it tried to make
        raise _naming(exc, path, (str(exc.filename),)) from None
    os.close(fd)
    return tmp


def ensure_writable(path: str | os.PathLike) -> None:
    """Check now that ``path`` can be written (its folder is made if absent; a temporary
    file is made there and removed), so that long work does not end in a failed write.
    Raises the ``OSError`` naming ``path`` that :func:`atomic_path` would."""
    os.unlink(_temporary(Path(path)))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it to ``path``.

    An ``OSError`` of the writer about the temporary file (or about no file), or an
    exception whose message names the temporary file (e.g. OpenEXR's), becomes an
    ``OSError`` naming ``path``.
    """
    path = Path(path)
    tmp = _temporary(path)
    tmp_path = Path(tmp)
    own = (tmp, str(tmp_path))
    try:
        try:
            yield tmp_path
        except OSError as exc:
            named = _naming(exc, path, own)
            if named is exc:
                raise
            raise named from exc
        except Exception as exc:
            if tmp not in str(exc):
                raise
            raise OSError(str(exc).replace(tmp, str(path))) from exc
        try:
            _flush(tmp_path)
            # mkstemp creates the file 0600; give the result the usual umask-based mode.
            os.chmod(tmp_path, 0o666 & ~_umask())
            os.replace(tmp_path, path)
        except OSError as exc:
            named = _naming(exc, path, own + (str(path),))
            if named is exc:
                raise
            raise named from exc
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _umask() -> int:
    """The process's umask. Read from /proc where it can be: ``os.umask`` sets it to read
    it, and a file another thread makes meanwhile gets that mask (here the strict 077)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def _flush(path: Path) -> None:
    """Write the file's data to the disk (``fsync``): late write errors surface here."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write(path: str | os.PathLike, writer: Callable[[Path], None]) -> None:
    """Call ``writer(tmp_path)`` and move the result to ``path`` if it succeeds."""
    with atomic_path(path) as tmp:
        writer(tmp)


def atomic_write_all(files: dict) -> list[Path]:
    """Write several files as one set: ``files`` maps each path to its bytes or to a
    ``writer(tmp_path)``. Every file is written to its temporary first and renamed
    into place only once all are written, so a failure (of a writer, of the disk)
    leaves none of them new, never a mixed set."""
    with contextlib.ExitStack() as stack:
        temps = {Path(path): stack.enter_context(atomic_path(path)) for path in files}
        for (path, tmp), content in zip(temps.items(), files.values()):
            try:
                if callable(content):
                    content(tmp)
                else:
                    tmp.write_bytes(content)
            except OSError as exc:  # named now: an error about no file would be claimed by the last
                named = _naming(exc, path, (str(tmp),))
                if named is exc:
                    raise
                raise named from exc
    return list(temps)
