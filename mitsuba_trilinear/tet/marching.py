"""Marching tetrahedra: the triangles of a tetrahedral mesh's isosurface (a baseline and a test oracle)."""

from __future__ import annotations

import numpy as np

from ..volume import validate_iso
from .mesh import TetMesh


# Local edges of a tet and, per inside/outside case (bit i = vertex i has
# f >= iso), the cut edges of its 1 or 2 triangles (-1 pads).
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


def _case_table() -> np.ndarray:
    edge = {(int(a), int(b)): n for n, (a, b) in enumerate(_EDGES)}

    def e(a: int, b: int) -> int:
        return edge[(min(a, b), max(a, b))]

    table = np.full((16, 2, 3), -1, dtype=np.int64)
    for case in range(1, 15):
        inside = [v for v in range(4) if case >> v & 1]
        outside = [v for v in range(4) if not case >> v & 1]
        if len(inside) in (1, 3):
            lone, others = (inside[0], outside) if len(inside) == 1 else (outside[0], inside)
            table[case, 0] = [e(lone, o) for o in others]
        else:  # quad ac, ad, bd, bc (consecutive edges share a vertex), cut along ac-bd
            (a, b), (c, d) = inside, outside
            table[case, 0] = [e(a, c), e(a, d), e(b, d)]
            table[case, 1] = [e(a, c), e(b, d), e(b, c)]
    return table


_CASES = _case_table()


def marching_tetrahedra(mesh: TetMesh, iso: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact isosurface ``f = iso`` of the piecewise-linear field as triangles.

    Returns ``(vertices (V, 3) float64, triangles (F, 3) int64)``. Each cut
    tet gives 1 triangle (one vertex on its own side) or 2 (a planar quad).
    Vertices lie on mesh edges and are shared between the tets around an
    edge, so the surface is indexed and watertight inside the mesh. Triangle
    normals ``(b-a) x (c-a)`` point along ``-grad f`` (out of ``f >= iso``).
    Where ``iso`` equals a vertex value, zero-area triangles can appear.
    """
    iso = validate_iso(iso)
    vals = mesh.values[mesh.tets]
    finite = np.all(np.isfinite(vals), axis=1)
    case = ((vals >= iso) * np.array([1, 2, 4, 8])).sum(axis=1)
    cut = np.flatnonzero(finite & (case > 0) & (case < 15))
    local = _CASES[case[cut]].reshape(-1, 3)  # (2 * cut, 3) local edge ids
    owner = np.repeat(cut, 2)
    real = local[:, 0] >= 0
    local, owner = local[real], owner[real]
    ends = mesh.tets[owner[:, None, None], _EDGES[local]]  # (F, 3, 2) global edge ends
    a, b = ends.min(axis=2).astype(np.int64), ends.max(axis=2).astype(np.int64)
    keys, inverse = np.unique(a * mesh.num_points + b, return_inverse=True)
    ka, kb = keys // mesh.num_points, keys % mesh.num_points
    fa, fb = mesh.values[ka], mesh.values[kb]
    # one endpoint has f >= iso, the other f < iso, so fb != fa
    w = (iso - fa) / (fb - fa)
    verts = mesh.points[ka] + w[:, None] * (mesh.points[kb] - mesh.points[ka])
    tris = inverse.reshape(-1, 3).astype(np.int64)
    v0, v1, v2 = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    normal = np.cross(v1 - v0, v2 - v0)
    flip = np.einsum("ij,ij->i", normal, mesh.tet_gradients()[owner]) > 0
    tris[flip, 1], tris[flip, 2] = tris[flip, 2], tris[flip, 1].copy()
    return verts, tris
