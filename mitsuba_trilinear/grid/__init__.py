"""Regular grids: the trilinear interpolant's isosurface, exact per cell.

* :mod:`.layout` - device order of the samples (4^3 blocks);
* :mod:`.accel` - per-brick value ranges, per-iso brick words and cell bits;
* :mod:`.distances` - how far rays skip through empty bricks (clearance, distances ahead);
* :mod:`.solvers` - per-cell root finders (``interval`` and the methods it is compared with);
* :mod:`.kernel` - the drjit traversal (DDA, jumps over empty bricks) calling a solver per cell;
* :mod:`.samples` - the device copy of a volume that all its isosurfaces share;
* :mod:`.isosurface` - :class:`~.isosurface.Isosurface`, the public API (numpy and drjit level);
* :mod:`.reference` - the float64 reference every accuracy test and the bench score against.
"""
