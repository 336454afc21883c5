"""An independent count of the topology of ``{f = iso}`` for ``tests/test_topology.py``.

The trilinear interpolant is sampled on a grid ``k`` times finer (exact: restricted to a sub-box
a trilinear is trilinear, so the fine grid's interpolant is the same function); scikit-image's
marching cubes (Lewiner's topology-correct tables for the trilinear interpolant) extracts the
surface; its components, Euler characteristic V - E + F and closed components (no edge used
by one triangle only) give the Betti numbers.
"""

from __future__ import annotations

import numpy as np


def upsample(values: np.ndarray, k: int) -> np.ndarray:
    """The trilinear interpolant of ``values`` at ``k`` times the sample density (float64)."""
    v = np.asarray(values, np.float64)
    for axis in range(3):
        n = v.shape[axis]
        t = np.linspace(0, n - 1, (n - 1) * k + 1)
        i = np.minimum(t.astype(np.int64), n - 2)
        w = (t - i).reshape([-1 if a == axis else 1 for a in range(3)])
        v = np.take(v, i, axis=axis) * (1 - w) + np.take(v, i + 1, axis=axis) * w
    return v


def mesh_betti(verts: np.ndarray, faces: np.ndarray) -> tuple[int, int, int]:
    """Betti numbers of a triangle mesh: components, loops, closed components."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not len(faces):
        return 0, 0, 0
    # one vertex per position (marching cubes may repeat those on cell faces), no collapsed triangles
    _, first, same = np.unique(np.round(verts, 9), axis=0, return_index=True, return_inverse=True)
    faces = same.ravel()[faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])]
    verts = verts[first]
    n = len(verts)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, uses = np.unique(edges, axis=0, return_counts=True)
    graph = coo_matrix((np.ones(len(unique)), (unique[:, 0], unique[:, 1])), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    comps = np.unique(label[used])
    v = np.bincount(label[used], minlength=count)
    e = np.bincount(label[unique[:, 0]], minlength=count)
    f = np.bincount(label[faces[:, 0]], minlength=count)
    open_comp = np.zeros(count, bool)
    open_comp[label[unique[uses == 1, 0]]] = True
    chi = int((v - e + f)[comps].sum())
    b0 = len(comps)
    b2 = int((~open_comp[comps]).sum())
    return b0, b0 + b2 - chi, b2


def fine_betti(values: np.ndarray, iso: float, k: int = 6) -> tuple[int, int, int]:
    """Betti numbers of ``{f = iso}`` from marching cubes on the ``k``-times finer samples."""
    from skimage.measure import marching_cubes

    fine = upsample(values, k)
    if not fine.min() < iso < fine.max():
        return 0, 0, 0
    # a fine sample at iso (within rounding) makes collapsed triangles: callers pass an iso away
    # from the changes, so a nudge of 1e-7 of the value range changes nothing
    while np.any(np.abs(fine - iso) <= 1e-9 * np.ptp(fine)):
        iso += 1e-7 * np.ptp(fine)
    verts, faces, _, _ = marching_cubes(fine, iso, method="lewiner", allow_degenerate=False)
    return mesh_betti(verts, faces)
