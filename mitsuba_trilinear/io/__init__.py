"""Files in and out: volume loaders by suffix (:mod:`.volumes`, with :mod:`.formats` and
:mod:`.dicom`), tetrahedral mesh files (:mod:`.meshes`), EXR/PNG images (:mod:`.images`)
and atomic writes (:mod:`.atomic`), so that a failure never leaves a half-written file."""
