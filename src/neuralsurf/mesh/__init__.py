"""Meshes: block-wise marching cubes of an SDF, clean-up, and file input/output."""

from neuralsurf.mesh.extract import (
    Mesh,
    crop_to_sphere,
    extract_mesh,
    keep_largest_component,
    transform,
)
from neuralsurf.mesh.io import PointCloud, load_geometry, load_mesh, save_mesh

__all__ = [
    "Mesh",
    "PointCloud",
    "extract_mesh",
    "crop_to_sphere",
    "keep_largest_component",
    "load_geometry",
    "load_mesh",
    "save_mesh",
    "transform",
]
