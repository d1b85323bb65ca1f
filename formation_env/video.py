"""Write rendered frames to an animated GIF (Pillow, always available) or an MP4 (needs imageio-ffmpeg)."""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["save_video"]

_SUFFIXES = (".gif", ".mp4")


def save_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 20) -> Path:
    """Write frames (e.g. from ``env.render()`` in ``rgb_array`` mode) to a GIF or MP4, chosen by suffix.

    GIF notes: frame delays are stored in 10 ms units (``fps`` above 50 plays slower in most viewers),
    colours are quantised to a 256-colour palette per frame, and Pillow merges consecutive identical
    frames into one longer frame (the playback time is unchanged, the stored frame count drops).

    Args:
        frames: T >= 1 arrays, all of the same shape (H, W, 3), dtype uint8 (RGB).
        path: output file ending in ``.gif`` or ``.mp4``; missing parent directories are created.
        fps: playback rate [frames/s], a positive int.

    Returns:
        The path written.

    Raises:
        ValueError: no frames, a frame of the wrong shape, dtype or size, a bad ``fps``, an unsupported
            suffix, or ``.mp4`` without an ffmpeg plugin (``pip install imageio-ffmpeg``).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise ValueError(f"path must end in one of {_SUFFIXES}, got {str(path)!r}")
    if isinstance(fps, bool) or not isinstance(fps, (int, np.integer)) or fps <= 0:
        raise ValueError(f"fps must be a positive int, got {fps!r}")
    frames = list(frames)
    if not frames:
        raise ValueError("frames is empty: nothing to write")
    first = np.asarray(frames[0])
    if first.ndim != 3 or first.shape[2] != 3:
        raise ValueError(f"frame 0 must have shape (H, W, 3) (RGB), got {first.shape}")
    for t, f in enumerate(frames):
        f = np.asarray(f)
        if f.shape != first.shape:
            raise ValueError(f"frame {t} has shape {f.shape}, frame 0 has {first.shape}: all frames must match")
        if f.dtype != np.uint8:
            raise ValueError(f"frame {t} has dtype {f.dtype}, expected uint8")
    video = np.stack([np.asarray(f) for f in frames])

    if suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise ValueError("writing .mp4 needs an ffmpeg plugin for imageio: pip install imageio-ffmpeg "
                         "(or save as .gif)")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        import imageio.v3 as iio

        # loop=0: repeat forever. Pillow takes the per-frame delay in ms.
        iio.imwrite(path, video, plugin="pillow", duration=1000.0 / fps, loop=0)
    else:  # pragma: no cover - imageio-ffmpeg is not a dependency of the test environment
        import imageio.v2 as iio2

        # macro_block_size=2: yuv420p needs even sizes; pad by at most one pixel instead of resizing to 16.
        iio2.mimwrite(path, list(video), format="FFMPEG", fps=fps, macro_block_size=2)
    return path
