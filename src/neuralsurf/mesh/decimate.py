"""Quadric edge-collapse decimation (``fast-simplification``, the library trimesh itself uses)."""

from __future__ import annotations

import fast_simplification
import numpy as np

from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh.extract import Mesh, _clean


def check_target_faces(target_faces: int, faces: int) -> None:
    """A one-line error unless 1 <= target_faces <= faces (the mesh's face count)."""
    if target_faces < 1:
        raise NeuralsurfError(f"--target-faces must be at least 1, got {target_faces}")
    if target_faces > faces:
        raise NeuralsurfError(
            f"--target-faces {target_faces} is more than the mesh's {faces} faces "
            "(decimation only removes faces; raise --resolution for a denser mesh)"
        )


def decimate(mesh: Mesh, target_faces: int, aggressiveness: float = 7.0) -> Mesh:
    """The mesh reduced to about ``target_faces`` faces by quadric error decimation.

    Vertex colours are dropped: a decimated vertex is not one of the old ones, so its colour
    must come from the field again (interpolating the dense mesh's colours would blur them).
    ``aggressiveness`` is fast-simplification's ``agg`` (0 keeps the shape best and may stop
    short of the target; 7 is its default). The result has no degenerate faces, so it can
    have a few faces fewer than asked.
    """
    check_target_faces(target_faces, len(mesh.faces))
    if target_faces == len(mesh.faces):
        return Mesh(mesh.vertices.copy(), mesh.faces.copy())
    vertices, faces = fast_simplification.simplify(
        mesh.vertices, mesh.faces.astype(np.int32), target_count=target_faces, agg=aggressiveness
    )
    return _clean(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
