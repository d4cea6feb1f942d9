"""What a loader returns: a :class:`Capture` in the input's own world coordinates, and the
:class:`Normalization` that maps its region of interest into the unit sphere.

Every loader (``transforms.py``, ``neus.py``, ``colmap.py``, ``synthetic.py``) and the
normalisation rules (``normalize.py``) import these; the module needs numpy only (no torch),
so reading cameras stays light.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neuralsurf.errors import NeuralsurfError


def in_image(uv, z, width: int, height: int):
    """Whether projected points (pixel coordinates ``uv`` (..., 2), depths ``z`` (...); numpy
    or torch) are in front of the camera and inside its ``width`` x ``height`` image."""
    u, v = uv[..., 0], uv[..., 1]
    return (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def similarity_parts(m: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
    """(s, R, t) of a 4x4 ``world = s R p + t`` (s > 0, R a rotation), or None when ``m`` is
    not one: it mirrors, shears or scales unevenly, or its last row is not 0 0 0 1."""
    a = m[:3, :3]
    s = float(np.cbrt(np.linalg.det(a)))
    if not s > 0 or np.abs(a @ a.T / s**2 - np.eye(3)).max() > 1e-4:
        return None
    if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
        return None
    return s, a / s, m[:3, 3].copy()


@dataclass
class Normalization:
    """A similarity ``world = to_world @ normalised`` and how it was chosen."""

    rule: str
    to_world: np.ndarray  # (4, 4)
    detail: str = ""

    @property
    def center(self) -> np.ndarray:
        return self.to_world[:3, 3]

    @property
    def radius(self) -> float:
        return float(np.cbrt(np.linalg.det(self.to_world[:3, :3])))

    @staticmethod
    def sphere(center, radius: float, rule: str, detail: str = "") -> Normalization:
        if not np.isfinite(radius) or radius <= 0:
            raise NeuralsurfError(f"the bounding sphere radius must be positive, got {radius}")
        center = np.asarray(center, dtype=np.float64)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise NeuralsurfError(
                f"the bounding sphere centre must be 3 finite numbers, got {center}"
            )
        m = np.eye(4)
        m[:3, :3] *= radius
        m[:3, 3] = center
        return Normalization(rule, m, detail)


@dataclass
class Capture:
    """What a loader read, before normalisation. All arrays are for every frame of the input."""

    format: str
    root: Path
    source: str  # file the cameras came from, for error messages
    names: list[str]
    image_paths: list[Path]
    K: np.ndarray  # (N, 3, 3) pixel intrinsics at full resolution
    c2w: np.ndarray  # (N, 4, 4) camera-to-world, OpenCV axes, input world coordinates
    width: int
    height: int
    mask_paths: list[Path] | None = None
    distortion: np.ndarray | None = None  # (N, 6) k1 k2 k3 k4 p1 p2, or None
    splits: dict[str, list[int]] | None = None  # the format's own splits, if it has them
    region: Normalization | None = None  # region of interest given by the format
    points: np.ndarray | None = None  # (M, 3) SfM points, if any
    alpha_background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    frame_labels: list[str] | None = None  # "frame 12 of transforms.json" per frame
    # For in-memory captures (synthetic scenes): frame index -> (rgb (H,W,3), mask (H,W)|None).
    pixels: Callable[[int], tuple[np.ndarray, np.ndarray | None]] | None = None
    background: tuple[float, float, float] | None = None  # known background for in-memory
    pixel_masks: bool = False  # whether ``pixels`` returns masks
    notes: list[str] = field(default_factory=list)
