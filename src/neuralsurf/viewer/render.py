"""What the viewer renders: a model (a finished run's or the live trainer's), seen from the
browser's camera, strip by strip so that a render can be abandoned when the camera moves and
so that training runs the viewer's work only in short jobs (:mod:`neuralsurf.viewer.gate`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, TypeVar

import numpy as np
import torch

from neuralsurf.field.model import NeuralSurface
from neuralsurf.mesh import Mesh, crop_to_sphere, extract_mesh, transform
from neuralsurf.render.image import normal_to_image, render_view, to_uint8
from neuralsurf.render.occupancy import OccupancyGrid
from neuralsurf.render.renderer import FieldState, SamplingConfig
from neuralsurf.viewer.gate import call
from neuralsurf.viewer.geometry import Similarity, strip_intrinsics, z_depth

Mode = Literal["rgb", "normals", "depth"]


@dataclass
class ModelView:
    """Everything a render or a mesh needs of a model at one step (read between steps)."""

    model: NeuralSurface
    state: FieldState
    sampling: SamplingConfig
    background: torch.Tensor | None
    occupancy: OccupancyGrid | None
    step: int


T = TypeVar("T")
# How a piece of work on the model is run: on the spot (``gate.call``) or by the training
# thread between steps (``StepGate.run``).
Run = Callable[[Callable[[], T]], T]


@dataclass
class Strip:
    """Rows ``row0:row1`` of a render: colours (rows, W, 3) uint8 and viser's background depth
    (rows, W) float32 in world units."""

    row0: int
    row1: int
    image: np.ndarray
    depth: np.ndarray


def colorize(
    mode: Mode,
    rgb: torch.Tensor,
    normal: torch.Tensor,
    depth: torch.Tensor,
    opacity: torch.Tensor,
    c2w: torch.Tensor,
) -> torch.Tensor:
    """A render as a picture (H, W, 3) in [0, 1]. Depth is grey over the bounding sphere's
    depth range seen from the camera (white = near), the same for every strip and frame;
    normals are camera-space colours (as in ``val/``) over white."""
    match mode:
        case "rgb":
            return rgb
        case "normals":
            a = opacity.clamp(0, 1)[..., None]
            return normal_to_image(normal, c2w) * a + (1 - a)
        case "depth":
            dist = float(c2w[:3, 3].norm())
            near, far = max(dist - 1.0, 0.0), dist + 1.0
            t = depth / opacity.clamp_min(1e-6)
            g = (1 - (t - near) / (far - near)).clamp(0, 1) * (opacity > 0.5)
            return g[..., None].expand(*g.shape, 3)


def render_strips(
    view: Callable[[], ModelView],
    K: torch.Tensor,
    c2w: torch.Tensor,
    width: int,
    height: int,
    mode: Mode,
    sim: Similarity,
    rays_per_strip: int,
    on_strip: Callable[[Strip], None],
    abandon: Callable[[], bool] = lambda: False,
    run: Run = call,
    chunk: int = 4096,
) -> bool:
    """Render a view (K (3, 3), c2w (4, 4) normalised) in strips of rows, each one job for
    ``run`` with the model ``view()`` returns there; ``on_strip`` gets each strip. Returns
    False when ``abandon()`` said so between strips."""
    rows = max(1, rays_per_strip // max(width, 1))

    def strip(row0: int, row1: int) -> Strip:
        k = strip_intrinsics(K, row0)
        v = view()
        r = render_view(
            v.model,
            k,
            c2w,
            width,
            row1 - row0,
            v.state,
            v.sampling,
            v.background,
            chunk=chunk,
            occupancy=v.occupancy,
        )
        img = colorize(mode, r.rgb, r.normal, r.depth, r.opacity, c2w)
        return Strip(row0, row1, to_uint8(img), z_depth(r.depth, r.opacity, k, sim.scale))

    for row0 in range(0, height, rows):
        if abandon():
            return False
        row1 = min(height, row0 + rows)
        on_strip(run(lambda row0=row0, row1=row1: strip(row0, row1)))
    return True


def coarse_mesh(
    view: Callable[[], ModelView],
    resolution: int,
    to_world: np.ndarray,
    run: Run = call,
    device: torch.device | str = "cpu",
) -> Mesh:
    """Marching cubes of the SDF over the bounding sphere's cube, cropped to the sphere and
    mapped to world coordinates; each chunk of SDF queries is one job for ``run``."""

    def sdf(x: torch.Tensor) -> torch.Tensor:
        def job() -> torch.Tensor:
            v = view()
            return v.model.sdf.sdf(x, v.state.level_mask)

        return run(job)

    # Blocks of 32 cells keep each job short (33^3 points).
    mesh = extract_mesh(
        sdf, ((-1.0,) * 3, (1.0,) * 3), resolution, block=32, progress=False, device=device
    )
    return transform(crop_to_sphere(mesh), to_world)
