"""Reading images and masks with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from neuralsurf.errors import NeuralsurfError, where


def read_image(path: Path, context: str | None = None) -> np.ndarray:
    """Read an 8/16-bit image as float32 in [0, 1], shape (H, W, C) with C in {1, 3, 4}."""
    label = where(path, context)
    if not path.is_file():
        raise NeuralsurfError(f"cannot read image {label}: file does not exist")
    if path.stat().st_size == 0:
        raise NeuralsurfError(f"cannot read image {label}: file is empty")
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                arr = np.asarray(im, dtype=np.float32) / 65535.0
            elif mode == "F":
                arr = np.asarray(im, dtype=np.float32)
                if not (np.isfinite(arr).all() and arr.min() >= 0.0 and arr.max() <= 1.0):
                    raise NeuralsurfError(
                        f"cannot read image {label}: a floating-point image must hold values "
                        f"in [0, 1] (this one spans {arr.min():g} to {arr.max():g})"
                    )
            else:
                if _alpha(im):
                    # Every form of transparency (an alpha band, premultiplied 'RGBa'/'La', a
                    # palette's or a colour key's tRNS) becomes a straight RGBA alpha.
                    im = im.convert("RGBA") if mode != "RGBA" else im
                elif mode not in ("L", "RGB"):
                    im = im.convert("RGB")
                arr = np.asarray(im, dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise NeuralsurfError(f"cannot read image {label}: not a readable image ({exc})") from None
    return arr[:, :, None] if arr.ndim == 2 else arr


def _alpha(im: Image.Image) -> bool:
    """Whether an opened image carries transparency in any form Pillow has."""
    return "A" in im.getbands() or "a" in im.mode or "transparency" in im.info


def has_alpha(path: Path, context: str | None = None) -> bool:
    """Whether an image has an alpha channel, from its header alone (no pixel decode).

    Agrees with :func:`read_image` returning 4 channels; a file PIL cannot open goes through
    :func:`read_image` so the user gets its one-line error.
    """
    try:
        with Image.open(path) as im:
            return _alpha(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        return read_image(path, context).shape[-1] == 4


def read_mask(path: Path, context: str | None = None) -> np.ndarray:
    """Read a mask image as bool (H, W): a pixel is object where its mean value is > 0.5."""
    arr = read_image(path, context)
    return arr[..., :3].mean(-1) > 0.5 if arr.shape[-1] >= 3 else arr[..., 0] > 0.5


def composite(rgba: np.ndarray, background: tuple[float, float, float]) -> np.ndarray:
    """Composite straight-alpha RGBA (H, W, 4) onto a background colour -> (H, W, 3)."""
    alpha = rgba[..., 3:4]
    return rgba[..., :3] * alpha + np.asarray(background, np.float32) * (1.0 - alpha)


def resize(arr: np.ndarray, factor: int) -> np.ndarray:
    """Downscale (H, W, C) by an integer factor with area averaging (box filter).

    The image is cropped to a multiple of ``factor`` first; with pixel centres at +0.5 the
    intrinsics then scale exactly by 1/factor.
    """
    if factor == 1:
        return arr
    h, w = arr.shape[0] // factor * factor, arr.shape[1] // factor * factor
    a = arr[:h, :w].reshape(h // factor, factor, w // factor, factor, -1)
    return a.mean(axis=(1, 3))
