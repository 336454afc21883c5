"""Where a plugin's volume comes from: ``filename`` (with loader options), ``data``,
``dataset`` or a Volume object handed over by :func:`mitsuba_trilinear.load_dict` (or a
series of volumes, for the plugins that take one: :func:`source_from_props`), and
how its grid sits in object space (``placement``).

One place for both, so that every plugin that reads a volume (the ``trilinear``
shape, the ``colormap`` texture, ...) accepts the same properties with the same errors.
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np

from ..io.formats import parse_dims
from ..io.series import VolumeSeries, is_pattern, is_series_file, load_series
from ..volume import Volume
from .refs import resolve_reference

#: Object spaces a grid can have: ``unit`` (the grid box is [0, 1]^3) or ``volume`` (its own coordinates).
PLACEMENTS = ("unit", "volume")

#: Loader options a scene may give with ``filename`` (see :mod:`mitsuba_trilinear.io.volumes`).
LOADER_OPTIONS = {"key": str, "volume": int, "dims": str, "dtype": str, "byte_order": str, "header_bytes": int,
                  "spacing": lambda v: tuple(float(x) for x in v) if hasattr(v, "__len__") else float(v),
                  "offset": lambda v: tuple(float(x) for x in v)}


def volume_from_props(props: mi.Properties, owner: str) -> tuple[Volume, bool]:
    """The volume that ``props`` name, and whether its placement is known (a file that
    records one, a named data set that has one, or a Volume object given as ``data``).
    ``owner`` (e.g. ``"trilinear shape 'x'"``) starts every error message. A series (a 4-D
    NIfTI, a glob pattern, a VolumeSeries) is refused: see :func:`source_from_props`."""
    source, placed = source_from_props(props, owner)
    if isinstance(source, VolumeSeries):
        raise ValueError(f"{owner}: {source.source} is a series of {len(source)} volumes; this plugin takes "
                         "one 3-D volume ('volume' picks one of a 4-D NIfTI file)")
    return source, placed


def source_from_props(props: mi.Properties, owner: str) -> tuple[Volume | VolumeSeries, bool]:
    """As :func:`volume_from_props`, but a series stays one: ``filename`` a 4-D NIfTI without
    ``volume`` or a glob pattern (resolved like other scene files, see
    :func:`~mitsuba_trilinear.io.series.load_series`), or a VolumeSeries handed over by
    :func:`mitsuba_trilinear.load_dict`. Returns the Volume or VolumeSeries and whether its
    placement is known."""
    refs = [name for name in ("volume_ref", "series_ref", "array_ref") if name in props]
    if refs:
        kind = {"volume_ref": Volume, "series_ref": VolumeSeries, "array_ref": np.ndarray}[refs[0]]
        source = resolve_reference(props, refs[0], kind, owner)
        if len(refs) > 1 or any(name in props for name in ("data", "filename", "dataset")):
            raise ValueError(f"{owner}: give exactly one of 'filename', 'data' or 'dataset' (got several)")
        if kind is np.ndarray:  # numpy data handed over by mitsuba_trilinear.load_dict
            return _data_volume(source, owner), False
        return source, True
    sources = [name for name in ("filename", "data", "dataset") if name in props]
    if len(sources) != 1:
        raise ValueError(f"{owner}: give exactly one of 'filename', 'data' or 'dataset'"
                         + (f" (got {', '.join(sources)})" if sources else ""))
    options = {name: kind(props[name]) for name, kind in LOADER_OPTIONS.items() if name in props}
    if options and sources != ["filename"]:
        raise ValueError(f"{owner}: {', '.join(sorted(options))}: loader options need 'filename'")
    if "dataset" in props:
        from ..data import scans

        volume = scans.load(str(props["dataset"]))
        return volume, volume.placed
    if "filename" in props:
        from ..io.volumes import load

        if "dims" in options:
            try:
                options["dims"] = parse_dims(options["dims"])
            except ValueError as exc:
                raise ValueError(f"{owner}: {exc}") from None
        name = str(props["filename"])
        if is_pattern(name):  # each folder of the file resolver in turn, as for a plain name
            series = load_series(name, folders=[str(d) for d in mi.file_resolver()], **options)
            return series, series.placed
        path = str(mi.file_resolver().resolve(name))
        if is_series_file(path, options):
            series = load_series(path, **options)
            return series, series.placed
        volume = load(path, **options)
        return volume, volume.placed
    return _data_volume(np.array(props["data"]), owner), False


def _data_volume(array: np.ndarray, owner: str) -> Volume:
    """The Volume of a shape's ``data`` samples (``[z, y, x]``, or Mitsuba's ``[z, y, x, 1]``)."""
    if array.ndim == 4:  # Mitsuba grid convention [z, y, x, channels]
        if array.shape[3] != 1:
            raise ValueError(f"{owner}: 'data' has {array.shape[3]} channels, expected 1 (a scalar volume)")
        array = array[..., 0]
    return Volume(array, source=f"{owner} parameter 'data'")


def placement_from_props(props: mi.Properties, placed: bool, owner: str) -> str:
    """``placement`` from ``props``; by default ``volume`` when the volume's placement is known."""
    placement = str(props.get("placement", "volume" if placed else "unit"))
    if placement not in PLACEMENTS:
        raise ValueError(f"{owner}: 'placement' must be one of {', '.join(PLACEMENTS)}, got {placement!r}")
    return placement


def grid_to_object_matrix(volume: Volume, placement: str) -> np.ndarray:
    """4x4 map from grid coordinates (sample indices ``(i, j, k)``) to object space."""
    nz, ny, nx = volume.shape
    if placement == "unit":
        return np.diag([1.0 / max(nx - 1, 1), 1.0 / max(ny - 1, 1), 1.0 / max(nz - 1, 1), 1.0])
    return np.asarray(volume.grid_to_world, dtype=np.float64)
