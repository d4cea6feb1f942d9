"""Camera math shared by every loader: ray generation, distortion, projection, checks.

Conventions: OpenCV camera axes (x right, y down, z forward), camera-to-world 4x4 matrices,
pixel (col i, row j) covers [i, i+1) x [j, j+1), so the ray through its centre uses (i+0.5, j+0.5).

Distortion coefficients are stored as ``(k1, k2, k3, k4, p1, p2)`` acting on normalised camera
coordinates (x, y) = (X/Z, Y/Z)::

    r2 = x^2 + y^2
    radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3 + k4 r2^4
    xd = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    yd = y radial + p1 (r2 + 2 y^2) + 2 p2 x y

which is OpenCV's radial-tangential model (with an optional r^8 term, as nerfstudio does).
"""

from __future__ import annotations

import numpy as np
import torch

from neuralsurf.errors import NeuralsurfError


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(..., 3, 3) camera-to-world rotations of cameras at ``eye`` (..., 3) looking at
    ``target``, OpenCV axes: x right, y down, z forward, image up (-y) the projection of ``up``."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    right = np.cross(forward, up)
    right = right / np.linalg.norm(right, axis=-1, keepdims=True)
    return np.stack([right, np.cross(forward, right), forward], -1)


def distort(xy: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Apply distortion to normalised coordinates. xy: (..., 2), dist: (..., 6) -> (..., 2)."""
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, k3, k4, p1, p2 = dist.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return torch.stack([xd, yd], -1)


def undistort(xy_d: torch.Tensor, dist: torch.Tensor, iterations: int = 10) -> torch.Tensor:
    """Invert :func:`distort` by Newton's method. xy_d: (..., 2), dist: (..., 6) -> (..., 2)."""
    xy = xy_d.clone()
    k1, k2, k3, k4, p1, p2 = dist.unbind(-1)
    for _ in range(iterations):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
        d_radial = k1 + r2 * (2 * k2 + r2 * (3 * k3 + r2 * 4 * k4))  # d radial / d r2
        fx, fy = (distort(xy, dist) - xy_d).unbind(-1)
        # The Jacobian of distort is symmetric: d xd / dy = d yd / dx = fxy.
        fx_x = radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x
        fxy = 2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y
        fy_y = radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x
        det = fx_x * fy_y - fxy * fxy
        step_x = (fx * fy_y - fy * fxy) / det
        step_y = (fy * fx_x - fx * fxy) / det
        xy = xy - torch.stack([step_x, step_y], -1)
    return xy


def camera_rays(
    K: torch.Tensor,
    c2w: torch.Tensor,
    pixels: torch.Tensor,
    distortion: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through pixel centres.

    K: (P, 3, 3) or (3, 3), c2w: (P, 4, 4) or (4, 4), pixels: (P, 2) integer (col, row)
    or float pixel coordinates (floats are used as given, integers get +0.5),
    distortion: (P, 6) or (6,) or None.
    Returns origins (P, 3) and unit directions (P, 3) in the frame of ``c2w``.
    """
    uv = pixels.to(K.dtype) + 0.5 if not pixels.is_floating_point() else pixels.to(K.dtype)
    K = K.expand(uv.shape[0], 3, 3) if K.dim() == 2 else K
    c2w = c2w.expand(uv.shape[0], 4, 4) if c2w.dim() == 2 else c2w
    x = (uv[:, 0] - K[:, 0, 2] - K[:, 0, 1] * (uv[:, 1] - K[:, 1, 2]) / K[:, 1, 1]) / K[:, 0, 0]
    y = (uv[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    xy = torch.stack([x, y], -1)
    if distortion is not None:
        xy = undistort(xy, distortion.expand(uv.shape[0], 6).to(K.dtype))
    d_cam = torch.cat([xy, torch.ones_like(xy[:, :1])], -1)
    d = torch.einsum("pij,pj->pi", c2w[:, :3, :3], d_cam)
    return c2w[:, :3, 3].clone(), d / d.norm(dim=-1, keepdim=True)


def project(
    points: torch.Tensor,
    K: torch.Tensor,
    c2w: torch.Tensor,
    distortion: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into one camera. points: (P, 3), K: (3, 3), c2w: (4, 4).

    Returns pixel coordinates (P, 2) as continuous (u, v) (a pixel centre is at i+0.5) and
    depths (P,) along the optical axis.
    """
    w2c = torch.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    xy = cam[:, :2] / z[:, None]
    if distortion is not None:
        xy = distort(xy, distortion.expand(xy.shape[0], 6))
    u = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
    v = K[1, 1] * xy[:, 1] + K[1, 2]
    return torch.stack([u, v], -1), z


def check_poses(c2w: np.ndarray, names: list[str], source: str) -> None:
    """Reject non-finite poses and rotations that are not orthonormal with det +1."""
    for i, m in enumerate(c2w):
        if not np.all(np.isfinite(m)):
            raise NeuralsurfError(f"{source}: pose of '{names[i]}' contains NaN or inf")
        if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise NeuralsurfError(
                f"{source}: pose of '{names[i]}' has bottom row {m[3].tolist()}, "
                "expected [0, 0, 0, 1]"
            )
        r = m[:3, :3]
        err = np.abs(r @ r.T - np.eye(3)).max()
        if err > 1e-3 or np.linalg.det(r) < 0:
            raise NeuralsurfError(
                f"{source}: pose of '{names[i]}' is not a rigid transform "
                f"(rotation is not orthonormal: |R R^T - I| = {err:.3g}, det = "
                f"{np.linalg.det(r):.3g})"
            )


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """Convert OpenGL camera axes (y up, looking along -z) to OpenCV: negate columns 1, 2."""
    out = c2w.copy()
    out[..., :3, 1:3] *= -1
    return out
