"""Float64 brute-force first hits of a tetrahedral mesh's isosurface (the tests' reference)."""

from __future__ import annotations

import numpy as np

from ..hits import validated_rays
from ..volume import validate_iso
from .mesh import FACE_VERTICES, TetMesh


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # written out (no einsum/sum) so that equal inputs give bit-equal results wherever they sit
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def reference_first_hits(mesh: TetMesh, iso: float, origins, directions, tmin=0.0, tmax=np.inf,
                         chunk: int = 1 << 18) -> tuple[np.ndarray, np.ndarray]:
    """Float64 brute force: the first crossing of ``f = iso`` along each ray.

    ``origins``/``directions`` are (N, 3) (or (3,) for one ray), checked by
    :func:`~mitsuba_trilinear.hits.validated_rays`; ``tmin``/``tmax`` scalars
    or (N,). Returns ``(t (N,) float64, inf on a miss; tet (N,)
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
    o, d, tmin_a, tmax_a = validated_rays(origins, directions, tmin, tmax)
    if np.any(np.all(d == 0, axis=1)):
        raise ValueError("directions: expected non-zero vectors, got a zero direction")
    N = o.shape[0]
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
