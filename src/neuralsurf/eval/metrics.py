"""Surface metrics of a predicted mesh against a ground truth: area-uniform samples of each
surface, their distances to the other, and the accuracy, completeness, Chamfer distance and
F-score computed from them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from neuralsurf.errors import NeuralsurfError
from neuralsurf.eval.distance import point_to_mesh_distance
from neuralsurf.mesh.extract import Mesh
from neuralsurf.mesh.io import PointCloud


def _triangle_areas(mesh: Mesh) -> np.ndarray:
    tri = mesh.vertices[mesh.faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def surface_area(mesh: Mesh) -> float:
    return float(_triangle_areas(mesh).sum())


def sample_surface(mesh: Mesh, n: int, seed: int = 0) -> np.ndarray:
    """n points (n, 3) uniformly distributed over the mesh's area."""
    tri = mesh.vertices[mesh.faces]
    area = _triangle_areas(mesh)
    total = area.sum()
    if not total > 0:
        raise NeuralsurfError("cannot sample a mesh with zero surface area")
    rng = np.random.default_rng(seed)
    face = np.minimum(np.searchsorted(np.cumsum(area) / total, rng.random(n)), len(area) - 1)
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


@dataclass
class GeometryMetrics:
    """Surface metrics of a predicted mesh against a ground truth, in the meshes' units."""

    accuracy: float
    """Mean distance from predicted-surface samples to the ground truth."""
    completeness: float
    """Mean distance from ground-truth samples (or GT points) to the predicted mesh."""
    chamfer: float
    """(accuracy + completeness) / 2."""
    precision: float
    """Fraction of predicted samples within tau of the ground truth."""
    recall: float
    """Fraction of ground-truth samples within tau of the prediction."""
    fscore: float
    """Harmonic mean of precision and recall (0 when both are 0)."""
    tau: float
    max_dist: float | None
    n_pred: int
    """Predicted samples evaluated (after culling)."""
    n_gt: int
    """Ground-truth samples evaluated (after culling)."""
    n_pred_excluded: int
    """Predicted samples farther than max_dist, left out of accuracy."""
    n_gt_excluded: int
    """Ground-truth samples farther than max_dist, left out of completeness."""

    def as_dict(self) -> dict:
        return asdict(self)


def _mean_within(d: np.ndarray, max_dist: float | None, what: str) -> tuple[float, int]:
    if max_dist is None:
        return float(d.mean()), 0
    kept = d[d <= max_dist]
    if kept.size == 0:
        raise NeuralsurfError(
            f"every {what} sample is farther than max_dist={max_dist} from the other surface: "
            "are both meshes in the same coordinates and units?"
        )
    return float(kept.mean()), int(d.size - kept.size)


def surface_distances(
    pred: Mesh,
    gt: Mesh | PointCloud | np.ndarray,
    samples: int = 200_000,
    seed: int = 0,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distances :func:`evaluate_geometry` measures: of ``pred``'s surface samples to ``gt``
    and of ``gt``'s samples to ``pred`` (same arguments), and the predicted samples themselves.
    Returns (d_pred (P,), d_gt (G,), pred_points (P, 3))."""
    if len(pred.faces) == 0:
        raise NeuralsurfError("the predicted mesh has no faces")
    rng = np.random.default_rng(seed)
    pred_pts = sample_surface(pred, samples, int(rng.integers(2**32)))
    if isinstance(gt, Mesh):
        gt_pts = sample_surface(gt, samples, int(rng.integers(2**32)))
    else:
        gt_pts = gt.points if isinstance(gt, PointCloud) else np.asarray(gt, np.float64)
        if len(gt_pts) > samples:
            gt_pts = gt_pts[rng.choice(len(gt_pts), samples, replace=False)]
    if keep is not None:
        pred_pts, gt_pts = pred_pts[keep(pred_pts)], gt_pts[keep(gt_pts)]
    for pts, what in ((pred_pts, "predicted"), (gt_pts, "ground-truth")):
        if len(pts) == 0:
            raise NeuralsurfError(f"no {what} surface samples left to evaluate after culling")
    if isinstance(gt, Mesh):
        d_pred = point_to_mesh_distance(pred_pts, gt)
    else:
        d_pred = cKDTree(gt_pts).query(pred_pts, workers=-1)[0]
    d_gt = point_to_mesh_distance(gt_pts, pred)
    return d_pred, d_gt, pred_pts


def evaluate_geometry(
    pred: Mesh,
    gt: Mesh | PointCloud | np.ndarray,
    tau: float = 0.01,
    samples: int = 200_000,
    max_dist: float | None = None,
    seed: int = 0,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> GeometryMetrics:
    """Accuracy, completeness, Chamfer distance and F-score at ``tau`` of ``pred`` against ``gt``.

    ``samples`` points are drawn area-uniformly on each mesh; pred->gt distances are exact
    point-to-triangle distances, or nearest-GT-point distances when ``gt`` is a point cloud
    ((P, 3) array or :class:`PointCloud`), whose points are then used directly as the GT
    samples (a seeded random subset of ``samples`` of them when there are more).
    ``keep(points (P, 3)) -> (P,) bool`` drops samples of both surfaces before measuring (e.g.
    parts no camera saw). With ``max_dist`` (DTU style), distances above it are left out of
    accuracy and completeness (outliers and missing regions stop dominating the means);
    precision and recall always count every sample, a far one being a miss.
    """
    d_pred, d_gt, _ = surface_distances(pred, gt, samples, seed, keep)
    accuracy, pred_out = _mean_within(d_pred, max_dist, "predicted")
    completeness, gt_out = _mean_within(d_gt, max_dist, "ground-truth")
    precision = float(np.mean(d_pred < tau))
    recall = float(np.mean(d_gt < tau))
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return GeometryMetrics(
        accuracy=accuracy,
        completeness=completeness,
        chamfer=0.5 * (accuracy + completeness),
        precision=precision,
        recall=recall,
        fscore=fscore,
        tau=float(tau),
        max_dist=None if max_dist is None else float(max_dist),
        n_pred=len(d_pred),
        n_gt=len(d_gt),
        n_pred_excluded=pred_out,
        n_gt_excluded=gt_out,
    )
