"""A trained run: open its folder (a finished or interrupted ``fit``), and mesh or render it.

    >>> r = open_run("runs/x")
    >>> mesh = r.mesh(resolution=512)  # world coordinates
    >>> img = r.render(K, c2w, 640, 480)  # K (3, 3), c2w (4, 4) in the normalised frame

The checkpoint layout is :mod:`neuralsurf.checkpoint`'s; the model is rebuilt from the
run's :class:`TrainConfig`. Nothing here trains: the trainer is not imported.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neuralsurf.checkpoint import CHECKPOINT, load_weights, read_checkpoint
from neuralsurf.chunks import Chunks
from neuralsurf.data.spec import DataSpec
from neuralsurf.device import pick_device
from neuralsurf.distributed import Group
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.field.model import NeuralSurface
from neuralsurf.mesh.extract import (
    Mesh,
    SdfFn,
    crop_to_sphere,
    extract_mesh,
    keep_largest_component,
    transform,
)
from neuralsurf.mesh.texture import RadianceFn, vertex_colors
from neuralsurf.render.image import ImageRender, render_view
from neuralsurf.render.occupancy import OccupancyGrid
from neuralsurf.render.renderer import FieldState
from neuralsurf.settings.config import TrainConfig
from neuralsurf.settings.field_state import build_model, field_state, resolutions_of
from neuralsurf.settings.schedules import growth_of, step_values


class NoSurfaceError(NeuralsurfError):
    """The SDF has no zero level set in the region meshed."""


@dataclass
class Run:
    """A trained model with what is needed to use it."""

    path: Path
    cfg: TrainConfig
    data: DataSpec
    model: NeuralSurface
    step: int
    to_world: np.ndarray  # (4, 4) normalised -> world
    background_color: torch.Tensor | None
    device: torch.device
    schedule_step: int | None = None  # where the schedules are (time-budget runs), else step

    def field_state(self) -> FieldState:
        res = resolutions_of(self.model)
        at = self.step if self.schedule_step is None else self.schedule_step
        values = step_values(self.cfg.schedule, at, res, growth_of(res))
        return field_state(self.model, self.cfg, values)

    def occupancy(self) -> OccupancyGrid | None:
        """An occupancy grid refreshed from the final SDF (faster renders), if the run used one."""
        res = self.cfg.sampling.occupancy_res
        if res <= 0:
            return None
        grid = OccupancyGrid(res, self.cfg.sampling.occupancy_margin, self.device)
        grid.update(self.sdf_fn())
        return grid

    def sdf_fn(self) -> SdfFn:
        return functools.partial(self.model.sdf.sdf, level_mask=self.field_state().level_mask)

    def radiance_fn(self) -> RadianceFn:
        """The colour network at points, normals and view directions (mean appearance)."""
        state = self.field_state()

        def radiance(x: torch.Tensor, normal: torch.Tensor, view_dir: torch.Tensor) -> torch.Tensor:
            _, feature = self.model.sdf(x, state.level_mask)
            return self.model.color(x, normal, view_dir, feature, None)

        return radiance

    def shade(self, mesh: Mesh) -> Mesh:
        """``mesh`` (normalised frame) with vertex colours from the colour network."""
        h = self.field_state().eps
        return vertex_colors(mesh, self.sdf_fn(), self.radiance_fn(), h, device=self.device)

    def mesh(
        self,
        resolution: int,
        block: int = 128,
        colors: bool = False,
        keep_largest: bool = False,
        progress: bool = True,
        group: Group | None = None,
        crop: bool = True,
    ) -> Mesh | None:
        """The surface in the input's world coordinates, by marching cubes on a
        ``resolution``^3 grid over the bounding sphere's cube, ``block``^3 cells at a time
        (None on the processes of a ``group`` other than rank 0, which share the blocks).
        ``colors``: vertex colours from the colour network; ``crop``: only the part inside
        the bounding sphere, the region the run models (:func:`crop_to_sphere`)."""
        if resolution < 8 or resolution > 8192:
            raise NeuralsurfError(f"--resolution must be between 8 and 8192, got {resolution}")
        if block < 4 or block > 1024:
            raise NeuralsurfError(f"--block must be between 4 and 1024, got {block}")
        mesh = extract_mesh(
            self.sdf_fn(),
            ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
            resolution,
            block=block,
            progress=progress,
            device=self.device,
            group=group,
        )
        if mesh is None:
            return None
        if crop:
            mesh = crop_to_sphere(mesh)
        if len(mesh.faces) == 0:
            raise NoSurfaceError(
                f"the SDF of run '{self.path}' has no zero level set inside the bounding sphere "
                "(training failed or has barely started)"
            )
        if keep_largest:
            mesh = keep_largest_component(mesh)
        if colors:
            mesh = self.shade(mesh)
        return transform(mesh, self.to_world)

    def render(
        self,
        K: torch.Tensor,
        c2w: torch.Tensor,
        width: int,
        height: int,
        distortion: torch.Tensor | None = None,
        occupancy: OccupancyGrid | None = None,
        chunks: Chunks | None = None,
    ) -> ImageRender:
        """A view of the run: K (3, 3) pixel intrinsics, c2w (4, 4) OpenCV camera-to-world in
        the normalised frame, distortion (6,) as in :func:`neuralsurf.data.cameras.project`.
        ``occupancy`` (:meth:`occupancy`) skips empty space; ``chunks`` keeps a chunk size
        halved on out-of-memory for the next views."""
        return render_view(
            self.model,
            K,
            c2w,
            width,
            height,
            self.field_state(),
            self.cfg.sampling,
            self.background_color,
            distortion,
            chunk=chunks or self.cfg.render_chunk,
            occupancy=occupancy,
        )


def open_run(path: Path | str, device: str = "auto", checkpoint: Path | str | None = None) -> Run:
    """Open a run folder (its ``checkpoint.pt``, or another checkpoint file of it)."""
    path = Path(path)
    if not path.is_dir():
        what = "it is a file" if path.exists() else "it does not exist"
        raise NeuralsurfError(f"{where(path)} is not a run folder ({what})")
    file = Path(checkpoint) if checkpoint else path / CHECKPOINT
    ck = read_checkpoint(file)
    model = build_model(ck.cfg, ck.n_images, ck.background)
    load_weights(file, model, ck.model)
    dev = pick_device(device)
    model.to(dev).eval()
    return Run(
        path,
        ck.cfg,
        ck.data,
        model,
        ck.step,
        ck.to_world,
        None if ck.background_color is None else torch.tensor(ck.background_color, device=dev),
        dev,
        ck.schedule_step,
    )
