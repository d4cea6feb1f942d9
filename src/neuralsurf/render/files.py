"""Rendered views as files: PNGs and orbit videos, each written under a temporary name and
renamed when complete."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

from neuralsurf.atomic import atomic_write_bytes


def save_png(pixels: np.ndarray, path: Path) -> None:
    """(H, W, 3) uint8 as a PNG, atomically."""
    atomic_write_bytes(path, lambda f: Image.fromarray(pixels).save(f, format="PNG"))


def write_video(frames: list[np.ndarray], path: Path, fps: int = 12) -> Path:
    """mp4 when imageio's ffmpeg plugin is installed (imageio-ffmpeg), else an animated gif;
    either is written under a temporary name and renamed when complete.

    Returns the path written.
    """
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 - only checks that the mp4 writer exists

        mp4 = path.with_suffix(".mp4")
        tmp = mp4.with_name(f".{mp4.name}.tmp.mp4")  # ffmpeg picks the container from the suffix
        try:
            with imageio.get_writer(tmp, format="FFMPEG", fps=fps, macro_block_size=1) as w:
                for f in frames:
                    w.append_data(f)
            os.replace(tmp, mp4)
        finally:
            tmp.unlink(missing_ok=True)
        return mp4
    # ffmpeg fails in many ways (missing binary, broken pipe when the disk fills); the gif is
    # written atomically and reports a full disk itself.
    except (ImportError, RuntimeError, ValueError, OSError, TypeError):
        gif = path.with_suffix(".gif")
        atomic_write_bytes(
            gif,
            lambda f: Image.fromarray(frames[0]).save(
                f,
                format="GIF",
                save_all=True,
                append_images=[Image.fromarray(f) for f in frames[1:]],
                duration=int(1000 / fps),
                loop=0,
            ),
        )
        return gif
