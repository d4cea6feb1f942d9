"""Frames and cameras between a run's normalised frame and the viewer's world frame.

A run models its scene in a normalised frame (region of interest = unit sphere); the viewer
shows everything in the capture's world coordinates through the run's ``to_world``, a
similarity ``x_world = s R x + t``. Cameras are OpenCV (x right, y down, z forward) on both
sides, as in viser. Plain numpy/torch: no viser needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from neuralsurf.data.capture import similarity_parts
from neuralsurf.render.image import to_uint8


@dataclass(frozen=True)
class Similarity:
    """``x_world = scale * rotation @ x + translation``; rotation (3, 3) proper (det +1)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    @staticmethod
    def of(to_world: np.ndarray) -> Similarity | None:
        """The similarity of a 4x4 ``to_world``, or None when it is not one (it mirrors or
        shears): then the viewer shows the normalised frame instead."""
        parts = similarity_parts(np.asarray(to_world, np.float64).reshape(4, 4))
        return None if parts is None else Similarity(*parts)

    @staticmethod
    def identity() -> Similarity:
        return Similarity(1.0, np.eye(3), np.zeros(3))

    def point(self, x: np.ndarray) -> np.ndarray:
        """Normalised points (..., 3) -> world points (..., 3)."""
        return self.scale * np.asarray(x, np.float64) @ self.rotation.T + self.translation

    def world_pose(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A normalised camera-to-world (4, 4) -> world (rotation (3, 3), position (3,))."""
        c2w = np.asarray(c2w, np.float64)
        return self.rotation @ c2w[:3, :3], self.point(c2w[:3, 3])

    def normalised_pose(self, rotation: np.ndarray, position: np.ndarray) -> torch.Tensor:
        """A world camera (rotation (3, 3), position (3,)) -> normalised camera-to-world
        (4, 4) float32, what :func:`~neuralsurf.render.image.render_view` takes."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T @ np.asarray(rotation, np.float64)
        m[:3, 3] = self.rotation.T @ (np.asarray(position, np.float64) - self.translation)
        m[:3, 3] /= self.scale
        return torch.from_numpy(m).float()


def up_direction(rotations: np.ndarray) -> np.ndarray:
    """The capture's up: the mean of the cameras' up axes (-y in OpenCV), rotations (N, 3, 3);
    +z when they cancel out."""
    up = -np.asarray(rotations, np.float64).reshape(-1, 3, 3)[:, :, 1].mean(0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


def view_intrinsics(fov_y: float, aspect: float, max_side: int) -> tuple[torch.Tensor, int, int]:
    """Pinhole K (3, 3) and (width, height) of a viewer camera of vertical field of view
    ``fov_y`` (radians) and ``aspect`` (width / height), the longer side ``max_side`` pixels."""
    aspect = float(np.clip(aspect, 0.1, 10.0))
    if aspect >= 1:
        w, h = max_side, max(1, round(max_side / aspect))
    else:
        w, h = max(1, round(max_side * aspect)), max_side
    f = (h / 2) / np.tan(float(np.clip(fov_y, 0.05, 3.0)) / 2)
    K = torch.tensor([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]], dtype=torch.float32)
    return K, w, h


def strip_intrinsics(K: torch.Tensor, row0: int) -> torch.Tensor:
    """K of the rows ``row0:`` of an image: the same camera with the principal point moved."""
    k = K.clone()
    k[1, 2] -= row0
    return k


FAR = 160.0  # viser packs depth in 24 bits of 1e-5 units: about 167 at most


def z_depth(
    depth: torch.Tensor, opacity: torch.Tensor, K: torch.Tensor, scale: float
) -> np.ndarray:
    """Viser's background depth (H, W) float32: distance along the camera's z axis in world
    units, from a render's ray depth (H, W, normalised units, weighted by opacity); pixels the
    object does not cover are far away, so the scene's frustums and sphere stay visible."""
    h, w = depth.shape
    u = (torch.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    v = (torch.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    cos = 1.0 / torch.sqrt(1.0 + u[None] ** 2 + v[:, None] ** 2)
    z = depth / opacity.clamp_min(1e-6) * cos * scale
    return torch.where(opacity > 0.5, z, torch.full_like(z, FAR)).clamp(0, FAR).numpy()


def sphere_circles(sim: Similarity, n: int = 96) -> np.ndarray:
    """Three great circles of the bounding (unit) sphere in world coordinates, as line
    segments (3 n, 2, 3)."""
    a = np.linspace(0, 2 * np.pi, n + 1)
    c, s, z = np.cos(a), np.sin(a), np.zeros_like(a)
    circles = [np.stack(p, -1) for p in ((c, s, z), (c, z, s), (z, c, s))]
    segs = [np.stack([p[:-1], p[1:]], 1) for p in circles]
    return sim.point(np.concatenate(segs))


def thumbnail(image: torch.Tensor, max_side: int = 96) -> np.ndarray:
    """An image (H, W, 3) float in [0, 1] shrunk to at most ``max_side``: (h, w, 3) uint8."""
    img = image.permute(2, 0, 1)[None].float()
    h, w = img.shape[-2:]
    f = max(1, int(np.ceil(max(h, w) / max_side)))
    if f > 1:
        img = torch.nn.functional.avg_pool2d(img, f, ceil_mode=True)
    return to_uint8(img[0].permute(1, 2, 0))
