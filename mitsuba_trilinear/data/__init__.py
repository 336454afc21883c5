"""Synthetic volumes: the paper's exponential blobs, a time series of them merging, and the
Marschner-Lobb test signal.

All generators sample a function on ``[-1, 1]^3`` and return a
:class:`~mitsuba_trilinear.volume.Volume` that places those samples there
(spacing ``2 / (n - 1)``, offset ``-1``), so world coordinates equal the
function's coordinates.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..checks import as_int
from ..io.atomic import atomic_path
from ..io.series import VolumeSeries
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


def _smoothstep(t: float) -> float:
    return t * t * (3.0 - 2.0 * t)


def merging_centres(t: float) -> np.ndarray:
    """Blob centres of :func:`blobs_merging` at time ``t`` in ``[0, 1]`` (``(4, 3)``, x, y, z).

    The tetrahedron's four centres (:data:`BLOB_CENTRES`), spread 1.4 times as far from the
    origin at ``t = 0`` (four separate blobs at iso 0.25) and drawn in to 0.55 times at
    ``t = 1`` (one body), turning a quarter turn about ``+y`` on the way; both eased with
    a smoothstep. Every blob stays inside ``[-1, 1]^3`` at iso values from 0.2 up.
    """
    t = float(t)
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"t: expected a time in [0, 1], got {t}")
    e = _smoothstep(t)
    spread = 1.4 + (0.55 - 1.4) * e
    angle = 0.5 * np.pi * e
    c, s = np.cos(angle), np.sin(angle)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return spread * BLOB_CENTRES["tetrahedron"] @ turn.T


def blobs_merging(n: int = 32, frames: int = 20, sharpness: float = 8.0) -> VolumeSeries:
    """A time series: four exponential blobs drawing together, turning and merging.

    Frame ``k`` is the blob field (as :func:`blobs`) with centres
    :func:`merging_centres` at ``t = k / (frames - 1)``, sampled on ``[-1, 1]^3`` with
    ``n`` samples per axis (float32). ``scenes/data/blobs_merge/frame_*.npy`` are these
    frames (``n = 32``, 20 frames) stored as float16; :func:`write_blobs_merging` writes them.

    Parameters
    ----------
    n : int
        Samples per axis of every frame.
    frames : int
        Frames (at least 2), from four separate blobs (frame 0) to one body (the last).
    sharpness : float
        Exponent scale, as for :func:`blobs`.
    """
    n = as_int(n, "n", minimum=2)
    frames = as_int(frames, "frames", minimum=2)
    x, y, z = _grid(n)
    points = np.stack([x, y, z], axis=-1)
    volumes = []
    for k in range(frames):
        f = np.zeros(points.shape[:-1])
        for centre in merging_centres(k / (frames - 1)):
            f += np.exp(-sharpness * np.sum((points - centre) ** 2, axis=-1))
        volumes.append(Volume(f.astype(np.float32), spacing=2.0 / (n - 1), offset=(-1.0, -1.0, -1.0),
                              source=f"blobs_merging frame {k}"))
    return VolumeSeries.from_volumes(volumes, source=f"blobs_merging(n={n}, frames={frames})")


def write_blobs_merging(folder: str | os.PathLike, n: int = 32, frames: int = 20) -> list[Path]:
    """Write :func:`blobs_merging` as ``folder/frame_00.npy`` ... (float16 ``[z, y, x]``, each
    file written atomically) and return the paths. float16 keeps the files small (2 bytes a
    sample) with 11 significant bits, about 1e-4 at the iso values the scene uses."""
    series = blobs_merging(n, frames)
    digits = max(2, len(str(frames - 1)))
    paths = []
    for k, volume in enumerate(series):
        path = Path(folder) / f"frame_{k:0{digits}d}.npy"
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:  # a file object: np.save would append .npy to the temporary name
                np.save(fh, volume.values.astype(np.float16), allow_pickle=False)
        paths.append(path)
    return paths


def marschner_lobb(n: int = 41, f_m: float = 6.0, alpha: float = 0.25) -> Volume:
    """Marschner and Lobb's (1994) test signal on ``[-1, 1]^3``; its classic iso value is 0.5."""
    x, y, z = _grid(n)
    r = np.sqrt(x**2 + y**2)
    rho_r = np.cos(2 * np.pi * f_m * np.cos(np.pi * r / 2))
    f = (1 - np.sin(np.pi * z / 2) + alpha * (1 + rho_r)) / (2 * (1 + alpha))
    return _placed(f, n)
