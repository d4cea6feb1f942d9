"""Which points a capture's cameras saw: the surface an evaluation may fairly score."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from neuralsurf.data.cameras import project
from neuralsurf.data.capture import in_image


def cull_points(
    points: np.ndarray,
    K: np.ndarray | torch.Tensor,
    c2w: np.ndarray | torch.Tensor,
    width: int,
    height: int,
    masks: np.ndarray | torch.Tensor | None = None,
    distortion: np.ndarray | torch.Tensor | None = None,
) -> np.ndarray:
    """Which points (P, 3) the cameras saw: (P,) bool.

    K: (N, 3, 3) pixel intrinsics; c2w: (N, 4, 4) OpenCV camera-to-world, in the points'
    frame; masks: (N, H, W) bool; distortion: (N, 6) as in :func:`project`. A point is kept
    when it is in front of at least one camera and inside its image; with masks it must also
    fall inside the mask of *every* view whose image it is in (the visual hull: a silhouette
    mask covers the object in every view, so a surface point on the background of any view
    is not part of the object). Occlusion is not tested.
    """
    pts = torch.as_tensor(np.asarray(points), dtype=torch.float64).reshape(-1, 3)
    K = torch.as_tensor(K, dtype=torch.float64)
    c2w = torch.as_tensor(c2w, dtype=torch.float64)
    seen = torch.zeros(len(pts), dtype=torch.bool)
    off_mask = torch.zeros(len(pts), dtype=torch.bool)
    for i in range(len(K)):
        dist = None if distortion is None else torch.as_tensor(distortion[i], dtype=torch.float64)
        uv, z = project(pts, K[i], c2w[i], dist)
        inside = in_image(uv, z, width, height)
        seen |= inside
        if masks is not None:
            m = torch.as_tensor(np.asarray(masks[i]), dtype=torch.bool)
            col = uv[inside, 0].long().clamp(0, width - 1)
            row = uv[inside, 1].long().clamp(0, height - 1)
            off_mask[inside] |= ~m[row, col]
    return (seen & ~off_mask).numpy()


def scene_filter(data: str) -> Callable[[np.ndarray], np.ndarray]:
    """keep(points (P, 3) world) -> (P,) bool: the points the cameras of the capture at
    ``data`` saw (see :func:`cull_points`), for ``evaluate_geometry(keep=...)``."""
    from neuralsurf.data.load import load_scene

    scene = load_scene(data, split="all")
    masks = scene.masks

    def keep(points: np.ndarray) -> np.ndarray:
        p = scene.world_to_normalized(torch.as_tensor(points, dtype=torch.float64)).numpy()
        return cull_points(
            p, scene.K, scene.c2w, scene.width, scene.height, masks, scene.distortion
        )

    return keep
