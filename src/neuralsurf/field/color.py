"""The colour network: (x, normal, view direction in SH, SDF feature, appearance) -> rgb.

Optionally the network reads a hash grid of its own at x (``ColorConfig.encoding``), so the
surface's texture need not be held by the SDF's features, which also shape the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import torch
from torch import nn

from neuralsurf.bounds import setting
from neuralsurf.encoding.hashgrid import (
    HashGrid,
    HashGridConfig,
    growth_factor,
    level_resolutions,
)


def _color_grid() -> HashGridConfig:
    return HashGridConfig(levels=12, features=2, log2_table=19, min_res=16, max_res=1024)


@dataclass
class ColorConfig:
    """Settings of the colour network."""

    hidden: int = setting(256, 1, 4096)
    """Width of the hidden layers."""
    layers: int = setting(4, 1, 32)
    """Number of hidden layers (official: 4)."""
    sh_degree: int = setting(3, 0, 3)
    """View directions are encoded with real spherical harmonics of bands 0..sh_degree."""
    encoding: Literal["none", "hashgrid"] = "none"
    """``hashgrid``: the network also reads a hash grid of its own at the sample's position (all its
    levels from the first step), for texture finer than the SDF's features hold; ``none``: the SDF's
    feature alone, as the official code. ``neuralangelo-fast`` reads 6 fine levels (128-1024),
    capped by ``grid_cap``; on 2026-12-25: 15 minutes of DTU scan 24, object 26.19 and 26.06 dB
    against 25.20 and SSIM 0.86 against 0.817 without; uncapped, the demo's torus closed its hole
    (Chamfer 0.0215 against 0.0033). Earlier, 15 minutes of DTU scan 24 at 400 px on a 2-core CPU,
    each run beside one of the default the same day (one on the first day, two on the second, the
    2^17 table in one of them): inside DTU's masks 25.18 against 24.17 dB, 25.56 and 25.33 against
    24.57; SSIM +0.03 to +0.05; training views +1.1 to +1.4 dB; but the whole held-out image 24.05
    against 23.92, 24.19 and 24.34 against 24.46: the scenery loses what the object gains (in view 8
    the grey of the base plate bleeds onto the white table), with 8-12 % fewer steps. 10 minutes of
    Spot at 200 px: Chamfer 0.00134 against 0.00128; 15 minutes of the fox at 270 px: held-out PSNR
    27.71 against 27.18 dB (3 views). Its fine levels alone (6 levels, 128-1024), two DTU runs:
    object 25.55 and 25.50 against 25.23, SSIM 0.835 and 0.840 against 0.814, whole image 25.10 and
    23.87 against 24.58, in 5918 and 6429 steps against 8929."""
    grid: HashGridConfig = field(default_factory=_color_grid)
    """Settings of that hash grid over the unit sphere's cube (when ``encoding`` is
    ``hashgrid``)."""
    grid_cap: float = setting(2.0, 0, 1e6)
    """With ``hashgrid``: the grid keeps only its levels no finer than this many times the
    training pixels at the front of the unit sphere (:meth:`neuralsurf.data.scene.Scene.
    pixel_footprint`), and no grid where none is that coarse; chosen when the run starts and kept
    in its ``config.json`` (the reason in ``log.jsonl`` and the report). Levels finer than the
    pixels fill what they see through: the demo's torus (64 px, footprint 91) closes its hole
    with all of 128-1024 (Chamfer 0.0215) and not with the 128 level alone (0.00331). 0: every
    level, whatever the pixels."""
    appearance_dim: int = setting(0, 0, 1024)
    """Size of the per-image appearance embedding (official: 8 where lighting varies; 0 = off)."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Matmuls of the MLP: ``bf16`` runs them under autocast (fp32 accumulate, fp32 output), a
    speed option for GPUs. ``bench/precision.py`` on a trained Spot run: bf16 colours are
    67.7 dB PSNR from fp32 (8-bit images quantise at 59 dB). The SDF network has no such
    setting: bf16 there turns the numerical normals by 2.1 degrees (median; 4.8 at p95) and the
    curvature Laplacian by 13x its median magnitude."""


def cap_grid(cfg: ColorConfig, footprint: float) -> tuple[ColorConfig, str | None]:
    """``cfg`` without its grid's levels finer than ``grid_cap`` times ``footprint`` (the
    others at the same growth from ``min_res``, so within a rounding where they were), and what
    was dropped and why, in words (None: nothing)."""
    if cfg.encoding != "hashgrid" or cfg.grid_cap <= 0:
        return cfg, None
    limit = cfg.grid_cap * footprint
    res = level_resolutions(cfg.grid)
    kept = [r for r in res if r <= limit]
    if len(kept) == len(res):
        return cfg, None
    why = (
        f"a training pixel spans a cell of a {footprint:.0f}^3 grid at the front of the bounding "
        f"sphere, so the colour grid's levels stop at {cfg.grid_cap:g} x {footprint:.0f} = "
        f"{limit:.0f} (model.color.grid_cap): "
    )
    if not kept:
        return replace(cfg, encoding="none"), why + (
            f"none of its {res[0]}-{res[-1]} is that coarse, so the colour network reads no grid"
        )
    # The same growth: the finest kept level before its rounding, never past the limit.
    finest = cfg.grid.min_res * growth_factor(cfg.grid) ** (len(kept) - 1)
    grid = replace(cfg.grid, levels=len(kept), max_res=min(round(finest), int(limit)))
    now = level_resolutions(grid)
    return replace(cfg, grid=grid), why + (
        f"{len(now)} of its {len(res)} levels kept, "
        + (f"{now[0]}-{now[-1]}" if len(now) > 1 else f"{now[0]}")
        + f" of {res[0]}-{res[-1]}"
    )


def spherical_harmonics(d: torch.Tensor, degree: int) -> torch.Tensor:
    """Real SH basis of bands 0..degree (<= 3) at unit directions: (P, 3) -> (P, (degree+1)^2)."""
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree >= 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            1.0925484305920792 * x * y,
            -1.0925484305920792 * y * z,
            0.94617469575755997 * zz - 0.31539156525251999,
            -1.0925484305920792 * x * z,
            0.54627421529603959 * (xx - yy),
        ]
    if degree >= 3:
        out += [
            0.59004358992664352 * y * (-3.0 * xx + yy),
            2.8906114426405538 * x * y * z,
            0.45704579946446572 * y * (1.0 - 5.0 * zz),
            0.3731763325901154 * z * (5.0 * zz - 3.0),
            0.45704579946446572 * x * (1.0 - 5.0 * zz),
            1.4453057213202769 * z * (xx - yy),
            0.59004358992664352 * x * (-xx + 3.0 * yy),
        ]
    if degree > 3:
        raise ValueError("spherical harmonics are implemented up to degree 3")
    return torch.stack(out, -1)


class ColorNetwork(nn.Module):
    """``forward(x, normal, view_dir, feature, appearance=None) -> rgb (P, 3)`` in [0, 1]."""

    def __init__(self, cfg: ColorConfig, feature_dim: int, n_images: int):
        super().__init__()
        self.cfg = cfg
        self.grid = HashGrid(cfg.grid) if cfg.encoding == "hashgrid" else None
        grid_dim = 0 if self.grid is None else self.grid.out_dim
        in_dim = 3 + 3 + (cfg.sh_degree + 1) ** 2 + feature_dim + grid_dim + cfg.appearance_dim
        dims = [in_dim] + [cfg.hidden] * cfg.layers + [3]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-2], dims[1:-1], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers, nn.Linear(dims[-2], dims[-1]))
        self.appearance = None
        if cfg.appearance_dim > 0:
            self.appearance = nn.Embedding(n_images, cfg.appearance_dim)
            nn.init.zeros_(self.appearance.weight)

    def forward(
        self,
        x: torch.Tensor,
        normal: torch.Tensor,
        view_dir: torch.Tensor,
        feature: torch.Tensor,
        image_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        parts = [x, normal, spherical_harmonics(view_dir, self.cfg.sh_degree), feature]
        if self.grid is not None:
            parts.append(self.grid(((x.detach() + 1.0) * 0.5).clamp(0.0, 1.0)))
        if self.appearance is not None:
            if image_index is None:  # novel views and mesh colours: the mean appearance
                code = self.appearance.weight.mean(0, keepdim=True).expand(x.shape[0], -1)
            else:
                code = self.appearance(image_index)
            parts.append(code)
        inp = torch.cat(parts, -1)
        if self.cfg.precision == "bf16":
            with torch.autocast(inp.device.type, dtype=torch.bfloat16):
                return torch.sigmoid(self.mlp(inp).float())
        return torch.sigmoid(self.mlp(inp))
