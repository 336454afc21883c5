"""Tetrahedral meshes with one scalar per vertex: validation and adjacency.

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

Constructors: :func:`tet_mesh` (arrays); :mod:`.build` has
:func:`~.build.from_scattered` (Delaunay of scattered samples) and
:func:`~.build.cube_grid_tets` (a regular grid cut into 6 tets per cube);
:func:`mitsuba_trilinear.io.meshes.load_tet_mesh` reads files through meshio.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np


__all__ = ["FACE_VERTICES", "TetMesh", "TetMeshError", "tet_mesh"]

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


