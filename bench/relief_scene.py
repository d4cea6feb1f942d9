"""The relief object of ``bench/relief.py``: its shape, its mesh and its cameras.

The object is a blob: a sphere of radius ``R0`` whose radius is displaced by a smooth shape
and three bands of relief, each a gyroid pattern of the unit direction ``d`` at one frequency
``k``, peak-normalised and scaled to a known amplitude (``BANDS``)::

    r(d) = R0 + sum_i A_i g_i(d),   g_i(d) = gyroid_k(d) / peak_k,   k = k_i,
    gyroid_k(d) = sin kx cos ky + sin ky cos kz + sin kz cos kx,     (x, y, z) = d

so the surface's relief at each scale is known analytically and ``relief.py`` can measure how
much of each band a reconstruction keeps. ``relief_blender.py`` renders the mesh made here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

R0 = 0.7
# (frequency k, peak amplitude in world units). k = 2 is the blob's shape, not relief; the
# relief's wavelengths on the surface, 2 pi R0 / k = 0.55, 0.18 and 0.069, are about 50, 17
# and 6 pixels in the 200 px renders.
BANDS = ((2, 0.1), (8, 0.04), (24, 0.015), (64, 0.006))
SUBDIVISIONS = 7  # icosphere: 163,842 vertices, edges of 0.0057, 12 per finest wavelength
CAMERA_DISTANCE = 3.0
CAMERA_ANGLE_X = math.radians(40.0)
# The one sun, the same in every view (elevation 50, azimuth -60 degrees): the half of the
# object it lights has shading cues, the other half only the sky's.
SUN = (
    math.cos(math.radians(50)) * math.cos(math.radians(-60)),
    math.cos(math.radians(50)) * math.sin(math.radians(-60)),
    math.sin(math.radians(50)),
)


def fibonacci_sphere(n: int, offset: float = 0.0) -> np.ndarray:
    """(n, 3) unit vectors, evenly spread; ``offset`` in (0, 1) turns the lattice."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (3 - math.sqrt(5)) * i + 2 * math.pi * offset
    rho = np.sqrt(1 - z**2)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


def _gyroid(d: np.ndarray, k: float) -> np.ndarray:
    x, y, z = (k * d).T
    return np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z) + np.sin(z) * np.cos(x)


_PEAKS = {k: float(np.abs(_gyroid(fibonacci_sphere(400_000), k)).max()) for k, _ in BANDS}


def relief(d: np.ndarray) -> np.ndarray:
    """Each band's unit pattern at unit directions ``d: (N, 3)``: (N, len(BANDS)), peak 1."""
    return np.stack([_gyroid(d, k) / _PEAKS[k] for k, _ in BANDS], axis=1)


def radius(d: np.ndarray) -> np.ndarray:
    """The object's radius along unit directions ``d: (N, 3)``: (N,)."""
    return R0 + relief(d) @ np.array([a for _, a in BANDS])


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY, float32 xyz and int32 triangles."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    tri = np.zeros(len(faces), dtype=[("n", "u1"), ("v", "<i4", 3)])
    tri["n"], tri["v"] = 3, faces
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(vertices.astype("<f4").tobytes())
        f.write(tri.tobytes())


def make_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The object as an icosphere displaced along its radius: vertices (V, 3), faces (F, 3)."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=SUBDIVISIONS)
    d = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    return d * radius(d)[:, None], np.asarray(sphere.faces)


def camera_positions(views: int, test_views: int) -> dict[str, list[list[float]]]:
    """Camera centres on a sphere around the object, per split; the test lattice is turned
    by half a step so that no test view repeats a training view."""
    return {
        "train": (fibonacci_sphere(views) * CAMERA_DISTANCE).tolist(),
        "test": (fibonacci_sphere(test_views, offset=0.5) * CAMERA_DISTANCE).tolist(),
    }
