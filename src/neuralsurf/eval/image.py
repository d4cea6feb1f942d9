"""Image metrics: PSNR, SSIM (Gaussian window) and LPIPS when the ``lpips`` package is present."""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn.functional as F

PSNR_CAP = 100.0
"""PSNR (dB) reported for identical images, instead of infinity, so results stay JSON numbers."""


def _tensor(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach()


def _image(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    t = _tensor(x).to("cpu", torch.float64)
    if t.ndim != 3 or t.shape[-1] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {tuple(t.shape)}")
    return t


def psnr(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor) -> float:
    """Peak signal-to-noise ratio in dB of two (H, W, 3) images in [0, 1].

    ``10 log10(1 / MSE)``, capped at :data:`PSNR_CAP` (identical images give the cap, never
    inf or NaN).
    """
    a, b = _image(a), _image(b)
    mse = float(((a - b) ** 2).mean())
    if not mse > 0:
        return PSNR_CAP
    return min(PSNR_CAP, -10.0 * math.log10(mse))


def psnr_inside(
    a: np.ndarray | torch.Tensor,
    b: np.ndarray | torch.Tensor,
    mask: np.ndarray | torch.Tensor | None,
) -> float | None:
    """:func:`psnr` over the pixels where ``mask`` (H, W) is true (the object of a capture with
    masks, as NeuS and Neuralangelo score DTU); None where there is no mask or it holds no
    pixel."""
    if mask is None:
        return None
    a, b, m = _image(a), _image(b), _tensor(mask).to("cpu", torch.bool)
    if not m.any():
        return None
    return psnr(a[m][None], b[m][None])


def _gaussian_window(size: int, sigma: float) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(
    a: np.ndarray | torch.Tensor,
    b: np.ndarray | torch.Tensor,
    window: int = 11,
    sigma: float = 1.5,
) -> float:
    """Structural similarity of two (H, W, 3) images in [0, 1] (Wang et al. 2004).

    Gaussian-weighted local statistics (window 11, sigma 1.5) per channel, over the positions
    where the window fits inside the image, with C1 = 0.01^2 and C2 = 0.03^2; the mean over
    positions and channels. Equals ``skimage.metrics.structural_similarity(a, b,
    gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1,
    channel_axis=-1)``.
    """
    a, b = _image(a), _image(b)
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    if min(a.shape[:2]) < window:
        raise ValueError(f"images must be at least {window} pixels on each side for SSIM")
    g = _gaussian_window(window, sigma)
    kernel = (g[:, None] * g[None, :]).expand(3, 1, window, window)
    blur = functools.partial(F.conv2d, weight=kernel, groups=3)
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    mx, my = blur(x), blur(y)
    vx = blur(x * x) - mx**2
    vy = blur(y * y) - my**2
    cxy = blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(s.mean())


def ssim_or_none(
    a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor, window: int = 11
) -> float | None:
    """:func:`ssim`, or None for images smaller than its window on a side (a tiny capture),
    where SSIM is not defined."""
    if min(a.shape[:2]) < window:  # the shape alone: ssim converts the images itself
        return None
    return ssim(a, b, window)


@functools.cache
def _lpips_model(net: str):
    import lpips

    return lpips.LPIPS(net=net, verbose=False).eval()


def lpips_or_none(
    a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor, net: str = "alex"
) -> float | None:
    """LPIPS distance of two (H, W, 3) images in [0, 1], or None when ``lpips`` is not
    installed (it is an optional extra)."""
    try:
        model = _lpips_model(net)
    except ImportError:
        return None
    x = _image(a).float().permute(2, 0, 1)[None] * 2 - 1
    y = _image(b).float().permute(2, 0, 1)[None] * 2 - 1
    with torch.no_grad():
        return float(model(x, y).reshape(()))
