"""The package's one progress display, built on tqdm (renders in passes, benchmarks).

On a terminal it is a bar redrawn in place on stderr. Elsewhere (a pipe, a log
file) it draws nothing, or, with ``lines=True`` (the benchmarks), one plain
line per update; ``show=True`` forces the bar (Jupyter, whose stderr is no
terminal but understands ``\\r``). It depends on no other module of the
package, so that the library (:func:`~mitsuba_trilinear.render_image`), the
command line and the benchmarks all use it.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from tqdm import tqdm

_FORMAT = "{desc} [{bar}] {n_fmt}/{total_fmt} {unit}{postfix}"


class _Bar(tqdm):
    monitor_interval = 0  # we redraw on every update ourselves: no tqdm monitor thread


def duration(seconds: float) -> str:
    """``seconds`` as the bars show times (``00:42``, ``1:06:40``)."""
    return tqdm.format_interval(seconds)


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


class Progress:
    """Progress over ``total`` steps of ``unit`` (e.g. passes) on ``stream`` (default: stderr).

    ``show``: ``True`` draws the bar wherever ``stream`` goes, ``None`` only
    on a terminal, ``False`` nothing at all. ``lines``: where no bar is
    drawn (and ``show`` is not ``False``), write one plain line per update.
    ``total`` may come with the first :meth:`update` instead.
    """

    def __init__(self, desc: str, unit: str, total: int | None = None, *, stream: TextIO | None = None,
                 show: bool | None = None, lines: bool = False) -> None:
        self.desc = desc
        self.unit = unit
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        if show is True or (show is None and _is_terminal(self.stream)):
            self.mode = "bar"
        else:
            self.mode = "lines" if lines and show is not False else None
        self.done = 0
        self.start = time.perf_counter()
        self._bar: tqdm | None = None

    @property
    def elapsed(self) -> float:
        """Seconds since this display was made."""
        return time.perf_counter() - self.start

    def update(self, done: int, text: str = "", total: int | None = None) -> None:
        """Show ``done`` of the ``total`` steps, followed by ``text``."""
        self.done = done
        if total is not None:
            self.total = total
        if self.mode == "lines":
            self.stream.write(f"{self.desc}: {done}/{self.total} {self.unit}" + (f", {text}" if text else "") + "\n")
            self.stream.flush()
        elif self.mode == "bar":
            if self._bar is None:
                self._bar = _Bar(total=self.total, initial=done, desc=self.desc, unit=self.unit,
                                 postfix=text or None, file=self.stream, bar_format=_FORMAT, dynamic_ncols=True)
                return
            self._bar.total = self.total
            self._bar.n = done
            self._bar.set_postfix_str(text, refresh=False)
            self._bar.refresh()

    def step(self, label: str) -> None:
        """One step more, shown with the time since the start and ``label``."""
        self.update(self.done + 1, f"{duration(self.elapsed)}, {label}")

    def close(self) -> None:
        """End the bar's line (if a bar was drawn)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
