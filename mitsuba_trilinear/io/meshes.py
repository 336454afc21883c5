"""Tetrahedral mesh files, read through meshio (extra ``tet``)."""

from __future__ import annotations

import contextlib
import io
import os
import sys
from pathlib import Path

import numpy as np

from ..tet.mesh import _TET_EXTRA, TetMesh, TetMeshError
from .errors import VolumeFileError


class TetMeshFileError(TetMeshError, VolumeFileError):
    """A mesh file is missing, unreadable, or holds no usable tetrahedra."""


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
    file_format = _msh_format(path) if path.suffix.lower() == ".msh" else None
    # meshio prints its complaints and may call sys.exit: keep both inside this error
    chatter = io.StringIO()
    try:
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            mesh = meshio.read(str(path), file_format=file_format)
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


def _msh_format(path: Path) -> str:
    """``.msh`` is Gmsh's (``$MeshFormat`` first) or ANSYS's. meshio tries its ANSYS reader on
    any ``.msh`` that Gmsh's refuses, and that reader loops forever on damaged input
    (meshio 5.3), so only Gmsh files are read."""
    with open(path, "rb") as f:
        start = f.read(64).lstrip()
    if start.startswith(b"$MeshFormat"):
        return "gmsh"
    raise TetMeshFileError(f"{path}: not a Gmsh .msh file (no $MeshFormat section at its start); "
                           "ANSYS .msh files are not read")
