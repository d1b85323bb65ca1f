"""Write rendered frames to an animated GIF (Pillow, always available) or an MP4 (needs imageio-ffmpeg)."""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["save_video"]

_SUFFIXES = (".gif", ".mp4")


def save_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 20,
               progress: str | bool | None = None) -> Path:
    """Write frames (e.g. from ``env.render()`` in ``rgb_array`` mode) to a GIF or MP4, chosen by suffix.

    GIF notes: frame delays are stored in 10 ms units (``fps`` above 50 plays slower in most viewers),
    colours are quantised to a 256-colour palette per frame, and Pillow merges consecutive identical
    frames into one longer frame (the playback time is unchanged, the stored frame count drops).

    Args:
        frames: T >= 1 arrays, all of the same shape (H, W, 3), dtype uint8 (RGB).
        path: output file ending in ``.gif`` or ``.mp4``; missing parent directories are created.
        fps: playback rate [frames/s], a positive int.
        progress: a tqdm bar over the frames being encoded (a string is its description; on stderr, and
            only where stderr is a terminal unless forced by ``True``).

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
    bar = _bar(len(video), progress)
    if suffix == ".gif":
        from PIL import Image

        # Pillow quantises each frame to a palette (the slow part), then writes them in one call.
        # loop=0: repeat forever; the per-frame delay is in ms.
        images = []
        for f in video:
            images.append(Image.fromarray(f).quantize(256, method=Image.Quantize.MEDIANCUT))
            bar.update(1)
        images[0].save(path, format="GIF", save_all=True, append_images=images[1:],
                       duration=round(1000.0 / fps), loop=0)
    else:
        import imageio.v2 as iio2

        # macro_block_size=2: yuv420p needs even sizes; pad by at most one pixel instead of resizing to 16.
        with iio2.get_writer(path, format="FFMPEG", fps=fps, macro_block_size=2) as writer:
            for f in video:
                writer.append_data(f)
                bar.update(1)
    bar.close()
    return path


def _bar(total: int, progress: str | bool | None):
    from tqdm.auto import tqdm

    disable = not progress or (progress is not True and not sys.stderr.isatty())
    return tqdm(total=total, desc=progress if isinstance(progress, str) else "encoding", unit="frame",
                disable=disable, leave=False)
