"""Speed against accuracy of the per-cell root finders, and where they fail.

* :mod:`.volumes` - the volume suite (smooth fields, ambiguous cells,
  marching-cubes topology cases, thin sheets, quantised data, a CT scan);
* :mod:`.rays` - ray families (camera, axis-aligned, grazing, near-tangent,
  edges and corners, inside, far, unnormalised);
* :mod:`.metrics` - missed / invented / wrong hits and |dt| against the
  float64 reference (:mod:`mitsuba_trilinear.grid.reference`);
* :mod:`.baselines` - Mitsuba's ``sdfgrid`` and a marching-cubes mesh
  traced by Mitsuba/Embree, timed by the same harness;
* :mod:`.run` - the harness: ``results.json``, ``results.md`` and two charts.

Run it with ``mitsuba-trilinear bench [--quick] --out DIR`` (needs the
``bench`` extra: matplotlib, scikit-image, visvis), or from Python with
:func:`mitsuba_trilinear.bench.run.run`.
"""
