"""Exact Euclidean distance from points to a triangle mesh.

libigl's AABB tree (``igl.point_mesh_squared_distance``): on 100k points near a 655k-face
mesh it took 3.0 s where our own k-d-tree-of-patches search took 17 s, with distances equal
to 5e-16. A triangle with repeated or collinear corners is measured as its segments;
vertices no face uses are ignored.
"""

from __future__ import annotations

import igl
import numpy as np

from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh.extract import Mesh


def point_to_mesh_distance(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Distances (P,) from points (P, 3) to the nearest point of any triangle of ``mesh``."""
    if len(mesh.faces) == 0:
        raise NeuralsurfError("cannot measure distances to a mesh with no faces")
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if len(p) == 0:
        return np.zeros(0)
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    squared, _, _ = igl.point_mesh_squared_distance(p, v, f)
    return np.sqrt(squared)
