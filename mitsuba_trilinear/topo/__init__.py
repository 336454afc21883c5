"""Topology of the isosurfaces of the piecewise-trilinear field that the renderer draws:
its critical points, and the Betti numbers of ``{f = iso}`` for every iso value.

>>> topo = topology(volume)                       # or a [z, y, x] array, spacing=, offset=
>>> topo.critical_points["value"], topo.critical_points["kind"]
>>> topo.betti(0.3)                               # (components, tunnels x 2, closed surfaces)
>>> topo.changes                                  # the values where they change

How: :mod:`.field` (the samples, ties broken), :mod:`.critical` (vertex, face and body
critical points and what each does to the level sets), :mod:`.sweep` (the step functions).
"""

from __future__ import annotations

import functools
import warnings
from typing import Sequence

import numpy as np

from ..volume import Volume, as_volume
from .critical import critical_set
from .field import perturbed
from .sweep import merge_tree, steps

class TopologyWarning(UserWarning):
    """The critical points could not all be placed in float64 (see :attr:`Topology.resolved`)."""


#: The fields of :attr:`Topology.critical_points`.
POINT_FIELDS = [("position", np.float64, (3,)), ("value", np.float64), ("kind", "<U7"), ("index", np.int8),
                ("location", "<U6"), ("boundary", bool)]

class Change(float):
    """A value where the Betti numbers of ``{f = iso}`` change: a float (the value itself),
    with ``before`` (iso just below) and ``after`` (just above), ``text`` (what happens, in
    words), and ``below`` / ``above``, the float32 values nearest the change on either side:
    ``betti(below) == before`` and ``betti(above) == after``."""

    before: tuple[int, int, int]
    after: tuple[int, int, int]
    text: str
    below: float
    above: float

    def __new__(cls, value: float, before, after, text: str, below: float, above: float) -> "Change":
        change = super().__new__(cls, value)
        change.before, change.after, change.text = tuple(before), tuple(after), text
        change.below, change.above = float(below), float(above)
        return change

    @property
    def value(self) -> float:
        return float(self)

    def __repr__(self) -> str:
        return f"Change({float(self)!r}, {self.before} -> {self.after}: {self.text})"


def _plural(n: int, one: str, many: str) -> str:
    return one if n == 1 else f"{n} {many}"


def _describe(before, after, kinds: set[str]) -> str:
    """What happens to ``{f = iso}`` as iso rises through a change, in words."""
    d0, d1, d2 = (a - b for a, b in zip(after, before))
    words = []
    if d0 > 0:
        words.append(_plural(d0, "a piece splits in two", "pieces split off") if "upper merge" in kinds
                     else _plural(d0, "a new piece appears", "new pieces appear"))
    elif d0 < 0:
        words.append(_plural(-d0, "two pieces join", "pieces join") if "lower merge" in kinds
                     else _plural(-d0, "a piece shrinks away", "pieces shrink away"))
    if d1:
        tunnels, holes = divmod(abs(d1), 2)
        verb = "open" if d1 > 0 else "close"
        if tunnels:
            words.append(_plural(tunnels, f"a tunnel {verb}s", f"tunnels {verb}"))
        if holes:
            words.append(f"a hole {verb}s at the box boundary")
    if d2 != d0 and d2:
        words.append(_plural(abs(d2), "a piece " + ("closes off from" if d2 > 0 else "opens onto") + " the box boundary",
                             "pieces " + ("close off from" if d2 > 0 else "open onto") + " the box boundary"))
    return "; ".join(words) or "the surface changes"


class Topology:
    """Critical points of a volume's trilinear field and the topology of its isosurfaces.

    Built by :func:`topology`. Values are those of the samples as the kernel draws them
    (rounded to float32), with equal samples ordered by index (:mod:`.field`). ``resolved``
    is False (with a :class:`TopologyWarning`) where float64 could not place every critical
    point: the changes of the Euler characteristic they make do not add up to the box's.
    """

    def __init__(self, volume: Volume) -> None:
        self.volume = volume
        f = perturbed(volume.values)
        cs = critical_set(f)
        # the changes of chi over all critical points must add up to chi(box) = 1; in float64
        # they may not where neighbouring samples differ by far more than the tie-break's steps
        self.resolved = bool(cs.upper_change.sum() == 1 and cs.lower_change.sum() == 1)
        if not self.resolved:
            warnings.warn(f"{volume.source}: the topology is not resolved in float64 (samples beside a plateau of "
                          "equal values differ from it by over about 1e12 times the plateau's gap to its next "
                          "value); Betti numbers may be off", TopologyWarning, stacklevel=3)
        self._steps = steps(f, cs)
        self._field = f
        world = volume.grid_to_world
        points = np.zeros(len(cs.value), dtype=POINT_FIELDS)
        points["position"] = cs.position @ world[:3, :3].T + world[:3, 3]
        for name in ("value", "kind", "index", "location", "boundary"):
            points[name] = getattr(cs, name)
        self.critical_points = points[np.argsort(cs.value, kind="stable")]
        self._range = (float(f.min()), float(f.max()))

    def merge_tree(self, which: str = "join") -> np.ndarray:
        """The join tree (``"join"``: components of ``{f >= c}`` as ``c`` falls, leaves at the
        maxima) or the split tree (``"split"``: of ``{f <= c}`` as ``c`` rises, leaves at the
        minima) of the field within the box: the two halves of its contour tree. A structured
        array, one row per node: ``value``, ``kind`` (``"maximum"``/``"minimum"`` at leaves,
        ``"join"`` where components meet), ``position`` (world; the extremum's sample, or the
        critical point at the join's value) and ``parent`` (row index; -1 at a root: one per
        component that never meets another in the box)."""
        if which not in ("join", "split"):
            raise ValueError(f"which: expected 'join' or 'split', got {which!r}")
        sign = 1.0 if which == "join" else -1.0
        vertex, value, parent = merge_tree(sign * self._field.ravel(), self._steps.graphs[which])
        value = sign * value
        rows = np.zeros(len(value), dtype=[("value", np.float64), ("kind", "<U7"), ("position", np.float64, (3,)),
                                           ("parent", np.int64)])
        rows["value"], rows["parent"] = value, parent
        leaf = vertex >= 0
        rows["kind"] = np.where(leaf, "maximum" if which == "join" else "minimum", "join")
        world = self.volume.grid_to_world
        zyx = np.stack(np.unravel_index(vertex[leaf], self._field.shape), axis=1)
        rows["position"][leaf] = zyx[:, ::-1] @ world[:3, :3].T + world[:3, 3]
        at = {float(v): p for v, p in zip(self.critical_points["value"], self.critical_points["position"])}
        rows["position"][~leaf] = [at.get(float(v), np.full(3, np.nan)) for v in value[~leaf]]
        return rows

    @property
    def value_range(self) -> tuple[float, float]:
        """Smallest and largest sample."""
        return self._range

    def betti(self, iso: float) -> tuple[int, int, int]:
        """``(b0, b1, b2)`` of the surface ``{f = iso}`` within the grid box: its components,
        independent loops (twice the genus for closed surfaces), and closed components (those
        that do not meet the box's boundary). A sphere gives (1, 0, 1), a torus (1, 2, 1), two
        spheres (2, 0, 2), a disk cut off by the box (1, 0, 0). Samples equal to ``iso``
        count as above it."""
        iso = float(iso)
        if not np.isfinite(iso):
            raise ValueError(f"iso: expected a finite number, got {iso}")
        return self._steps.at(iso)

    @functools.cached_property
    def changes(self) -> list[Change]:
        """The values where the Betti numbers change, in increasing order, with what changes.

        Changes with no float32 value between them (the kernel's samples and iso value are
        float32), such as those of a plateau of equal samples ordered by the tie-break, are one
        change, at the first one's value."""
        s = self._steps
        differ = np.flatnonzero(np.any(s.betti[1:] != s.betti[:-1], axis=1))
        if not len(differ):
            return []
        rounded = s.levels[differ].astype(np.float32)
        up, down = np.float32(np.inf), np.float32(-np.inf)
        # a group starts where a float32 value lies between a change and the one before it
        starts = np.flatnonzero(np.concatenate([[True], rounded[1:] > np.nextafter(rounded[:-1], up)]))
        stops = np.append(starts[1:], len(differ)) - 1
        before, after = s.betti[differ[starts]], s.betti[differ[stops] + 1]
        flags = {name: np.logical_or.reduceat(at[differ], starts) for name, at in s.events.items()}
        below, above = np.nextafter(rounded[starts], down), np.nextafter(rounded[stops], up)
        out: list[Change] = []
        for g in np.flatnonzero(np.any(before != after, axis=1)):
            b, a = tuple(int(v) for v in before[g]), tuple(int(v) for v in after[g])
            kinds = {name for name, f in flags.items() if f[g]}
            out.append(Change(float(rounded[starts[g]]), b, a, _describe(b, a, kinds), float(below[g]),
                              float(above[g])))
        return out

    def intervals(self, lo: float = -np.inf, hi: float = np.inf) -> list[tuple[float, float, tuple[int, int, int]]]:
        """The stable intervals ``(start, stop, betti)`` between consecutive changes that meet
        ``[lo, hi]``, clipped to the sample range."""
        edges = np.concatenate([[self._range[0]], np.asarray(self.changes, np.float64), [self._range[1]]])
        start, stop = edges[:-1], edges[1:]
        keep = (stop >= lo) & (start <= hi) & (stop > start)
        s = self._steps
        betti = s.betti[np.searchsorted(s.levels, 0.5 * (start[keep] + stop[keep]), side="left")]
        return [(float(a), float(b), tuple(int(v) for v in t)) for a, b, t in zip(start[keep], stop[keep], betti)]


def topology(data, spacing: Sequence[float] | float = (1, 1, 1), offset: Sequence[float] = (0, 0, 0)) -> Topology:
    """The :class:`Topology` of ``data``: a :class:`~mitsuba_trilinear.Volume` or a ``[z, y, x]``
    array with ``spacing`` and ``offset`` (world units, as for ``Isosurface``)."""
    if isinstance(data, Volume) and (np.any(np.asarray(spacing) != 1) or np.any(np.asarray(offset) != 0)):
        raise ValueError("spacing/offset: a Volume carries its own; do not pass them as well")
    try:
        import scipy.sparse.csgraph  # noqa: F401  (the merges: Kruskal's algorithm)
    except ImportError:
        raise ImportError('topology needs scipy: pip install "mitsuba-trilinear[topology]"') from None
    volume = as_volume(data, spacing, offset)
    if not np.all(np.isfinite(volume.values)):
        raise ValueError(f"{volume.source}: topology needs finite samples (NaN or inf found)")
    return Topology(volume)


__all__ = ["Change", "Topology", "TopologyWarning", "topology"]
