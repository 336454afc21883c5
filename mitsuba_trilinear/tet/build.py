"""Tetrahedral meshes built from other data: scattered samples (Delaunay) and regular grids."""

from __future__ import annotations

from itertools import permutations

import numpy as np

from ..checks import as_triple
from ..volume import validate_values
from .mesh import _FLAT, _TET_EXTRA, TetMesh, TetMeshError, _bbox, _points, _prefix, _signed_det, _values


def radius_ratio(points, tets) -> np.ndarray:
    """(T,) shape quality ``3 * r_in / r_circ`` of each tet: 1 for a regular
    tet, tending to 0 as it flattens (slivers, needles, caps); 0 for a flat one."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets)
    p0 = p[t[:, 0]]
    a, b, c = p[t[:, 1]] - p0, p[t[:, 2]] - p0, p[t[:, 3]] - p0
    bc, ca, ab = np.cross(b, c), np.cross(c, a), np.cross(a, b)
    det = np.einsum("ij,ij->i", a, bc)
    # the three faces at p0 have area |b x c|/2 etc.; the fourth |(b-a) x (c-a)|/2 = |bc + ca + ab|/2
    area = 0.5 * (np.linalg.norm(bc, axis=1) + np.linalg.norm(ca, axis=1) + np.linalg.norm(ab, axis=1)
                  + np.linalg.norm(bc + ca + ab, axis=1))
    r_in = np.abs(det) / (2.0 * area)  # 3 V / area with V = |det| / 6
    centre = (np.sum(a * a, axis=1)[:, None] * bc + np.sum(b * b, axis=1)[:, None] * ca
              + np.sum(c * c, axis=1)[:, None] * ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_circ = np.linalg.norm(centre, axis=1) / (2.0 * np.abs(det))
        q = 3.0 * r_in / r_circ
    return np.where(np.isfinite(q), q, 0.0)


def from_scattered(points, values, min_quality: float = 1e-3, source: str = "scattered points") -> TetMesh:
    """Delaunay-tetrahedralise scattered samples (``scipy.spatial.Delaunay``).

    Slivers are dropped: every tet whose :func:`radius_ratio` is below
    ``min_quality`` (the Delaunay tets of nearly coplanar or cospherical
    points are flat, and their gradients would be noise), as are tets that
    :class:`TetMesh` would reject as degenerate, whatever ``min_quality``. The
    field is undefined (no hits) where a tet was dropped; the count is in the
    result's ``dropped``. Points Qhull leaves out (duplicates) stay unused.
    ``min_quality=0`` keeps every non-degenerate tet.
    """
    where = _prefix(source)
    p = _points(points, where)
    v = _values(values, p.shape[0], where)
    try:
        q_min = float(min_quality)
    except (TypeError, ValueError):
        raise TetMeshError(f"min_quality: expected a number in [0, 1], got {min_quality!r}") from None
    if not 0.0 <= q_min <= 1.0:
        raise TetMeshError(f"min_quality: expected a number in [0, 1], got {q_min}")
    if p.shape[0] < 4:
        raise TetMeshError(f"{where}points: a tetrahedralisation needs at least 4 points, got {p.shape[0]}")
    try:
        from scipy.spatial import Delaunay
    except ImportError:
        raise TetMeshError(f"from_scattered needs scipy: {_TET_EXTRA}") from None
    try:
        tets = Delaunay(p).simplices
    except Exception as exc:  # noqa: BLE001 (QhullError; its type moved between scipy versions)
        raise TetMeshError(f"{where}points: Delaunay tetrahedralisation failed (all points coplanar?): {exc}") from None
    lo, hi = _bbox(p, tets)
    flat = np.abs(_signed_det(p, tets)) / 6.0 <= _FLAT * float(np.linalg.norm(hi - lo)) ** 3
    keep = ~flat & (radius_ratio(p, tets) >= q_min)
    if not keep.any():
        raise TetMeshError(
            f"{where}min_quality: all {tets.shape[0]} Delaunay tets have radius ratio below {q_min:g} "
            "or are degenerate (points nearly coplanar?)"
        )
    return TetMesh(p, tets[keep], v, source=source, dropped=int((~keep).sum()))


# The 6 tets of a cube around its main diagonal (0,0,0)-(1,1,1): one per
# axis order, walking one step along each axis in turn. Every cube face is
# cut along its diagonal from the face's low corner, the same in both cubes
# that share it, so the tets conform across cubes.
def _cube_corners() -> np.ndarray:
    corners = []
    for order in permutations(range(3)):
        step = np.zeros((4, 3), dtype=np.int64)
        for n, axis in enumerate(order):
            step[n + 1:, axis] += 1
        odd = sum(order[i] > order[j] for i in range(3) for j in range(i + 1, 3)) % 2
        if odd:  # swap locals 1 and 2 to keep the orientation positive (local 0 and 3 stay the diagonal)
            step[[1, 2]] = step[[2, 1]]
        corners.append(step)
    return np.array(corners)  # (6, 4, 3) offsets (di, dj, dk)


_CUBE_CORNERS = _cube_corners()


def cube_grid_tets(values_zyx, spacing=(1.0, 1.0, 1.0), offset=(0.0, 0.0, 0.0)) -> TetMesh:
    """A regular grid as a conforming tet mesh, 6 tets per cube.

    Sample ``values_zyx[k, j, i]`` becomes point ``k*ny*nx + j*nx + i`` at
    ``offset + (i*sx, j*sy, k*sz)``. Tet ``6*c + m`` is the ``m``-th tet of
    cube ``c = (k*(ny-1) + j)*(nx-1) + i``; its local vertices 0 and 3 are
    the cube's corners (i, j, k) and (i+1, j+1, k+1).
    """
    vals = validate_values(values_zyx, "values_zyx")
    sp = np.asarray(as_triple(spacing, "spacing", True))
    off = np.asarray(as_triple(offset, "offset", False))
    nz, ny, nx = vals.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    points = off + np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1) * sp
    k, j, i = (a.ravel() for a in np.meshgrid(np.arange(nz - 1), np.arange(ny - 1), np.arange(nx - 1), indexing="ij"))
    c = _CUBE_CORNERS
    tets = ((k[:, None, None] + c[None, :, :, 2]) * ny + (j[:, None, None] + c[None, :, :, 1])) * nx \
        + (i[:, None, None] + c[None, :, :, 0])
    return TetMesh(points, tets.reshape(-1, 4), vals.astype(np.float64).ravel(), source="cube grid")
