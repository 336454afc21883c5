"""Tetrahedral meshes with one scalar per vertex: validation, adjacency, and
float64 references for their isosurfaces.

Inside each tetrahedron the field is the linear interpolant of its 4 vertex
values, so the whole mesh carries a continuous piecewise-linear field whose
gradient is constant per tet. Along a ray the field is linear in ``t`` inside
every tet, and the isosurface within a tet is a plane piece (a triangle or a
quad).

Conventions
-----------
* ``points`` (P, 3) float64, ``tets`` (T, 4) int32, ``values`` (P,) float64.
* Every stored tet is positively oriented: ``det[p1-p0, p2-p0, p3-p0] > 0``.
  Tets given the other way round are stored with local vertices 2 and 3
  swapped (not an error).
* Local face ``i`` of a tet is the face opposite local vertex ``i``;
  :data:`FACE_VERTICES` lists its vertices ordered so that
  ``(b-a) x (c-a)`` points out of the tet.
* Non-finite values (NaN, +-inf) are allowed: a tet touching one carries no
  field and never produces a crossing or a triangle.
* Rays are ``o + t*d``; ``d`` need not be unit length. A *crossing* is a
  ``t`` where ``f - iso`` changes sign, ``f >= iso`` counting as inside.

Constructors: :func:`tet_mesh` (arrays), :func:`from_scattered` (Delaunay of
scattered samples), :func:`load_tet_mesh` (files through meshio) and
:func:`cube_grid_tets` (a regular grid cut into 6 tets per cube).
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import sys
from dataclasses import dataclass, field
from itertools import permutations
from pathlib import Path

import numpy as np

from .loaders import VolumeFileError
from .volume import _as_triple, validate_iso, validate_values

__all__ = [
    "FACE_VERTICES",
    "TetMesh",
    "TetMeshError",
    "TetMeshFileError",
    "tet_mesh",
    "from_scattered",
    "load_tet_mesh",
    "cube_grid_tets",
    "radius_ratio",
    "marching_tetrahedra",
    "reference_first_hits",
]

#: Local vertices of face ``i`` (opposite vertex ``i``), ordered so that
#: ``(b-a) x (c-a)`` points out of a positively oriented tet.
FACE_VERTICES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

# Up to this many points a sorted face packs into one int64 key (P**3 < 2**63).
_PACKED_MAX_POINTS = 2_000_000

# Degeneracy threshold: |volume| <= _FLAT * (bbox diagonal)^3.
_FLAT = 1e-12

_TET_EXTRA = 'pip install "mitsuba-trilinear[tet]"'


class TetMeshError(ValueError):
    """Tetrahedral mesh data is malformed (shape, dtype, range, geometry)."""


class TetMeshFileError(TetMeshError, VolumeFileError):
    """A mesh file is missing, unreadable, or holds no usable tetrahedra."""


def _prefix(source: str) -> str:
    return "" if source == "arrays" else f"{source}: "


def _real_array(x, name: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(x)
    except Exception as exc:  # e.g. ragged nested lists
        raise TetMeshError(f"{where}{name}: cannot be read as an array ({exc})") from None
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise TetMeshError(f"{where}{name}: expected real numbers, got dtype {arr.dtype}")
    return arr


def _points(x, where: str, name: str = "points") -> np.ndarray:
    arr = _real_array(x, name, where)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise TetMeshError(f"{where}{name}: expected shape (P, 3), got {arr.shape}")
    arr = np.array(arr, dtype=np.float64)  # a private copy: the mesh marks it read-only
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise TetMeshError(
            f"{where}{name}: expected finite coordinates, got {int(bad.sum())} non-finite point(s), "
            f"the first is point {first} = {tuple(arr[first])}"
        )
    return arr


def _values(x, count: int, where: str) -> np.ndarray:
    arr = _real_array(x, "values", where)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape != (count,):
        raise TetMeshError(f"{where}values: expected shape ({count},) (one value per point), got {arr.shape}")
    return np.array(arr, dtype=np.float64)


def _signed_det(p: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """``det[p1-p0, p2-p0, p3-p0]`` (6 x signed volume) per tet."""
    p0 = p[tets[:, 0]]
    a, b, c = p[tets[:, 1]] - p0, p[tets[:, 2]] - p0, p[tets[:, 3]] - p0
    return np.einsum("ij,ij->i", a, np.cross(b, c))


def _bbox(p: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = p[np.unique(tets)]
    return used.min(axis=0), used.max(axis=0)


def _match_faces(tets: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour tet and its local face across every local face, by sorting
    the faces' sorted vertex triples so that shared faces end up adjacent."""
    T = tets.shape[0]
    oriented = tets[:, FACE_VERTICES].reshape(-1, 3).astype(np.int64)  # row 4*t + i, outward order
    faces = np.sort(oriented, axis=1)
    P = int(tets.max()) + 1
    if P <= _PACKED_MAX_POINTS:  # P**3 fits int64: one packed key sorts much faster than 3 keys
        packed = (faces[:, 0] * P + faces[:, 1]) * P + faces[:, 2]
        order = np.argsort(packed, kind="stable")
        packed = packed[order]
        same = packed[1:] == packed[:-1]
    else:
        order = np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0]))
        same = np.all(faces[order[1:]] == faces[order[:-1]], axis=1)
    triple = same[1:] & same[:-1]
    if triple.any():
        face = faces[order[int(np.flatnonzero(triple)[0]) + 1]]
        sharing = np.flatnonzero(np.all(faces == face, axis=1)) // 4
        raise TetMeshError(
            f"{where}tets: non-manifold face {tuple(int(v) for v in face)}: shared by "
            f"{sharing.size} tets ({', '.join(str(int(t)) for t in sharing[:6])}), expected at most 2"
        )
    first, second = order[:-1][same], order[1:][same]
    neighbors = np.full(4 * T, -1, dtype=np.int32)
    neighbor_face = np.full(4 * T, -1, dtype=np.int8)
    neighbors[first], neighbors[second] = second // 4, first // 4
    neighbor_face[first], neighbor_face[second] = second % 4, first % 4

    # Two positively oriented tets on opposite sides of a face list it in
    # opposite orientations (odd and even permutations of the sorted triple);
    # the same orientation means they overlap.
    x, y, z = oriented[first].T
    p_first = (x > y) ^ (x > z) ^ (y > z)
    x, y, z = oriented[second].T
    overlap = p_first == ((x > y) ^ (x > z) ^ (y > z))
    if overlap.any():
        k = int(np.flatnonzero(overlap)[0])
        face = tuple(int(v) for v in faces[first[k]])
        raise TetMeshError(
            f"{where}tets: tets {first[k] // 4} and {second[k] // 4} lie on the same side of their shared "
            f"face {face}, so they overlap (expected a conforming mesh)"
        )
    return neighbors.reshape(T, 4), neighbor_face.reshape(T, 4)


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class TetMesh:
    """A validated tetrahedral mesh with one scalar per vertex.

    Parameters
    ----------
    points : (P, 3) array_like
        Finite vertex positions (stored as float64).
    tets : (T, 4) integer array_like
        Vertex indices per tet, 4 distinct ones in ``[0, P)``. Stored as
        int32, each row positively oriented (vertices 2 and 3 swapped where
        the input was inverted).
    values : (P,) array_like
        Field value per point (float64); non-finite values disable every tet
        that touches them.
    source : str
        Where the mesh came from (a file name, or ``"arrays"``), for messages.
    dropped : int
        Tets the constructor left out (:func:`from_scattered`'s slivers).

    Validation raises :class:`TetMeshError` for: wrong shapes or dtypes,
    non-finite points, indices out of range, a repeated vertex in a tet,
    degenerate tets (``|volume| <= 1e-12 * d^3`` with ``d`` the diagonal of
    the used points' bounding box), faces shared by more than 2 tets, and
    two tets on the same side of a shared face (overlap).

    Derived attributes: ``neighbors`` (T, 4) int32, the tet across local face
    ``i`` (-1 on the boundary); ``neighbor_face`` (T, 4) int8, that face's
    local index in the neighbour (-1 on the boundary), so that
    ``neighbors[neighbors[t, i], neighbor_face[t, i]] == t``; ``bbox``, the
    (min, max) corners of the points the tets use. All arrays are read-only.
    Meshes compare by identity.
    """

    points: np.ndarray
    tets: np.ndarray
    values: np.ndarray
    source: str = "arrays"
    dropped: int = 0
    neighbors: np.ndarray = field(init=False, repr=False)
    neighbor_face: np.ndarray = field(init=False, repr=False)
    bbox: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        where = _prefix(self.source)
        p = _points(self.points, where)
        P = p.shape[0]
        t = _real_array(self.tets, "tets", where)
        if not np.issubdtype(t.dtype, np.integer):
            raise TetMeshError(f"{where}tets: expected integer vertex indices, got dtype {t.dtype}")
        if t.ndim != 2 or t.shape[1] != 4 or t.shape[0] == 0:
            raise TetMeshError(f"{where}tets: expected shape (T, 4) with T >= 1, got {t.shape}")
        if P > np.iinfo(np.int32).max:
            raise TetMeshError(f"{where}points: at most {np.iinfo(np.int32).max} points fit int32 indices, got {P}")
        bad = np.any((t < 0) | (t >= P), axis=1)
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise TetMeshError(
                f"{where}tets: expected vertex indices in [0, {P - 1}] ({P} points), got tet {first} = "
                f"{tuple(int(v) for v in t[first])} ({int(bad.sum())} tet(s) out of range)"
            )
        t = np.array(t, dtype=np.int32)
        s = np.sort(t, axis=1)
        repeated = np.any(s[:, 1:] == s[:, :-1], axis=1)
        if repeated.any():
            first = int(np.flatnonzero(repeated)[0])
            raise TetMeshError(
                f"{where}tets: expected 4 distinct vertices per tet, got tet {first} = "
                f"{tuple(int(v) for v in t[first])} ({int(repeated.sum())} tet(s) repeat a vertex)"
            )
        v = _values(self.values, P, where)

        lo, hi = _bbox(p, t)
        diag = float(np.linalg.norm(hi - lo))
        det = _signed_det(p, t)
        flat = np.abs(det) / 6.0 <= _FLAT * diag**3
        if flat.any():
            first = int(np.flatnonzero(flat)[0])
            raise TetMeshError(
                f"{where}tets: {int(flat.sum())} degenerate tet(s) (|volume| <= {_FLAT:g} * bbox diagonal^3 = "
                f"{_FLAT * diag**3:.3g}), the first is tet {first} = {tuple(int(x) for x in t[first])} "
                f"with volume {det[first] / 6.0:.3g}"
            )
        inverted = det < 0
        t[inverted, 2], t[inverted, 3] = t[inverted, 3], t[inverted, 2].copy()

        neighbors, neighbor_face = _match_faces(t, where)
        for name, arr in (("points", p), ("tets", t), ("values", v), ("neighbors", neighbors),
                          ("neighbor_face", neighbor_face)):
            object.__setattr__(self, name, _readonly(arr))
        object.__setattr__(self, "bbox", (_readonly(lo), _readonly(hi)))
        object.__setattr__(self, "source", str(self.source))
        object.__setattr__(self, "dropped", int(self.dropped))

    def __repr__(self) -> str:
        return (f"TetMesh({self.num_points} points, {self.num_tets} tets, source={self.source!r}"
                + (f", dropped={self.dropped}" if self.dropped else "") + ")")

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    def boundary_faces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Faces without a neighbour: ``(faces (F, 3) int32, tet (F,) int32,
        local face (F,) int8)``, each face ordered so that ``(b-a) x (c-a)``
        points out of its tet (and so out of the mesh)."""
        tet, local = np.nonzero(self.neighbors < 0)
        faces = self.tets[tet[:, None], FACE_VERTICES[local]]
        return faces.astype(np.int32), tet.astype(np.int32), local.astype(np.int8)

    def tet_volumes(self) -> np.ndarray:
        """(T,) positive volume of each tet."""
        return _signed_det(self.points, self.tets) / 6.0

    @functools.cached_property
    def _ranges(self) -> tuple[np.ndarray, np.ndarray]:
        vals = self.values[self.tets]
        ok = np.all(np.isfinite(vals), axis=1)
        lo = np.where(ok, vals.min(axis=1), np.inf)
        hi = np.where(ok, vals.max(axis=1), -np.inf)
        return _readonly(lo), _readonly(hi)

    def tet_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-tet (min, max) of its 4 vertex values, each (T,) float64;
        ``(+inf, -inf)`` for tets with a non-finite vertex (an empty range
        that brackets no iso value)."""
        return self._ranges

    @functools.cached_property
    def _gradients(self) -> np.ndarray:
        p0 = self.points[self.tets[:, 0]]
        edges = self.points[self.tets[:, 1:]] - p0[:, None, :]  # rows p_i - p0
        rise = self.values[self.tets[:, 1:]] - self.values[self.tets[:, :1]]
        # edges @ g = rise: the linear interpolant's gradient reproduces the 3 edge differences
        return _readonly(np.linalg.solve(edges, rise[:, :, None])[:, :, 0])

    def tet_gradients(self) -> np.ndarray:
        """(T, 3) constant gradient of the linear interpolant in each tet
        (NaN in tets with a non-finite vertex)."""
        return self._gradients

    @functools.cached_property
    def _vertex_gradients(self) -> np.ndarray:
        g = self._gradients
        ok = np.all(np.isfinite(g), axis=1)
        weight = np.where(ok, self.tet_volumes(), 0.0)
        g = np.where(ok[:, None], g, 0.0)
        P = self.num_points
        idx = self.tets.ravel()
        total = np.bincount(idx, weights=np.repeat(weight, 4), minlength=P)
        out = np.stack(
            [np.bincount(idx, weights=np.repeat(weight * g[:, c], 4), minlength=P) for c in range(3)], axis=1
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(total[:, None] > 0, out / total[:, None], 0.0)
        return _readonly(out)

    def vertex_gradients(self) -> np.ndarray:
        """(P, 3) volume-weighted mean of the gradients of the tets around each
        vertex, for smooth shading normals. Tets with a non-finite vertex are
        left out; a vertex with no finite tet around it gets zeros."""
        return self._vertex_gradients


def tet_mesh(points, tets, values, source: str = "arrays") -> TetMesh:
    """Validate arrays into a :class:`TetMesh` (see there for the rules)."""
    return TetMesh(points, tets, values, source=source)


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


def load_tet_mesh(path: str | os.PathLike, values=None) -> TetMesh:
    """Read the tetrahedra of a mesh file through meshio (``.vtu``, ``.vtk``,
    ``.msh``, ``.xdmf``, ...; extra ``tet``).

    All linear ``tetra`` cell blocks are used; other cells are ignored.
    ``values`` names the ``point_data`` array that holds the field (default:
    the file's only one), or is a (P,) array of values given directly.
    """
    path = Path(path)
    try:
        import meshio
    except ImportError:
        raise TetMeshFileError(f"{path}: reading meshes needs meshio: {_TET_EXTRA}") from None
    if not path.exists():
        raise TetMeshFileError(f"{path}: no such file")
    # meshio prints its complaints and may call sys.exit: keep both inside this error
    chatter = io.StringIO()
    try:
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            mesh = meshio.read(str(path))
    except (Exception, SystemExit) as exc:  # noqa: BLE001 (meshio raises many kinds on bad files)
        said = " ".join(chatter.getvalue().split()) or f"{type(exc).__name__}: {exc}"
        raise TetMeshFileError(f"{path}: not a mesh file meshio can read ({said})") from None
    if chatter.getvalue():
        sys.stderr.write(chatter.getvalue())
    blocks = [np.asarray(b.data) for b in mesh.cells if b.type == "tetra"]
    if not blocks or sum(b.shape[0] for b in blocks) == 0:
        kinds = sorted({b.type for b in mesh.cells})
        hint = " (quadratic tetra10 cells are not supported)" if "tetra10" in kinds else ""
        raise TetMeshFileError(f"{path}: expected tetra cells, found {kinds or 'no cells'}{hint}")
    if values is None or isinstance(values, str):
        names = sorted(mesh.point_data)
        if values is None:
            if len(names) != 1:
                raise TetMeshFileError(
                    f"{path}: values: expected the file's only point-data array or values=<name>, "
                    f"got {len(names)} arrays: {names}"
                )
            values = names[0]
        elif values not in mesh.point_data:
            raise TetMeshFileError(f"{path}: values: no point-data array {values!r}; the file has {names}")
        field_values = np.asarray(mesh.point_data[values])
        if field_values.ndim == 2 and field_values.shape[1] == 1:
            field_values = field_values[:, 0]
        if field_values.ndim != 1:
            raise TetMeshFileError(
                f"{path}: values: point-data array {values!r} expected scalar (P,), got shape {field_values.shape}"
            )
    else:
        field_values = values
    return TetMesh(mesh.points, np.concatenate(blocks), field_values, source=str(path))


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
    sp = np.asarray(_as_triple(spacing, "spacing", True))
    off = np.asarray(_as_triple(offset, "offset", False))
    nz, ny, nx = vals.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    points = off + np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1) * sp
    k, j, i = (a.ravel() for a in np.meshgrid(np.arange(nz - 1), np.arange(ny - 1), np.arange(nx - 1), indexing="ij"))
    c = _CUBE_CORNERS
    tets = ((k[:, None, None] + c[None, :, :, 2]) * ny + (j[:, None, None] + c[None, :, :, 1])) * nx \
        + (i[:, None, None] + c[None, :, :, 0])
    return TetMesh(points, tets.reshape(-1, 4), vals.astype(np.float64).ravel(), source="cube grid")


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


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # written out (no einsum/sum) so that equal inputs give bit-equal results wherever they sit
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _ray_array(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise TetMeshError(f"{name}: expected shape (N, 3) or (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise TetMeshError(f"{name}: expected finite numbers")
    return arr


def reference_first_hits(mesh: TetMesh, iso: float, origins, directions, tmin=0.0, tmax=np.inf,
                         chunk: int = 1 << 18) -> tuple[np.ndarray, np.ndarray]:
    """Float64 brute force: the first crossing of ``f = iso`` along each ray.

    ``origins``/``directions`` are (N, 3) (or (3,), broadcast); ``tmin``/``tmax``
    scalars or (N,). Returns ``(t (N,) float64, inf on a miss; tet (N,)
    int64, -1 on a miss)``.

    Every ray is clipped against every tet by the tet's 4 face half-spaces to
    ``[t0, t1]`` (within ``[tmin, tmax]``); there ``f`` is linear in ``t``, so a
    sign change of ``f - iso`` between the ends gives the one crossing by
    linear interpolation. A face's plane-crossing ``t`` and the field value
    there are computed from the face's own 3 vertices in one fixed vertex
    order, so the two tets sharing a face see bit-equal numbers and a
    crossing on or within rounding of the face is counted exactly once.
    ``chunk`` bounds the ray-tet pairs handled at once.
    """
    iso = validate_iso(iso)
    o = _ray_array(origins, "origins")
    d = _ray_array(directions, "directions")
    try:
        o, d = np.broadcast_arrays(o, d)
    except ValueError:
        raise TetMeshError(f"origins, directions: expected equal lengths, got {len(o)} and {len(d)}") from None
    if np.any(np.all(d == 0, axis=1)):
        raise TetMeshError("directions: expected non-zero vectors, got a zero direction")
    N = o.shape[0]
    bounds = []
    for name, value in (("tmin", tmin), ("tmax", tmax)):
        try:
            bounds.append(np.broadcast_to(np.asarray(value, dtype=np.float64), (N,)))
        except ValueError:
            raise TetMeshError(f"{name}: expected a number or {N} numbers (one per ray), got shape "
                               f"{np.shape(value)}") from None
    tmin_a, tmax_a = bounds
    best_t = np.full(N, np.inf)
    best_tet = np.full(N, -1, dtype=np.int64)

    # f along the ray stays within a tet's vertex range, so only tets whose
    # range holds iso can hold a crossing (non-finite tets have an empty range)
    lo, hi = mesh.tet_ranges()
    live = np.flatnonzero((lo <= iso) & (iso <= hi))
    if live.size == 0:
        return best_t, best_tet
    grad = mesh.tet_gradients()

    # Each shared face is described once, by the outward vertex order of the
    # lower-numbered of its tets; `sign` is +1 where that order is outward
    # for the tet at hand, else -1.
    tet_idx = np.repeat(live, 4)
    local = np.tile(np.arange(4), live.size)
    nb, nf = mesh.neighbors[live].ravel(), mesh.neighbor_face[live].ravel()
    own = (nb < 0) | (tet_idx < nb)
    rep_tet = np.where(own, tet_idx, nb)
    rep_local = np.where(own, local, nf)
    live_faces = mesh.tets[rep_tet[:, None], FACE_VERTICES[rep_local]].reshape(live.size, 4, 3)
    live_sign = np.where(own, 1.0, -1.0).reshape(live.size, 4)

    rays_per = max(1, min(N, chunk // min(live.size, chunk)))
    tets_per = max(1, chunk // rays_per)
    for r0 in range(0, N, rays_per):
        R = slice(r0, r0 + rays_per)
        O, D = o[R, None, None, :], d[R, None, None, :]  # (R, 1, 1, 3)
        lo_t, hi_t = tmin_a[R, None], tmax_a[R, None]
        for c0 in range(0, live.size, tets_per):
            tc = live[c0:c0 + tets_per]
            fv = live_faces[c0:c0 + tets_per]
            pa, pb, pc = (mesh.points[fv[:, :, n]][None] for n in range(3))  # (1, C, 4, 3)
            nrm = np.cross(pb - pa, pc - pa)
            a = _dot(nrm, D)  # (R, C, 4)
            b = _dot(nrm, O - pa)
            s = live_sign[c0:c0 + tets_per][None]
            with np.errstate(divide="ignore", invalid="ignore"):
                t_face = -b / a
            entering, exiting = s * a < 0, s * a > 0
            outside = ~np.any((a == 0) & (s * b > 0), axis=2)  # True: not cut off by a parallel face
            t_in = np.where(entering, t_face, -np.inf)
            t_out = np.where(exiting, t_face, np.inf)
            f_in, f_out = t_in.argmax(axis=2), t_out.argmin(axis=2)  # (R, C)
            t_in = np.take_along_axis(t_in, f_in[..., None], axis=2)[..., 0]
            t_out = np.take_along_axis(t_out, f_out[..., None], axis=2)[..., 0]
            t0, t1 = np.maximum(lo_t, t_in), np.minimum(hi_t, t_out)
            ok = outside & (t0 < t1)
            if not ok.any():
                continue

            def face_value(face: np.ndarray, t: np.ndarray) -> np.ndarray:
                """f at the ray's crossing of the chosen face's plane (barycentric on the face)."""
                sel = face[..., None, None]
                A, B, C = (np.take_along_axis(np.broadcast_to(q, (face.shape[0],) + q.shape[1:]), sel, axis=2)[:, :, 0]
                           for q in (pa, pb, pc))
                nn = np.take_along_axis(np.broadcast_to(nrm, (face.shape[0],) + nrm.shape[1:]), sel, axis=2)[:, :, 0]
                x = o[R, None, :] + t[..., None] * d[R, None, :]
                vidx = np.take_along_axis(np.broadcast_to(fv[None], (face.shape[0],) + fv.shape), sel, axis=2)[:, :, 0]
                fvals = mesh.values[vidx]  # (R, C, 3)
                with np.errstate(divide="ignore", invalid="ignore"):
                    inv = 1.0 / _dot(nn, nn)
                    wb = _dot(nn, np.cross(C - x, A - x)) * inv
                    wc = _dot(nn, np.cross(A - x, B - x)) * inv
                # relative to the first vertex, so that a face with equal values gives exactly that value
                return fvals[..., 0] + wb * (fvals[..., 1] - fvals[..., 0]) + wc * (fvals[..., 2] - fvals[..., 0])

            def line_value(t: np.ndarray) -> np.ndarray:
                p0 = mesh.points[mesh.tets[tc, 0]][None]
                x = o[R, None, :] + t[..., None] * d[R, None, :]
                return mesh.values[mesh.tets[tc, 0]][None] + _dot(grad[tc][None], x - p0)

            with np.errstate(invalid="ignore"):
                h0 = np.where(t_in >= lo_t, face_value(f_in, np.where(ok, t_in, 0.0)),
                              line_value(np.where(ok, t0, 0.0))) - iso
                h1 = np.where(t_out <= hi_t, face_value(f_out, np.where(ok, t_out, 0.0)),
                              line_value(np.where(ok, t1, 0.0))) - iso
            hit = ok & ((h0 >= 0) != (h1 >= 0))
            if not hit.any():
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                t_hit = np.clip(t0 + (t1 - t0) * (h0 / (h0 - h1)), t0, t1)
            t_hit = np.where(hit, t_hit, np.inf)
            k = t_hit.argmin(axis=1)
            t_k = t_hit[np.arange(t_hit.shape[0]), k]
            better = t_k < best_t[R]
            best_t[R] = np.where(better, t_k, best_t[R])
            best_tet[R] = np.where(better, tc[k], best_tet[R])
    return best_t, best_tet
