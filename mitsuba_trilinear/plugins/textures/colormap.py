"""Mitsuba adapter: the ``colormap`` texture plugin (a scalar volume through a colour map)."""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ..base import transform_matrix
from ..placement import opaque_affine
from ..sources import grid_to_object_matrix, placement_from_props, volume_from_props
from .lut import colour_table

#: What a point outside the field's grid box gets: the value at the nearest point of the box, or ``nan_color``.
OUTSIDE = ("clamp", "nan")
#: ``nan_color`` when none is given: a neutral mid grey (linear RGB).
DEFAULT_NAN_COLOR = (0.5, 0.5, 0.5)
#: Luminance of linear RGB (Rec. 709 / sRGB primaries, as ``mi.luminance``).
LUMINANCE = np.array([0.212671, 0.715160, 0.072169])


def _float(props: mi.Properties, name: str, owner: str) -> float | None:
    if name not in props:
        return None
    try:
        value = float(props[name])
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: '{name}' must be a number, got {props[name]!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{owner}: '{name}' must be finite, got {value}")
    return value


def _value_range(values: np.ndarray, vmin: float | None, vmax: float | None, owner: str, source: str):
    """``(vmin, vmax)``: as given, else the field's finite range (a constant field: ``vmax = vmin + 1``)."""
    if vmin is None or vmax is None:
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            raise ValueError(f"{owner}: {source}: no finite samples, so no default 'vmin'/'vmax'")
        lo, hi = float(finite.min()), float(finite.max())
        if vmin is None and vmax is None and lo == hi:
            vmin, vmax = lo, lo + 1.0
        vmin = lo if vmin is None else vmin
        vmax = hi if vmax is None else vmax
    if not vmin < vmax:
        raise ValueError(f"{owner}: expected 'vmin' < 'vmax', got vmin={vmin:g}, vmax={vmax:g}")
    return vmin, vmax


class ColormapTexture(mi.Texture):
    """Colour by a scalar field (``colormap``)
    ----------------------------------------

    A scalar volume, sampled trilinearly at the world-space position of each
    interaction (``si.p``), mapped through a matplotlib colour map. Use it
    wherever Mitsuba takes a texture (``reflectance``, ``base_color``, ...),
    on the package's isosurface shapes and on Mitsuba's own shapes alike. The
    volume is read as the ``trilinear`` shape reads it
    (:mod:`mitsuba_trilinear.plugins.sources`): the same ``filename`` formats
    and loader options, ``data``, ``dataset`` and ``placement``.

    .. list-table::
       :widths: 20 80

       * - filename, data, dataset
         - |string|, |tensor| The field, as for the ``trilinear`` shape (give
           exactly one): a volume file (with the loader options ``key``,
           ``volume``, ``dims``, ``dtype``, ``byte_order``, ``header_bytes``,
           ``spacing``, ``offset``), an array ``[z, y, x]`` or a
           :class:`~mitsuba_trilinear.volume.Volume` (Python only, through
           :func:`mitsuba_trilinear.load_dict`), or a named data set.
       * - placement
         - |string| The field's object space, as for the shape: ``unit``
           (the grid box is ``[0, 1]^3``) or ``volume`` (its own
           coordinates; the default for data that record a placement).
       * - to_world
         - |transform| Places the field's object space in the scene
           (default: identity). Give the shape's ``to_world`` to colour a
           surface by a field on the same grid.
       * - cmap
         - |string| Name of a matplotlib colour map (``matplotlib.colormaps``;
           default ``viridis``). Its colours are sampled into a table (the
           map's own number of colours, 256 for most) and interpolated
           linearly; qualitative maps are blended too.
       * - vmin, vmax
         - |float| Field values mapped to the two ends of the map; values
           outside clamp to the end colours. Default: the field's finite
           minimum and maximum (a constant field gets ``vmax = vmin + 1``).
       * - nan_color
         - |rgb| Colour where the field is NaN: where any of the eight
           samples of the cell holding the point is NaN (linear RGB,
           default ``0.5, 0.5, 0.5``).
       * - outside
         - |string| Points outside the field's grid box: ``clamp`` (grid
           coordinates clamped to the box: the value at the nearest point of
           the box, for grids with orthogonal axes; default) or ``nan`` (they
           get ``nan_color``).
       * - raw
         - |bool| Use matplotlib's sRGB-encoded colours as linear values
           (default: false, they are linearised, so that the rendered image
           shows the map's colours, as Mitsuba's ``bitmap`` does).

    RGB variants return the colour; spectral variants upsample each table
    entry with Mitsuba's sRGB spectral model (interpolating its coefficients,
    as ``bitmap`` does); monochrome variants return its luminance.
    ``eval_1`` is the luminance, ``eval_3`` the linear RGB colour, ``mean``
    the mean luminance over the field's samples.

    Scene parameters (``mi.traverse``): ``vmin``, ``vmax`` (``mi.Float``;
    new values recompile no kernel; ``vmin >= vmax`` raises and keeps the
    old range).

    Bad input raises one-line errors naming the option: an unknown ``cmap``
    (with close names), ``vmin >= vmax``, no field, an unknown
    ``outside``; :func:`mitsuba_trilinear.load_file` and ``load_dict`` also
    refuse a colormap texture on an isosurface shape whose field box does
    not overlap the shape's bounding box.
    """

    IS_COLORMAP = True  # how the scene loader's overlap check recognises it (see textures.check_overlap)

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        self.texture_id = props.id() or "<unnamed>"
        owner = self.describe()
        outside = str(props.get("outside", "clamp"))
        if outside not in OUTSIDE:
            raise ValueError(f"{owner}: 'outside' must be one of {', '.join(OUTSIDE)}, got {outside!r}")
        self.cmap = str(props.get("cmap", "viridis"))
        raw = bool(props.get("raw", False))
        table = colour_table(self.cmap, owner, raw)
        nan_color = np.array(props.get("nan_color", DEFAULT_NAN_COLOR), dtype=np.float64).reshape(-1)
        if nan_color.size == 1:
            nan_color = np.repeat(nan_color, 3)
        if nan_color.size != 3 or not np.all(np.isfinite(nan_color)):
            raise ValueError(f"{owner}: 'nan_color' must be three finite numbers, got {nan_color.tolist()}")

        volume, placed = volume_from_props(props, owner)
        self.placement = placement_from_props(props, placed, owner)
        self.source = volume.source
        to_world = transform_matrix(props.get("to_world", mi.ScalarTransform4f()), f"{owner} parameter 'to_world'")
        values = np.asarray(volume.values, dtype=np.float32)
        vmin, vmax = _value_range(values, _float(props, "vmin", owner), _float(props, "vmax", owner), owner,
                                  volume.source)

        nz, ny, nx = values.shape
        self._res = np.array([nx, ny, nz])
        self._grid_to_world = to_world @ grid_to_object_matrix(volume, self.placement)
        _, self._world_to_grid, self._grid_corner = opaque_affine(self._grid_to_world)
        # Linear filtering on texel centres; grid node i sits at texture coordinate (i + 0.5) / n.
        # No hardware filtering on CUDA: its 8-bit weights would show as bands.
        self._field = mi.Texture3f(mi.TensorXf(values[..., None]), filter_mode=dr.FilterMode.Linear,
                                   wrap_mode=dr.WrapMode.Clamp, use_accel=False)
        self._upper = mi.Vector3f(*(float(n - 1) for n in self._res))
        self._inv_res = mi.Vector3f(*(1.0 / float(n) for n in self._res))
        self._outside_nan = outside == "nan"
        self._values = values  # for mean() and max()
        self._table = table
        self._nan_rgb = nan_color
        rows = np.vstack([table, nan_color[None, :]])
        self._lut_rgb = mi.Float(rows.astype(np.float32).reshape(-1))  # eval_3, eval_1
        self._lut = self._lut_rgb if mi.is_rgb else self._device_table(rows)  # eval
        self.vmin, self.vmax = mi.Float(vmin), mi.Float(vmax)
        dr.make_opaque(self.vmin, self.vmax)
        self._range = (vmin, vmax)

    # -- helpers -----------------------------------------------------------
    def describe(self) -> str:
        """``colormap texture '<id>'``, the prefix of this texture's messages."""
        return f"colormap texture {self.texture_id!r}"

    @staticmethod
    def _device_table(rgb: np.ndarray):
        """The table (and the NaN colour as its last entry) as a spectral or monochrome
        variant's quantity: sRGB-model coefficients or luminance (three equal entries)."""
        if mi.is_spectral:
            rows = np.array([list(mi.srgb_model_fetch(mi.ScalarColor3f(*map(float, c)))) for c in rgb])
        else:
            rows = np.repeat((rgb @ LUMINANCE)[:, None], 3, axis=1)
        return mi.Float(rows.astype(np.float32).reshape(-1))

    def world_box(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space bounding box ``(lo, hi)`` of the field's grid box."""
        n = self._res - 1
        corners = np.array([self._grid_to_world @ np.array([x * n[0], y * n[1], z * n[2], 1.0])
                            for z in (0, 1) for y in (0, 1) for x in (0, 1)])[:, :3]
        return corners.min(axis=0), corners.max(axis=0)

    def field(self, p: mi.Point3f, active: mi.Bool = True) -> mi.Float:
        """The field's trilinear interpolant at world points ``p`` (NaN where it touches a NaN
        sample, or outside the box with ``outside='nan'``)."""
        q = self._world_to_grid @ mi.Vector3f(p - self._grid_corner)
        clamped = dr.clip(q, 0.0, self._upper)
        value = self._field.eval(mi.Point3f((clamped + 0.5) * self._inv_res), active)[0]
        if self._outside_nan:
            value = dr.select(dr.all(clamped == q), value, dr.nan)
        return value

    def _map(self, si: mi.SurfaceInteraction3f, table: mi.Float, active) -> mi.Vector3f:
        """Row of ``table`` (flat, ``size + 1`` rows of 3: the map, then the NaN colour)
        interpolated for the field at ``si.p``."""
        value = self.field(si.p, active)
        size = self._table.shape[0]
        is_nan = dr.isnan(value)
        # NaN would make a garbage index: map it to 0 and select the NaN row below
        t = dr.clip((dr.select(is_nan, self.vmin, value) - self.vmin) / (self.vmax - self.vmin), 0.0, 1.0)
        x = t * (size - 1)
        index = dr.minimum(mi.UInt32(dr.floor(x)), size - 2)
        c0 = dr.gather(mi.Vector3f, table, index, active)
        c1 = dr.gather(mi.Vector3f, table, index + 1, active)
        nan_row = dr.gather(mi.Vector3f, table, mi.UInt32(size), active)
        return dr.select(is_nan, nan_row, dr.lerp(c0, c1, x - mi.Float(index)))

    # -- the Texture interface ---------------------------------------------
    def eval(self, si: mi.SurfaceInteraction3f, active: mi.Bool = True):
        row = self._map(si, self._lut, active)
        if mi.is_spectral:
            return mi.srgb_model_eval(row, si.wavelengths)
        if mi.is_monochromatic:
            return mi.UnpolarizedSpectrum(row.x)
        return mi.Color3f(row)

    def eval_1(self, si: mi.SurfaceInteraction3f, active: mi.Bool = True) -> mi.Float:
        return mi.luminance(mi.Color3f(self._map(si, self._lut_rgb, active)))

    def eval_3(self, si: mi.SurfaceInteraction3f, active: mi.Bool = True) -> mi.Color3f:
        return mi.Color3f(self._map(si, self._lut_rgb, active))

    def _sample_luminance(self) -> np.ndarray:
        """Luminance of the colour of every sample (numpy, for mean and max)."""
        vmin, vmax = self._range
        finite = np.isfinite(self._values)
        t = np.clip((np.where(finite, self._values, vmin) - vmin) / (vmax - vmin), 0.0, 1.0).reshape(-1)
        grid = np.linspace(0.0, 1.0, self._table.shape[0])
        rgb = np.stack([np.interp(t, grid, self._table[:, c]) for c in range(3)], axis=-1)
        rgb[~finite.reshape(-1)] = self._nan_rgb
        return rgb @ LUMINANCE

    def mean(self) -> mi.Float:
        return mi.Float(float(self._sample_luminance().mean()))

    def max(self) -> float:
        return float(self._sample_luminance().max())

    def is_spatially_varying(self) -> bool:
        return True

    def traverse(self, cb) -> None:
        cb.put("vmin", self.vmin, mi.ParamFlags.NonDifferentiable)
        cb.put("vmax", self.vmax, mi.ParamFlags.NonDifferentiable)

    def parameters_changed(self, keys: list[str] | None = None) -> None:
        vmin, vmax = float(self.vmin[0]), float(self.vmax[0])
        if not (math.isfinite(vmin) and math.isfinite(vmax) and vmin < vmax):
            old_min, old_max = self._range
            self.vmin[0], self.vmax[0] = old_min, old_max  # in place: the SceneParameters hold these objects
            raise ValueError(f"{self.describe()}: expected finite 'vmin' < 'vmax', got vmin={vmin:g}, vmax={vmax:g}"
                             " (kept the old range)")
        self._range = (vmin, vmax)
        dr.make_opaque(self.vmin, self.vmax)

    def to_string(self) -> str:
        nx, ny, nz = (int(n) for n in self._res)
        vmin, vmax = self._range
        return (f"ColormapTexture[id={self.texture_id!r}, cmap={self.cmap!r}, res={nx}x{ny}x{nz}, "
                f"vmin={vmin:g}, vmax={vmax:g}, source={self.source!r}]")
