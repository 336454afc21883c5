"""mitsuba-trilinear: direct ray tracing of trilinear isosurfaces in Mitsuba 3.

Importing the package selects a JIT variant when none is set (``cuda_ad_rgb``
with a GPU, else ``llvm_ad_rgb``), checks it, and registers the plugins
``trilinear`` and ``tetrahedral`` (shapes), ``iso_path``, ``iso_direct`` and ``iso_aov``
(integrators). After switching variants with ``mi.set_variant``, call
:func:`register` again.
"""

from __future__ import annotations

from ._variant import VariantError, llvm_target, set_llvm_isa
from ._version import __version__  # noqa: F401  (the package version, re-exported)
from .plugins import register

register()

from . import data  # noqa: E402
from .volume import EmptySurfaceWarning, Volume  # noqa: E402
from .hits import Hits  # noqa: E402
from .grid.isosurface import Isosurface, intersect_rays  # noqa: E402
from .io.volumes import VolumeFileError, load as load_volume  # noqa: E402
from .io.series import VolumeSeries, load_series  # noqa: E402
from .tet.mesh import TetMesh, TetMeshError, tet_mesh  # noqa: E402
from .tet.build import cube_grid_tets, from_scattered  # noqa: E402
from .tet.marching import marching_tetrahedra  # noqa: E402
from .tet.isosurface import TetIsosurface  # noqa: E402
from .io.meshes import TetMeshFileError, load_tet_mesh  # noqa: E402
from .plugins.base import iso_shapes  # noqa: E402
from .scene import load_dict, load_file, load_string, render, render_image  # noqa: E402
from .topo import Topology, topology  # noqa: E402

__all__ = [
    "EmptySurfaceWarning",
    "Hits",
    "Isosurface",
    "TetIsosurface",
    "TetMesh",
    "TetMeshError",
    "TetMeshFileError",
    "Topology",
    "Volume",
    "VolumeFileError",
    "VolumeSeries",
    "VariantError",
    "cube_grid_tets",
    "data",
    "from_scattered",
    "intersect_rays",
    "iso_shapes",
    "llvm_target",
    "load_dict",
    "load_file",
    "load_string",
    "load_series",
    "load_tet_mesh",
    "load_volume",
    "marching_tetrahedra",
    "register",
    "render",
    "render_image",
    "set_llvm_isa",
    "tet_mesh",
    "topology",
]
