"""The input of ``neuralsurf process``: a folder of photos or a video, as frames on disk.

Every frame is decoded, turned upright from its EXIF orientation (phones store portrait photos
as rotated landscape pixels plus a tag), optionally shrunk so its longer side is at most
``max_size`` pixels, and written as a PNG named after its source. Structure from motion and
the output then see the same pixels whatever the input was.

Videos are decoded with ffmpeg through ``imageio-ffmpeg`` (every frame is decoded; the
selection happens here so ``--video-fps`` and ``--every`` mean exactly what they say).
HEIC photos are read when ``pillow-heif`` is installed.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from neuralsurf.errors import NeuralsurfError, where

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
HEIC_SUFFIXES = (".heic", ".heif")
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mts", ".wmv", ".mpg")
DEFAULT_VIDEO_FPS = 2.0


@dataclass
class Frames:
    """Frames written to ``folder`` as ``names`` (PNG), all ``width`` x ``height`` pixels."""

    folder: Path
    names: list[str]
    sources: list[str]  # where each frame came from: a file name or "frame K of clip.mp4"
    width: int
    height: int
    from_video: bool
    notes: list[str] = field(default_factory=list)


def is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def heic_reader() -> bool:
    """Register the HEIC reader with Pillow if ``pillow-heif`` is installed; whether it is."""
    if importlib.util.find_spec("pillow_heif") is None:
        return False
    from pillow_heif import register_heif_opener

    register_heif_opener()
    return True


def list_images(folder: Path) -> list[Path]:
    """The photos in ``folder`` (not its subfolders), sorted by name.

    HEIC files without a reader are an error rather than silently left out.
    """
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    heic = [p for p in files if p.suffix.lower() in HEIC_SUFFIXES]
    if heic and not heic_reader():
        raise NeuralsurfError(
            f"{where(folder)}: {len(heic)} HEIC photo(s) (e.g. '{heic[0].name}') need a HEIC "
            "reader: pip install pillow-heif, or convert them to JPEG"
        )
    suffixes = IMAGE_SUFFIXES + (HEIC_SUFFIXES if heic else ())
    return [p for p in files if p.suffix.lower() in suffixes]


def fit_size(width: int, height: int, max_size: int | None) -> tuple[int, int]:
    """The size of a ``width`` x ``height`` image shrunk so its longer side is <= max_size."""
    if max_size is None or max(width, height) <= max_size:
        return width, height
    scale = max_size / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def _save(image: Image.Image, path: Path, max_size: int | None) -> tuple[int, int]:
    size = fit_size(image.width, image.height, max_size)
    if size != image.size:
        image = image.resize(size, Image.Resampling.LANCZOS)
    image.save(path)
    return image.size


def frame_selector(fps: float, video_fps: float | None, every: int | None) -> Callable[[int], bool]:
    """Whether frame k (0-based) of a clip at ``fps`` is kept.

    ``every``: frames 0, N, 2N, ... ; ``video_fps``: the first frame of each 1/F-second slot
    (at most F frames per second of video; all of them when F >= fps).
    """
    if every is not None:
        return lambda k: k % every == 0
    rate = DEFAULT_VIDEO_FPS if video_fps is None else video_fps
    if rate >= fps:
        return lambda k: True
    # Frame k starts at k / fps seconds; keep it when it opens a new 1/rate slot.
    return lambda k: k == 0 or math.floor(k * rate / fps) > math.floor((k - 1) * rate / fps)


def read_folder(
    folder: Path, out: Path, every: int | None = None, max_size: int | None = None
) -> Frames:
    """Decode the photos of ``folder`` (every N-th with ``every``) into PNG frames in ``out``."""
    paths = list_images(folder)
    if every is not None:
        paths = paths[::every]
    out.mkdir(parents=True, exist_ok=True)
    names, sizes = [], {}
    stems: dict[str, Path] = {}
    for p in paths:
        if p.stem in stems:
            raise NeuralsurfError(
                f"{where(folder)}: '{stems[p.stem].name}' and '{p.name}' have the same name "
                "apart from the extension; rename one"
            )
        stems[p.stem] = p
        try:
            with Image.open(p) as im:
                im = ImageOps.exif_transpose(im).convert("RGB")
                size = _save(im, out / f"{p.stem}.png", max_size)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            raise NeuralsurfError(f"cannot read image {where(p)}: {exc}") from None
        names.append(f"{p.stem}.png")
        sizes.setdefault(size, []).append(p.name)
    if len(sizes) > 1:
        listed = ", ".join(
            f"{w}x{h} ({len(n)}, e.g. '{n[0]}')" for (w, h), n in sorted(sizes.items())
        )
        raise NeuralsurfError(
            f"{where(folder)}: the images have different sizes after rotating them upright: "
            f"{listed}; neuralsurf needs one size (one camera) — crop or leave out the odd ones"
        )
    width, height = next(iter(sizes), (0, 0))
    return Frames(out, names, [p.name for p in paths], width, height, from_video=False)


def _decode(path: Path) -> tuple[dict, Iterator[bytes]]:
    """ffmpeg's metadata of a video and its frames as RGB bytes; one-line errors."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise NeuralsurfError(
            f"reading the video {where(path)} needs imageio-ffmpeg: "
            "pip install 'neuralsurf[video]' (or imageio-ffmpeg)"
        ) from None
    frames = imageio_ffmpeg.read_frames(str(path))
    try:
        meta = next(frames)
    except (OSError, RuntimeError, StopIteration) as exc:
        frames.close()
        detail = str(exc).strip().splitlines()
        raise NeuralsurfError(
            f"cannot decode the video {where(path)}: "
            + (detail[-1] if detail else "ffmpeg found no video stream")
        ) from None
    return meta, frames


def read_video(
    path: Path,
    out: Path,
    video_fps: float | None = None,
    every: int | None = None,
    max_size: int | None = None,
) -> Frames:
    """Decode a video and keep the frames chosen by :func:`frame_selector` as PNGs in ``out``.

    With neither option, :data:`DEFAULT_VIDEO_FPS` frames per second of video are kept.
    """
    meta, frames = _decode(path)
    width, height = (int(v) for v in meta["size"])
    fps = float(meta.get("fps") or 0.0)
    if every is None and not fps > 0:
        frames.close()
        raise NeuralsurfError(
            f"{where(path)}: ffmpeg cannot tell the frame rate of this video; "
            "choose frames with --every N instead of --video-fps"
        )
    keep = frame_selector(fps, video_fps, every)
    out.mkdir(parents=True, exist_ok=True)
    names, sources, size = [], [], (width, height)
    decoded = 0
    try:
        for k, data in enumerate(frames):
            decoded = k + 1
            if not keep(k):
                continue
            pixels = np.frombuffer(data, np.uint8).reshape(height, width, 3)
            name = f"frame_{k:06d}.png"
            size = _save(Image.fromarray(pixels), out / name, max_size)
            names.append(name)
            sources.append(f"frame {k} of {path.name}")
    except (OSError, RuntimeError) as exc:
        detail = str(exc).strip().splitlines()
        raise NeuralsurfError(
            f"cannot decode the video {where(path)} after {decoded} frames: "
            + (detail[-1] if detail else "ffmpeg failed")
        ) from None
    finally:
        frames.close()
    if decoded == 0:
        raise NeuralsurfError(f"cannot decode the video {where(path)}: it has no frames")
    rate = f"every {every}th frame" if every else f"{video_fps or DEFAULT_VIDEO_FPS:g} per second"
    note = f"{len(names)} of {decoded} frames of {path.name} ({fps:g} fps) kept, {rate}"
    return Frames(out, names, sources, *size, from_video=True, notes=[note])
