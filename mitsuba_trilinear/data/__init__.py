"""Synthetic volumes: the paper's exponential blobs and the Marschner-Lobb test signal.

All generators sample a function on ``[-1, 1]^3`` and return a
:class:`~mitsuba_trilinear.volume.Volume` that places those samples there
(spacing ``2 / (n - 1)``, offset ``-1``), so world coordinates equal the
function's coordinates.
"""

from __future__ import annotations

import numpy as np

from ..checks import as_int
from ..volume import Volume

#: Blob centres of the paper's figures: cube corners (Fig. 2), tetrahedron vertices (Fig. 3).
BLOB_CENTRES = {
    "cube": np.array([[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]),
    "tetrahedron": 0.35 * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64),
}

#: Iso values at which the paper's figures show each arrangement at sharpness 8.
#: Cube: separate blobs; thin necks along the edges (edge midpoints reach
#: 0.27, face centres only 0.073, so the faces stay open); a thick frame.
#: Tetrahedron: separate; a frame with small open faces (edge midpoints 0.29,
#: face centres 0.225); one body. All surfaces stay inside [-1, 1]^3 (a blob
#: alone reaches radius 0.49 at iso 0.15), so none is cut by the grid box.
BLOB_ISO_VALUES = {"cube": (0.6, 0.25, 0.15), "tetrahedron": (0.6, 0.25, 0.15)}


def _grid(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    axis = np.linspace(-1.0, 1.0, as_int(n, "n", minimum=2))
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return x, y, z


def _placed(values: np.ndarray, n: int) -> Volume:
    return Volume(values.astype(np.float32), spacing=2.0 / (n - 1), offset=(-1.0, -1.0, -1.0))


def blobs(arrangement: str = "cube", n: int = 64, sharpness: float = 8.0) -> Volume:
    """Sum of exponential blobs ``sum_i exp(-sharpness * |p - c_i|^2)`` on ``[-1, 1]^3``.

    Parameters
    ----------
    arrangement : {"cube", "tetrahedron"}
        Centres at the 8 corners of a cube of side 1, or the 4 vertices of a
        regular tetrahedron.
    n : int
        Samples per axis.
    sharpness : float
        Exponent scale (1 / length^2); larger gives smaller, more separate blobs.
    """
    x, y, z = _grid(n)
    return _placed(blob_function(arrangement, np.stack([x, y, z], axis=-1), sharpness), n)


def blob_function(arrangement: str, points, sharpness: float = 8.0) -> np.ndarray:
    """The blob field of :func:`blobs` at ``points`` (``(..., 3)`` array of x, y, z): for
    scattered samples and tetrahedral meshes."""
    if arrangement not in BLOB_CENTRES:
        raise ValueError(f"arrangement: expected one of {sorted(BLOB_CENTRES)}, got {arrangement!r}")
    p = np.asarray(points, dtype=np.float64)
    f = np.zeros(p.shape[:-1])
    for c in BLOB_CENTRES[arrangement]:
        f += np.exp(-sharpness * np.sum((p - np.asarray(c)) ** 2, axis=-1))
    return f


def marschner_lobb(n: int = 41, f_m: float = 6.0, alpha: float = 0.25) -> Volume:
    """Marschner and Lobb's (1994) test signal on ``[-1, 1]^3``; its classic iso value is 0.5."""
    x, y, z = _grid(n)
    r = np.sqrt(x**2 + y**2)
    rho_r = np.cos(2 * np.pi * f_m * np.cos(np.pi * r / 2))
    f = (1 - np.sin(np.pi * z / 2) + alpha * (1 + rho_r)) / (2 * (1 + alpha))
    return _placed(f, n)
