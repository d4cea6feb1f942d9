"""How far SfM cameras are from known ones, after the best similarity between the two frames
(for the benches and the tests of `neuralsurf process`).

SfM recovers cameras up to a similarity (scale, rotation, translation); :func:`umeyama` finds the
one that best maps the SfM camera centres onto reference centres in the least-squares sense
(Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
PAMI 1991), and :func:`centre_errors` measures what is left; :func:`align_centres` does both
for centres keyed by image name, as :func:`model_centres` and :func:`capture_centres` give them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralsurf.data import colmap
from neuralsurf.data.capture import Capture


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


def model_centres(model_dir: Path) -> dict[str, np.ndarray]:
    """Image stem -> camera centre (3,) of a COLMAP model (e.g. a processed ``DATA/sparse/0``)."""
    model = colmap.read_model(model_dir)
    return {Path(im.name).stem: colmap.c2w(im)[:3, 3] for im in colmap.registered(model)}


def capture_centres(cap: Capture) -> dict[str, np.ndarray]:
    """Image stem -> camera centre (3,) of a loaded capture."""
    return {Path(n).stem: c[:3, 3] for n, c in zip(cap.names, cap.c2w, strict=True)}


def align_centres(
    found: dict[str, np.ndarray], reference: dict[str, np.ndarray]
) -> tuple[np.ndarray, Similarity]:
    """:func:`centre_errors` of the ``found`` centres against the ``reference`` centres of the
    same names (every found name must be in the reference), in sorted name order."""
    names = sorted(found)
    return centre_errors(
        np.stack([found[n] for n in names]), np.stack([reference[n] for n in names])
    )
