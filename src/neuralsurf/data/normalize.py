"""Choosing the normalised frame: the region of interest mapped into the unit sphere.

Rules, in order of precedence:

- ``user``: ``--center x y z --radius r`` (either may be given alone; the other is estimated);
- ``format``: the format defines it (NeuS/IDR ``scale_mat``, synthetic scenes);
- ``cameras``: object-centric captures, where the optical axes converge in front of (nearly)
  every camera. Centre = least-squares point closest to all optical axes; radius = the largest
  sphere around it that every camera sees whole (``min_i d_i sin(theta_i)``, theta_i the angle
  from the centre's direction to the nearest image border of camera i);
- ``points``: otherwise, from SfM points: median centre, radius = 95th percentile of the
  points' distances to it.
"""

from __future__ import annotations

import numpy as np

from neuralsurf.data.capture import Capture, Normalization
from neuralsurf.errors import NeuralsurfError

CAMERA_CLEARANCE = 0.9  # a sphere stays inside this fraction of the nearest camera's distance


def closest_point_to_axes(c2w: np.ndarray) -> np.ndarray:
    """Least-squares point closest to the optical axes (z column) of (N, 4, 4) cameras."""
    o = c2w[:, :3, 3]
    d = c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    a = proj.sum(0)
    b = np.einsum("nij,nj->i", proj, o)
    return np.linalg.lstsq(a, b, rcond=None)[0]


def points_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """The ``points`` rule's sphere of points (M, 3): median centre, 95th-percentile radius."""
    center = np.median(points, axis=0)
    return center, float(np.percentile(np.linalg.norm(points - center, axis=1), 95))


def visible_radius(c2w: np.ndarray, K: np.ndarray, width: int, height: int, center) -> np.ndarray:
    """Per camera, the radius of the largest sphere at ``center`` it sees whole (<=0: not seen)."""
    out = np.empty(len(c2w))
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=np.float64)
    for i, (m, k) in enumerate(zip(c2w, K, strict=True)):
        p_cam = m[:3, :3].T @ (center - m[:3, 3])
        dist = np.linalg.norm(p_cam)
        rays = np.linalg.solve(k, np.c_[corners, np.ones(4)].T).T  # (4, 3) corner directions
        normals = np.cross(rays, np.roll(rays, -1, axis=0))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        # Signed sines of the angle to each border plane, positive inside the frustum.
        sines = normals @ (p_cam / dist)
        sines *= np.sign(normals @ np.array([0.0, 0.0, 1.0]))
        out[i] = dist * sines.min() if p_cam[2] > 0 else -1.0
    return out


def normalize(
    capture: Capture,
    center: tuple[float, float, float] | None = None,
    radius: float | None = None,
) -> Normalization:
    """Choose the normalised frame for a capture (see the module docstring for the rules)."""
    if center is not None and not (len(center) == 3 and np.all(np.isfinite(center))):
        raise NeuralsurfError(f"--center must be 3 finite numbers, got {list(center)}")
    if radius is not None and not (np.isfinite(radius) and radius > 0):
        raise NeuralsurfError(f"--radius must be a positive number, got {radius}")
    if center is None and radius is None and capture.region is not None:
        return capture.region
    if center is not None and radius is not None:
        return Normalization.sphere(center, radius, "user", "--center and --radius given")
    auto = _estimate(capture)
    if center is None and radius is None:
        return auto
    c = np.asarray(center, np.float64) if center is not None else auto.center
    r = radius if radius is not None else auto.radius
    given = "--center" if center is not None else "--radius"
    return Normalization.sphere(c, r, "user", f"{given} given, the rest from the {auto.rule} rule")


def _estimate(capture: Capture) -> Normalization:
    c2w, K = capture.c2w, capture.K
    center = closest_point_to_axes(c2w)
    radii = visible_radius(c2w, K, capture.width, capture.height, center)
    seen = float((radii > 0).mean())
    if seen >= 0.9 or capture.points is None or len(capture.points) < 10:
        dist = np.linalg.norm(c2w[:, :3, 3] - center, axis=1)
        # A camera whose border passes (almost) through the centre bounds nothing useful.
        positive = radii[radii > 1e-3 * dist]
        if len(positive) == 0:
            r = 0.5 * float(np.min(dist))
            detail = "no camera sees the axes' meeting point; radius = half the nearest camera"
        else:
            # The sphere must fit the cameras that see it; a few that do not (e.g. a view past
            # the object) are ignored rather than shrinking the sphere to nothing.
            r = float(np.min(positive))
            detail = f"optical axes converge; sphere seen whole by {seen:.0%} of the cameras"
        return Normalization.sphere(center, r, "cameras", detail)
    c, r = points_sphere(capture.points)
    return Normalization.sphere(
        c, r, "points", f"median of {len(capture.points)} SfM points, 95th-percentile radius"
    )
