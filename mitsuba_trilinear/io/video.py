"""H.264 video from rendered frames, through ``imageio-ffmpeg`` (the ``video`` extra), written atomically."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from .atomic import atomic_path

#: What to install when imageio-ffmpeg is missing.
VIDEO_HINT = 'pip install ".[video]"'


def import_ffmpeg(option: str = "--video"):
    """The ``imageio_ffmpeg`` module, or a one-line ``ImportError`` naming ``option`` and the extra."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise ImportError(f"{option}: imageio-ffmpeg is not installed; {VIDEO_HINT}") from None
    return imageio_ffmpeg


def _even(pixels: np.ndarray) -> np.ndarray:
    """Pad to even width and height (repeating the last row / column): H.264 in yuv420p needs them."""
    h, w = pixels.shape[:2]
    return np.pad(pixels, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float = 24.0) -> Path:
    """Write ``(H, W, 3)`` uint8 sRGB frames (one size) as an H.264 MP4 at ``fps`` frames/s, atomically.

    imageio-ffmpeg does not look at how ffmpeg ended, so a video that ffmpeg could not
    finish (a full disk) would pass for written: the video is read back before it is
    renamed into place, and one that does not hold every frame is an ``OSError``.
    ffmpeg itself prints nothing (its lines would come on top of the caller's error).
    """
    ffmpeg = import_ffmpeg()
    path = Path(path)
    with atomic_path(path) as tmp:
        writer = None
        sent = 0
        try:
            for pixels in frames:
                pixels = _even(np.ascontiguousarray(np.asarray(pixels, dtype=np.uint8)[:, :, :3]))
                if writer is None:
                    size = (pixels.shape[1], pixels.shape[0])
                    writer = ffmpeg.write_frames(str(tmp), size, fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                                 macro_block_size=1, quality=8, ffmpeg_log_level="quiet")
                    writer.send(None)  # start ffmpeg
                writer.send(pixels)
                sent += 1
            if writer is None:
                raise ValueError(f"{path}: no frames for the video")
        finally:
            if writer is not None:
                writer.close()
        _check_frames(ffmpeg, tmp, sent)
    return path


def _check_frames(ffmpeg, video: Path, expected: int) -> None:
    """Raise an ``OSError`` unless ffmpeg decodes ``expected`` frames from ``video``."""
    try:
        frames, _ = ffmpeg.count_frames_and_secs(str(video))
    except Exception:  # ffmpeg cannot read it: cut off (no index at its end) or empty
        frames = None
    if frames != expected:
        found = "cannot be read back" if frames is None else f"reads back {frames} of {expected} frames"
        raise OSError(f"ffmpeg did not finish the video: it {found}")


def video_frame_count(path: str | os.PathLike) -> int:
    """The number of frames in a video file, as ffmpeg decodes them."""
    ffmpeg = import_ffmpeg()
    frames, _ = ffmpeg.count_frames_and_secs(str(path))
    return int(frames)
