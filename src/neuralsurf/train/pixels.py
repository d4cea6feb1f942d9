"""Which pixels a step trains on: uniformly at random, or where the colour error is.

:class:`ErrorMap` follows instant-ngp's error map: every training image is cut into tiles of
``tile`` x ``tile`` pixels, each tile remembers the colour error of the last rays drawn in it,
and a share of each step's rays (``1 - uniform_share``) is drawn tile by tile in proportion
to that error, the rest uniformly over all pixels so that every tile's error stays current.
Rays go where the model is still wrong (edges, texture) instead of on the pixels it already
matches (a plain background). The colour loss is not reweighted by the draw probability: the
hard pixels count more on purpose.
"""

from __future__ import annotations

import math

import torch

from neuralsurf.data.scene import Scene
from neuralsurf.render.jitter import keyed_uniform
from neuralsurf.settings.config import TrainConfig


def uniform_pixels(
    n: int, n_images: int, width: int, height: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` pixels drawn uniformly from all images: image index, column and row, (n,) long."""
    idx = torch.randint(0, n_images, (n,), generator=generator)
    cols = torch.randint(0, width, (n,), generator=generator)
    rows = torch.randint(0, height, (n,), generator=generator)
    return idx, cols, rows


def ray_points(pixels: torch.Tensor, keys: torch.Tensor, jitter: bool) -> torch.Tensor:
    """Where in each drawn pixel (r, 2) (col, row) its ray goes: the centre (the integer
    pixels as they are), or with ``jitter`` a point drawn uniformly over the pixel's area,
    a function of the ray's jitter key alone (the same however many processes share a step)."""
    if not jitter:
        return pixels
    return pixels.double() + keyed_uniform(keys, 2, stream=4).double().to(pixels.device)


class PixelSampler:
    """Each step's pixels, uniformly or from an :class:`ErrorMap`.

    Every process draws the whole step from the same generator and keeps its slice, so the
    rays of a step (and their jitter) do not depend on the number of processes.
    """

    def __init__(
        self,
        n_rays: int,
        n_images: int,
        width: int,
        height: int,
        error_map: ErrorMap | None = None,
        rank: int = 0,
        world: int = 1,
    ):
        self.n, self.size, self.error_map = n_rays, (n_images, width, height), error_map
        self.share = slice(rank * n_rays // world, (rank + 1) * n_rays // world)

    @classmethod
    def of(cls, cfg: TrainConfig, scene: Scene, rank: int = 0, world: int = 1) -> PixelSampler:
        """The sampler ``cfg.pixel_sampling`` asks for, over ``scene``'s training images."""
        n, w, h = len(scene), scene.width, scene.height
        error_map = None
        if cfg.pixel_sampling == "error":
            error_map = ErrorMap(n, w, h, cfg.error_tile, cfg.error_uniform_share, cfg.error_fade)
        return cls(cfg.rays_per_step, n, w, h, error_map, rank, world)

    def draw(self, step: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        """This process's rays of step ``step``: image index (r,), pixels (r, 2) (col, row),
        jitter keys (r,); and the whole step's (image index, column, row) for :meth:`update`."""
        if self.error_map is not None:
            idx, cols, rows = self.error_map.draw(self.n, generator)
        else:
            idx, cols, rows = uniform_pixels(self.n, *self.size, generator)
        keys = step * self.n + torch.arange(self.n, dtype=torch.int64)
        s = self.share
        return idx[s], torch.stack([cols, rows], -1)[s], keys[s], (idx, cols, rows)

    def error_weight(self) -> float:
        """The error map's fade factor now (0 without one), for the log."""
        return 0.0 if self.error_map is None else self.error_map.weight()

    def update(self, drawn: tuple[torch.Tensor, ...], error: torch.Tensor) -> None:
        """The colour error (R,) of the rays of every process of the step ``drawn``."""
        if self.error_map is not None:
            self.error_map.update(*drawn, error)


class ErrorMap:
    """``fade``: epochs (rays drawn / pixels) between which the error-driven share falls
    linearly to none; None never."""

    def __init__(
        self,
        n_images: int,
        width: int,
        height: int,
        tile: int,
        uniform_share: float,
        fade: tuple[float, float] | None = None,
    ):
        self.n, self.width, self.height, self.tile = n_images, width, height, tile
        self.uniform_share, self.fade = uniform_share, fade
        self.drawn = 0  # rays drawn so far
        self.tiles_x, self.tiles_y = math.ceil(width / tile), math.ceil(height / tile)
        # Unvisited tiles start at 0; the first update sets every tile to that batch's mean
        # error, so the error-driven draws explore until the uniform ones have seen a tile.
        self.errors = torch.zeros(n_images * self.tiles_y * self.tiles_x)
        self.started = False

    def weight(self) -> float:
        """The error-driven share's factor now: 1, falling to 0 over the ``fade`` epochs."""
        if self.fade is None:
            return 1.0
        epochs = self.drawn / (self.n * self.width * self.height)
        start, end = self.fade
        if epochs < start:
            return 1.0
        return 0.0 if epochs >= end else (end - epochs) / (end - start)

    def draw(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        """``n`` pixels: image index, column and row, each (n,) long."""
        share = (1.0 - self.uniform_share) * self.weight()
        n_err = 0 if not self.started else int(round(n * share))
        self.drawn += n
        idx, cols, rows = uniform_pixels(n - n_err, self.n, self.width, self.height, generator)
        if n_err == 0:
            return idx, cols, rows
        cell = torch.multinomial(self.errors + 1e-8, n_err, replacement=True, generator=generator)
        per_image = self.tiles_y * self.tiles_x
        e_idx, rest = cell // per_image, cell % per_image
        x0, y0 = (rest % self.tiles_x) * self.tile, (rest // self.tiles_x) * self.tile
        # Tiles at the right and bottom edges may be narrower than ``tile``.
        w = (self.width - x0).clamp(max=self.tile)
        h = (self.height - y0).clamp(max=self.tile)
        u = torch.rand(2, n_err, generator=generator)
        e_cols = x0 + (u[0] * w).long().clamp(max=w - 1)
        e_rows = y0 + (u[1] * h).long().clamp(max=h - 1)
        return torch.cat([idx, e_idx]), torch.cat([cols, e_cols]), torch.cat([rows, e_rows])

    def update(
        self, idx: torch.Tensor, cols: torch.Tensor, rows: torch.Tensor, error: torch.Tensor
    ) -> None:
        """Record each ray's colour error (R,) in its tile (the mean, where several rays of
        the step fell in one); rays whose error is not finite are left out. No value is
        converted to a Python number: nothing here waits for a device."""
        error = error.detach().float().cpu()
        finite = torch.isfinite(error)
        idx, cols, rows, error = idx[finite], cols[finite], rows[finite], error[finite]
        if error.numel() == 0:
            return
        if not self.started:
            self.errors.fill_(error.mean())
            self.started = True
        cell = (idx * self.tiles_y + rows // self.tile) * self.tiles_x + cols // self.tile
        self.errors.scatter_reduce_(0, cell, error, reduce="mean", include_self=False)

    def state(self) -> dict:
        return {"errors": self.errors.clone(), "started": self.started, "drawn": self.drawn}

    def restore(self, state: dict) -> None:
        self.errors = state["errors"].clone()
        self.started = bool(state["started"])
        self.drawn = int(state.get("drawn", 0))  # checkpoints before the fade have no count
