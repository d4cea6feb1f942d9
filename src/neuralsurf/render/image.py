"""Rendering whole views in chunks (validation, ``render``, ``eval --images``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from neuralsurf.chunks import Chunks
from neuralsurf.data.cameras import camera_rays
from neuralsurf.field.model import NeuralSurface
from neuralsurf.render.occupancy import OccupancyGrid
from neuralsurf.render.renderer import FieldState, SamplingConfig, render_rays


@dataclass
class ImageRender:
    """A rendered view: rgb (H, W, 3), normal (H, W, 3) in the normalised frame, depth (H, W),
    opacity (H, W)."""

    rgb: torch.Tensor
    normal: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor


def render_view(
    model: NeuralSurface,
    K: torch.Tensor,
    c2w: torch.Tensor,
    width: int,
    height: int,
    state: FieldState,
    sampling: SamplingConfig,
    background_color: torch.Tensor | None,
    distortion: torch.Tensor | None = None,
    chunk: int | Chunks = 1024,
    occupancy: OccupancyGrid | None = None,
) -> ImageRender:
    """Render a camera (K (3,3), c2w (4,4) in the normalised frame) at width x height, with the
    model in eval mode (and back in its own mode after).

    ``chunk``: rays rendered at a time; on GPU out-of-memory it halves (a :class:`Chunks`
    passed in keeps the smaller size for the next views).
    """
    if width < 1 or height < 1:
        raise ValueError(f"cannot render a view of {width} x {height} pixels")
    device = next(model.parameters()).device
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pixels = torch.stack([xs, ys], -1).reshape(-1, 2)
    rays_o, rays_d = camera_rays(
        K.cpu(), c2w.cpu(), pixels, None if distortion is None else distortion.cpu()
    )
    # Numerical gradients need no graph; analytical ones need autograd even at test time.
    needs_grad = state.gradient_mode == "analytical"

    def render_chunk(start: int, stop: int) -> list[torch.Tensor]:
        with torch.set_grad_enabled(needs_grad):
            out = render_rays(
                model,
                rays_o[start:stop].to(device),
                rays_d[start:stop].to(device),
                state,
                sampling,
                background_color,
                perturb=False,
                laplacian=False,
                occupancy=occupancy,
            )
        return [getattr(out, k).detach().cpu() for k in ("rgb", "normal", "depth", "opacity")]

    chunks = chunk if isinstance(chunk, Chunks) else Chunks(chunk, "rays")
    was_training = model.training  # a training model lends itself for a view (validation)
    model.eval()
    try:
        parts = chunks.map(render_chunk, rays_o.shape[0])
    finally:
        model.train(was_training)
    rgb, normal, depth, opacity = (
        torch.cat(p).reshape(height, width, *p[0].shape[1:]) for p in zip(*parts, strict=True)
    )
    return ImageRender(rgb.clamp(0, 1), normal, depth, opacity)


def normal_to_image(normal: torch.Tensor, c2w: torch.Tensor) -> torch.Tensor:
    """Colour-code normals in camera space (OpenCV axes): (H, W, 3) -> (H, W, 3) in [0, 1]."""
    cam = normal @ c2w[:3, :3].to(normal)
    cam = cam * torch.tensor([1.0, -1.0, -1.0])  # x right, y up, z towards the viewer
    return (cam * 0.5 + 0.5).clamp(0, 1)


def depth_to_image(depth: torch.Tensor, opacity: torch.Tensor) -> torch.Tensor:
    """Normalise depth to [0, 1] over covered pixels, grey-scale (H, W, 3)."""
    valid = opacity > 0.5
    d = torch.zeros_like(depth)
    if valid.any():
        lo, hi = depth[valid].min(), depth[valid].max()
        d = ((depth - lo) / (hi - lo).clamp_min(1e-6)).clamp(0, 1)
    d = torch.where(valid, 1.0 - d, torch.zeros_like(d))
    return d[..., None].expand(*d.shape, 3)


def shaded_normals(r: ImageRender, c2w: torch.Tensor) -> torch.Tensor:
    """Grey Lambertian shading of the normals with a light at the camera, (H, W, 3)."""
    view = -c2w[:3, 2].to(r.normal)
    shade = (r.normal @ view).clamp(0, 1) * 0.8 + 0.2
    shade = torch.where(r.opacity > 0.5, shade, torch.ones_like(shade))
    return shade[..., None].expand(*shade.shape, 3)


def to_uint8(img: torch.Tensor) -> np.ndarray:
    """(H, W, C) floats in [0, 1] (clamped) as uint8."""
    return (img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
