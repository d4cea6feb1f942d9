"""Evaluation: surface metrics against a ground truth, and image metrics."""

from neuralsurf.eval.geometry import (
    GeometryMetrics,
    cull_points,
    evaluate_geometry,
    point_to_mesh_distance,
    sample_surface,
)
from neuralsurf.eval.image import lpips_or_none, psnr, ssim

__all__ = [
    "GeometryMetrics",
    "cull_points",
    "evaluate_geometry",
    "lpips_or_none",
    "point_to_mesh_distance",
    "psnr",
    "sample_surface",
    "ssim",
]
