"""How far SfM cameras are from known ones, after the best similarity between the two frames.

SfM recovers cameras up to a similarity (scale, rotation, translation); :func:`umeyama` finds the
one that best maps the SfM camera centres onto reference centres in the least-squares sense
(Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
PAMI 1991), and :func:`centre_errors` measures what is left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Similarity:
    """``y = scale * rotation @ x + translation``."""

    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Map points (P, 3)."""
        return self.scale * x @ self.rotation.T + self.translation


def umeyama(x: np.ndarray, y: np.ndarray) -> Similarity:
    """The similarity minimising ``sum |y_i - (s R x_i + t)|^2`` for points x, y: (P, 3), P >= 3.

    >>> s = umeyama(np.eye(3), 2 * np.eye(3) + 1)
    >>> round(s.scale, 6)
    2.0
    """
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    u, sigma, vt = np.linalg.svd(yc.T @ xc / len(x))
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    rotation = u @ np.diag(d) @ vt
    scale = float((sigma * d).sum() / (xc**2).sum(1).mean())
    return Similarity(scale, rotation, my - scale * rotation @ mx)


def centre_errors(sfm: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, Similarity]:
    """Per camera, the distance (in reference units) between the aligned SfM centre and the
    reference centre; sfm, reference: (N, 3) matching camera centres."""
    sim = umeyama(sfm, reference)
    return np.linalg.norm(sim.apply(sfm) - reference, axis=1), sim
