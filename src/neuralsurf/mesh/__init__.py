"""Meshes: block-wise marching cubes of an SDF, clean-up, decimation, colours and UV textures
baked from a run's field, and file input/output."""

from neuralsurf.mesh.bake import colorize, texture
from neuralsurf.mesh.decimate import decimate
from neuralsurf.mesh.extract import (
    Mesh,
    crop_to_sphere,
    extract_mesh,
    keep_largest_component,
    transform,
)
from neuralsurf.mesh.io import PointCloud, load_geometry, load_mesh, save_mesh
from neuralsurf.mesh.texture import TexturedMesh, bake_texture

__all__ = [
    "Mesh",
    "PointCloud",
    "TexturedMesh",
    "bake_texture",
    "colorize",
    "decimate",
    "extract_mesh",
    "crop_to_sphere",
    "keep_largest_component",
    "load_geometry",
    "load_mesh",
    "save_mesh",
    "texture",
    "transform",
]
