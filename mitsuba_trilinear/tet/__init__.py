"""Tetrahedral meshes: the piecewise-linear interpolant's isosurface, exact per tetrahedron.

* :mod:`.mesh` - :class:`~.mesh.TetMesh`: validation, orientation, neighbours;
* :mod:`.build` - meshes from scattered samples (Delaunay) and from regular grids;
* :mod:`.kernel` - the drjit walk through shared faces (Plücker sides, symbolic perturbation);
* :mod:`.isosurface` - :class:`~.isosurface.TetIsosurface`, the public API;
* :mod:`.marching` - marching tetrahedra (a baseline and a test oracle);
* :mod:`.reference` - float64 brute-force first hits.
"""
