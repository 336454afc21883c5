"""The Betti numbers of the level sets as step functions of the level, from the critical set.

Components of the superlevel set ``U(c) = {f >= c}`` (in the box ``B``): every vertex points to
its highest neighbour above it. Along these pointers values rise, so each tree of the forest
is connected at every level above its lowest vertex and ends at a maximum; the components of
``U(c)`` are the trees whose maximum is above ``c``, joined by the merges of the critical set
(a maximum spanning forest over the trees, Kruskal's algorithm through scipy). The same with
one more node for the box's boundary, joined to each tree at the highest boundary vertex the
tree holds, counts the components that do not touch the boundary. The Euler characteristic
of ``U(c)`` is the sum of the critical points' changes above ``c``. The sublevel set
``L(c) = {f < c}`` is the same for ``-f``.

Then for the surface ``S = {f = c}`` within the box (Mayer-Vietoris on ``B = U ∪ L``, with
``B`` contractible): ``b0(S) = b0(U) + b0(L) - 1``, ``b2(S)`` = the components of ``U`` and
of ``L`` that do not touch the boundary (closed surfaces around them), and
``chi(S) = chi(U) + chi(L) - 1``, which gives ``b1(S)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .critical import CriticalSet


@dataclass
class Steps:
    """Betti numbers of ``{f = c}`` on the intervals between the event levels ``levels``:
    ``betti[j]`` holds for ``levels[j - 1] < c <= levels[j]`` (``betti[0]``: below all,
    ``betti[-1]``: above all)."""

    levels: np.ndarray  # (m,) sorted
    betti: np.ndarray  # (m + 1, 3) int64
    upper: np.ndarray  # (m + 1, 3): b0, components off the boundary, chi of {f >= c}
    lower: np.ndarray  # the same for {f < c}
    events: dict[str, np.ndarray]  # per level: whether a "maximum", "minimum", "upper merge", "lower merge" is there
    graphs: dict[str, tuple]  # "join", "split": (extremum vertices, tree a, tree b, level of -f for split)

    def at(self, c: float) -> tuple[int, int, int]:
        j = int(np.searchsorted(self.levels, c, side="left"))
        return tuple(int(v) for v in self.betti[j])


def _forest_roots(g: np.ndarray) -> np.ndarray:
    """Flat index of the maximum each vertex's chain of highest-higher-neighbour pointers ends at."""
    best = g.copy()
    target = np.arange(g.size, dtype=np.int64).reshape(g.shape)
    index = target.copy()
    for axis in range(3):
        for here, there in ((slice(None, -1), slice(1, None)), (slice(1, None), slice(None, -1))):
            h, t = [slice(None)] * 3, [slice(None)] * 3
            h[axis], t[axis] = here, there
            h, t = tuple(h), tuple(t)
            higher = g[t] > best[h]
            best[h] = np.where(higher, g[t], best[h])
            target[h] = np.where(higher, index[t], target[h])
    parent = target.ravel()
    while True:  # pointer jumping: log(depth) passes
        grand = parent[parent]
        if np.array_equal(grand, parent):
            return parent
        parent = grand


def _spanning_levels(nodes: int, a: np.ndarray, b: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Levels of the edges of a maximum spanning forest (Kruskal, highest level first)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    keep = a != b
    a, b, level = a[keep], b[keep], level[keep]
    if not len(level):
        return np.zeros(0)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.argsort(-level, kind="stable")
    _, first = np.unique(lo[order] * np.int64(nodes) + hi[order], return_index=True)
    chosen = order[first]  # one edge per pair: its highest
    ranked = chosen[np.argsort(-level[chosen], kind="stable")]
    weight = np.arange(1, len(ranked) + 1, dtype=np.float64)  # scipy: positive, lowest first
    tree = minimum_spanning_tree(coo_matrix((weight, (lo[ranked], hi[ranked])), shape=(nodes, nodes)).tocsr())
    return level[ranked][tree.tocoo().data.astype(np.int64) - 1]


def _components(g: np.ndarray, merges, on_boundary: np.ndarray):
    """Births (maxima), merge levels, and merge levels with the boundary node, of ``{g >= c}``."""
    root = _forest_roots(g)
    flat = g.ravel()
    maxima = np.flatnonzero(root == np.arange(root.size))
    node = np.full(root.size, -1, np.int64)
    node[maxima] = np.arange(len(maxima))
    a, b, level = merges
    ta, tb = node[root[a]], node[root[b]]
    merged = _spanning_levels(len(maxima), ta, tb, level)
    edge = flat[on_boundary]
    tree = node[root[np.flatnonzero(on_boundary)]]
    touch = np.full(len(maxima), -np.inf)
    np.maximum.at(touch, tree, edge)
    touching = np.flatnonzero(np.isfinite(touch))
    box = len(maxima)  # the boundary's node
    merged_box = _spanning_levels(len(maxima) + 1, np.concatenate([ta, touching]),
                                  np.concatenate([tb, np.full(len(touching), box)]),
                                  np.concatenate([level, touch[touching]]))
    return flat[maxima], merged, merged_box, (maxima, ta, tb, level)


def _box_boundary(shape) -> np.ndarray:
    inner = np.zeros(shape, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    return ~inner.ravel()


def steps(f: np.ndarray, cs: CriticalSet) -> Steps:
    """The step functions of the level sets of the tie-broken field ``f`` with critical set ``cs``."""
    boundary = _box_boundary(f.shape)
    up_births, up_merged, up_box, up_graph = _components(f, cs.upper_merges, boundary)
    a, b, level = cs.lower_merges
    low_births, low_merged, low_box, low_graph = _components(-f, (a, b, -level), boundary)
    low_births, low_merged, low_box = -low_births, -low_merged, -low_box

    levels = np.unique(np.concatenate([up_births, up_merged, up_box, low_births, low_merged, low_box, cs.value]))
    m = len(levels)

    def below(values, weights=None) -> np.ndarray:
        """Sum of ``weights`` (1) over the events below interval j, for j = 0..m."""
        pos = np.searchsorted(levels, values, side="left")
        hist = np.bincount(pos, weights=weights, minlength=m)[:m]
        return np.concatenate([[0], np.cumsum(hist)]).astype(np.int64)

    def above(values, weights=None) -> np.ndarray:
        total = len(values) if weights is None else int(np.sum(weights))
        return total - below(values, weights)

    b0_u = above(up_births) - above(up_merged)
    free_u = above(up_births) - above(up_box)  # components of U not touching the boundary
    chi_u = above(cs.value, cs.upper_change.astype(np.float64))
    b0_l = below(low_births) - below(low_merged)
    free_l = below(low_births) - below(low_box)
    chi_l = below(cs.value, cs.lower_change.astype(np.float64))

    present = (b0_u > 0) & (b0_l > 0)
    b0 = np.where(present, b0_u + b0_l - 1, 0)
    b2 = np.where(present, free_u + free_l, 0)
    chi = np.where(present, chi_u + chi_l - 1, 0)
    betti = np.stack([b0, b0 + b2 - chi, b2], axis=1)
    events = {}
    for name, at in (("maximum", up_births), ("minimum", low_births), ("upper merge", up_merged),
                     ("lower merge", low_merged)):
        events[name] = np.zeros(m, bool)
        events[name][np.searchsorted(levels, at)] = True  # each is one of the levels
    return Steps(levels, betti, np.stack([b0_u, free_u, chi_u], axis=1), np.stack([b0_l, free_l, chi_l], axis=1),
                 events, {"join": up_graph, "split": low_graph})


def merge_tree(g: np.ndarray, graph):
    """The merge tree of the superlevel sets of ``g`` (flat; ``-f`` gives the split tree of
    ``f``'s sublevel sets) from its forest graph (:func:`_components`): leaves at the maxima, a
    node where components join. Returns ``vertex`` (the maximum's flat index, -1 at joins),
    ``value`` (of ``g``) and ``parent`` (-1 at roots) per node, leaves first, joins in the
    sweep's order (Kruskal with union-find)."""
    extrema, ta, tb, level = graph
    keep = ta != tb
    ta, tb, level = ta[keep], tb[keep], level[keep]
    order = np.argsort(-level, kind="stable")
    count = len(extrema)
    uf = list(range(count))
    top = list(range(count))  # the tree node at the top of each component
    values = list(g[extrema])
    parent = [-1] * count

    def find(i: int) -> int:
        while uf[i] != i:
            uf[i] = uf[uf[i]]
            i = uf[i]
        return i

    for e in order:
        ra, rb = find(int(ta[e])), find(int(tb[e]))
        if ra == rb:
            continue
        node = len(values)
        values.append(float(level[e]))
        parent.append(-1)
        parent[top[ra]] = parent[top[rb]] = node
        uf[rb] = ra
        top[ra] = node
    vertex = np.concatenate([extrema, np.full(len(values) - count, -1)])
    return vertex, np.asarray(values), np.asarray(parent, np.int64)
