"""Image output: multi-channel float32 EXR files with metadata, and sRGB PNG previews.

Every writer goes through :mod:`mitsuba_trilinear.io.atomic`, so a failed write
leaves no file behind. Channel images are ``name -> (height, width)`` arrays
kept in film order (``R``, ``G``, ``B``, optional ``A``, then AOV channels
such as ``nn.X`` or ``dd.y.T``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .atomic import atomic_path, atomic_write_bytes

#: Header attributes OpenEXR defines itself; metadata may not reuse these names.
RESERVED_EXR_ATTRIBUTES = frozenset(
    {
        "channels",
        "chunkCount",
        "compression",
        "dataWindow",
        "displayWindow",
        "lineOrder",
        "name",
        "pixelAspectRatio",
        "screenWindowCenter",
        "screenWindowWidth",
        "tiles",
        "type",
        "version",
    }
)

Channels = dict[str, np.ndarray]


def default_channel_names(count: int) -> list[str]:
    """Names for an image with ``count`` channels when the film gives none."""
    if count == 1:
        return ["Y"]
    if count == 3:
        return ["R", "G", "B"]
    if count == 4:
        return ["R", "G", "B", "A"]
    return [f"C{i}" for i in range(count)]


def as_channels(image, names: Sequence[str] | None = None) -> Channels:
    """Split an ``(H, W)`` or ``(H, W, C)`` image (array, TensorXf, Bitmap) into named channels.

    Without ``names``, a :class:`mitsuba.Bitmap` supplies its own channel names
    and other images get :func:`default_channel_names`.
    """
    if names is None:
        names = _bitmap_channel_names(image)
    arr = np.asarray(image, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3:
        raise ValueError(f"image: expected shape (height, width[, channels]), got {arr.shape}")
    if names is None:
        names = default_channel_names(arr.shape[2])
    names = list(names)
    if len(names) != arr.shape[2]:
        raise ValueError(f"image has {arr.shape[2]} channels but {len(names)} names were given: {names}")
    if len(set(names)) != len(names):
        raise ValueError(f"channel names must be unique, got {names}")
    for name in names:
        if not isinstance(name, str) or not name:
            raise ValueError(f"channel names must be non-empty strings, got {name!r}")
    return {name: np.ascontiguousarray(arr[:, :, i]) for i, name in enumerate(names)}


def _bitmap_channel_names(image) -> list[str] | None:
    struct = getattr(image, "struct_", None)
    if struct is None:
        return None
    try:
        return [field.name for field in struct()]
    except Exception:  # not a Mitsuba bitmap after all
        return None


def film_channel_names(film) -> list[str]:
    """Channel names of a Mitsuba film's developed image: ``R, G, B`` (``A``), then the AOVs."""
    return _bitmap_channel_names(film.bitmap()) or []


def film_channels(film) -> Channels:
    """The developed image of a Mitsuba film (after rendering), with the film's channel names.

    The film's bitmap holds every channel the film stores: ``R, G, B`` (and
    ``A`` for an RGBA film) followed by the integrator's AOVs.
    """
    bitmap = film.bitmap()
    return as_channels(bitmap, _bitmap_channel_names(bitmap))


def _channel_map(image, names) -> Channels:
    if isinstance(image, Mapping):
        channels = {str(k): np.asarray(v, dtype=np.float32) for k, v in image.items()}
        if not channels:
            raise ValueError("image: no channels")
        shapes = {v.shape for v in channels.values()}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise ValueError(f"channels must be 2-D arrays of one shape, got shapes {sorted(shapes)}")
        return channels
    return as_channels(image, names)


def _metadata_strings(metadata: Mapping | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in (metadata or {}).items():
        key = str(key)
        if not key or key in RESERVED_EXR_ATTRIBUTES:
            raise ValueError(f"metadata key {key!r} is empty or reserved by OpenEXR")
        out[key] = value if isinstance(value, str) else str(value)
    return out


def write_exr(
    path: str | os.PathLike,
    image,
    names: Sequence[str] | None = None,
    metadata: Mapping | None = None,
) -> Path:
    """Write a float32 EXR (ZIP compressed) with string ``metadata`` header attributes, atomically.

    ``image`` is a ``name -> (H, W)`` mapping, or an ``(H, W[, C])`` array /
    TensorXf / Bitmap whose channels are called ``names`` (see :func:`as_channels`).
    """
    channels = _channel_map(image, names)
    path = Path(path)
    with atomic_path(path) as tmp:
        _exr_file(tmp, channels, metadata)
    return path


def _exr_file(path: Path, channels: Channels, metadata: Mapping | None) -> None:
    """Write the EXR of ``channels`` to ``path`` itself (the callers make it atomic)."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(_metadata_strings(metadata))
    with OpenEXR.File(header, dict(channels)) as exr:  # a copy: OpenEXR puts Channel objects into the dict
        exr.write(str(path))


def read_exr(path: str | os.PathLike) -> Channels:
    """Read every channel of an EXR file as float32 ``(H, W)`` arrays."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as exr:
        return {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in exr.channels().items()}


def read_exr_header(path: str | os.PathLike) -> dict:
    """The EXR header: OpenEXR's own attributes plus the string metadata written by :func:`write_exr`."""
    import OpenEXR

    with OpenEXR.File(str(path)) as exr:
        return dict(exr.header())


def srgb_encode(linear) -> np.ndarray:
    """Apply the sRGB transfer function to linear values clipped to ``[0, 1]``."""
    x = np.clip(np.nan_to_num(np.asarray(linear, dtype=np.float64), nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def preview_rgb(image, names: Sequence[str] | None = None) -> np.ndarray:
    """Pick the colour channels of an image for display: ``R, G, B``, else ``Y`` / the first channel(s)."""
    channels = _channel_map(image, names)
    if all(c in channels for c in "RGB"):
        planes = [channels["R"], channels["G"], channels["B"]]
    elif "Y" in channels:
        planes = [channels["Y"]] * 3
    else:
        first = list(channels.values())
        planes = first[:3] if len(first) >= 3 else [first[0]] * 3
    return np.stack(planes, axis=-1)


def tonemap(rgb, exposure: float = 0.0) -> np.ndarray:
    """Linear RGB -> 8-bit sRGB: scale by ``2**exposure``, clip, sRGB-encode, round."""
    scaled = np.asarray(rgb, dtype=np.float64) * (2.0 ** float(exposure))
    return np.round(srgb_encode(scaled) * 255.0).astype(np.uint8)


def png_bytes(pixels: np.ndarray) -> bytes:
    """8-bit sRGB pixels, ``(H, W, 3)`` uint8, as PNG file bytes: the one PNG encoder."""
    import mitsuba as mi

    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.dtype != np.uint8:
        raise ValueError(f"pixels: expected an (height, width, 3) uint8 array, got {pixels.shape} {pixels.dtype}")
    bitmap = mi.Bitmap(pixels, pixel_format=mi.Bitmap.PixelFormat.RGB)
    bitmap.set_srgb_gamma(True)
    stream = mi.MemoryStream()
    bitmap.write(stream, mi.Bitmap.FileFormat.PNG)
    return bytes(stream.raw_buffer())


def encode_png(image, names: Sequence[str] | None = None, exposure: float = 0.0) -> bytes:
    """A tone-mapped 8-bit sRGB PNG preview of ``image`` (see :func:`preview_rgb`), as file bytes."""
    return png_bytes(tonemap(preview_rgb(image, names), exposure))


def write_png(
    path: str | os.PathLike,
    image,
    names: Sequence[str] | None = None,
    exposure: float = 0.0,
) -> Path:
    """Write :func:`encode_png`'s preview of ``image`` to ``path``, atomically."""
    path = Path(path)
    atomic_write_bytes(path, encode_png(image, names, exposure))
    return path


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit PNG as a ``(H, W, C)`` uint8 array."""
    import mitsuba as mi

    return np.array(mi.Bitmap(str(path)), copy=True)


def write_outputs(
    exr_path: str | os.PathLike,
    image,
    names: Sequence[str] | None = None,
    metadata: Mapping | None = None,
    png_path: str | os.PathLike | None = None,
    exposure: float = 0.0,
) -> tuple[Path, Path]:
    """Write the EXR and its PNG preview (default: same name, ``.png``) together.

    Both files are written to temporary names first; if either write fails,
    neither file appears.
    """
    exr_path = Path(exr_path)
    png_path = exr_path.with_suffix(".png") if png_path is None else Path(png_path)
    if exr_path.resolve() == png_path.resolve():
        raise ValueError(f"{exr_path}: the EXR and the PNG preview would be the same file")
    channels = _channel_map(image, names)
    png_done = False
    try:
        with atomic_path(exr_path) as exr_tmp:
            _exr_file(exr_tmp, channels, metadata)
            write_png(png_path, channels, exposure=exposure)  # atomic on its own
            png_done = True
        # leaving the block renamed the finished EXR into place
    except BaseException:
        if png_done:  # the EXR failed after the PNG appeared: take the PNG back
            png_path.unlink(missing_ok=True)
        raise
    return exr_path, png_path


class Image:
    """A rendered image: named float32 channels and string metadata.

    In Jupyter it shows its tone-mapped preview (``exposure`` stops, like
    the PNG). :meth:`write` writes the EXR and the PNG.
    """

    def __init__(self, channels: Mapping[str, np.ndarray], metadata: Mapping | None = None, exposure: float = 0.0) -> None:
        self.channels: Channels = _channel_map(channels, None)
        self.metadata: dict[str, str] = _metadata_strings(metadata)
        self.exposure = float(exposure)

    @property
    def rgb(self) -> np.ndarray:
        """Linear ``(height, width, 3)`` colour (see :func:`preview_rgb`)."""
        return preview_rgb(self.channels)

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return next(iter(self.channels.values())).shape

    def png(self, exposure: float | None = None) -> bytes:
        """The PNG preview as bytes (default: this image's ``exposure``)."""
        return encode_png(self.channels, exposure=self.exposure if exposure is None else exposure)

    def _repr_png_(self) -> bytes:
        return self.png()

    def write(self, exr_path: str | os.PathLike, png_path: str | os.PathLike | None = None,
              exposure: float | None = None) -> tuple[Path, Path]:
        """Write the EXR (every channel, the metadata) and its PNG preview; see :func:`write_outputs`."""
        return write_outputs(exr_path, self.channels, metadata=self.metadata, png_path=png_path,
                             exposure=self.exposure if exposure is None else exposure)

    def __repr__(self) -> str:
        height, width = self.shape
        spp = self.metadata.get("spp")
        return f"Image({width}x{height}, channels {', '.join(self.channels)}" + (f", {spp} spp)" if spp else ")")
