"""The kernels' view of an affine placement: its linear part, that part's inverse and the
translation, as opaque drjit values.

Rays are moved by the translation before the linear inverse: for a placement far from
the world origin, subtracting nearby points is exact, whereas the full matrix product
would round the large translation (~ulp(1e5)). Opaque, so that a new placement
(``params.update``) recompiles no kernel.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np


def opaque_affine(matrix: np.ndarray) -> tuple[mi.Transform4f, mi.Transform4f, mi.Point3f]:
    """``(linear, inverse, offset)`` of a 4x4 float64 affine ``matrix`` (validated by the
    caller: finite, invertible in float32): ``x -> linear @ x + offset`` and back by
    ``inverse @ (x - offset)``."""
    linear = np.eye(4)
    linear[:3, :3] = matrix[:3, :3]
    forward = mi.Transform4f(linear.astype(np.float32))
    inverse = mi.Transform4f(np.linalg.inv(linear).astype(np.float32))
    offset = mi.Point3f(*(float(v) for v in matrix[:3, 3]))
    dr.make_opaque(forward, inverse, offset)
    return forward, inverse, offset
