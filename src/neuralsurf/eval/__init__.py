"""Evaluation: surface metrics against a ground truth, and image metrics."""

from neuralsurf.eval.cull import cull_points, scene_filter
from neuralsurf.eval.distance import point_to_mesh_distance
from neuralsurf.eval.image import lpips_or_none, psnr, ssim
from neuralsurf.eval.metrics import GeometryMetrics, evaluate_geometry, sample_surface

__all__ = [
    "GeometryMetrics",
    "cull_points",
    "evaluate_geometry",
    "lpips_or_none",
    "point_to_mesh_distance",
    "psnr",
    "sample_surface",
    "scene_filter",
    "ssim",
]
