"""Multi-resolution hash encoding (Instant-NGP) with coarse-to-fine level masking.

Level l has resolution ``floor(min_res * b**l)`` with ``b = (max_res / min_res)**(1/(L-1))``;
its grid has ``(res+1)^3`` vertices over the unit cube. A level whose grid fits the table is
indexed densely (``i + j (res+1) + k (res+1)^2``), finer levels are hashed with Instant-NGP's
primes ``(1, 2654435761, 805459861)`` XOR-ed and taken modulo the table size. Features are
trilinearly interpolated from the 8 corners. Inactive levels (coarse-to-fine) are multiplied
by zero, so both their features and their gradients vanish.

The pure-PyTorch path is vectorised over levels and corners (no Python loop on the hot path)
and differentiable twice with respect to the input points (for analytical gradients).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from neuralsurf.bounds import setting
from neuralsurf.encoding.cpp import hash_encode_cpu, load_extension
from neuralsurf.encoding.triton import hash_encode_triton, load_kernels

PRIMES = (1, 2654435761, 805459861)
CORNERS = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])


@dataclass
class HashGridConfig:
    """Settings of the hash encoding."""

    levels: int = setting(16, 1, 32)
    """Number of resolution levels L."""
    features: int = setting(8, 1, 16)
    """Features per level F (official Neuralangelo: 8; Instant-NGP default: 2)."""
    log2_table: int = setting(22, 4, 24)
    """log2 of the table size T per level (official: 22; 19 fits a CPU comfortably)."""
    min_res: int = setting(32, 2, 65536)
    """Resolution of the coarsest level."""
    max_res: int = setting(2048, 2, 65536)
    """Resolution of the finest level."""
    init_scale: float = setting(1e-4, 0, 1)
    """Table entries start uniform in [-init_scale, init_scale]."""
    backend: Literal["auto", "torch", "cpp", "triton"] = "auto"
    """Implementation: ``torch`` (vectorised pure-PyTorch reference, twice differentiable),
    ``cpp`` (fused C++/OpenMP kernel, gradients to the table only), ``triton`` (fused GPU
    kernel, gradients to the table and, once, to the points; the reference after one warning
    where it cannot run), ``auto`` (when the points need no gradient: ``triton`` on CUDA,
    ``cpp`` on CPU, where they run; else ``torch``)."""


def level_resolutions(cfg: HashGridConfig) -> list[int]:
    """Grid resolution of every level, coarse to fine."""
    growth = growth_factor(cfg)
    # The epsilon keeps the finest level at max_res despite rounding (511.99999 -> 512).
    return [int(math.floor(cfg.min_res * growth**lvl + 1e-6)) for lvl in range(cfg.levels)]


def growth_factor(cfg: HashGridConfig) -> float:
    """Ratio between the resolutions of consecutive levels."""
    if cfg.levels == 1:
        return 1.0
    return math.exp((math.log(cfg.max_res) - math.log(cfg.min_res)) / (cfg.levels - 1))


def hash_encode(
    x: torch.Tensor,
    table: torch.Tensor,
    resolutions: torch.Tensor,
    dense: torch.Tensor,
    level_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Encode points with a multi-resolution hash grid (pure PyTorch reference).

    x: (P, 3) in [0, 1]; table: (L, T, F); resolutions: (L,) long; dense: (L,) bool (level
    indexed densely); level_mask: (L,) float of 0/1 or None. Returns (P, L * F).
    """
    n_levels, table_size, n_feat = table.shape
    corners = CORNERS.to(x.device)
    pos = x[:, None, :] * resolutions.to(x.dtype)[None, :, None]  # (P, L, 3)
    res_max = (resolutions - 1).clamp_min(0)[None, :, None]
    base = torch.minimum(pos.detach().floor().long().clamp_min(0), res_max)
    # Points just outside the cube (finite-difference taps) extrapolate the boundary cell.
    frac = pos - base.to(pos.dtype)  # keeps the graph to x (for analytical gradients)
    idx3 = base[:, :, None, :] + corners[None, None]  # (P, L, 8, 3)
    stride = (resolutions + 1)[None, :, None]
    dense_idx = idx3[..., 0] + stride * (idx3[..., 1] + stride * idx3[..., 2])
    # uint32 arithmetic as in Instant-NGP, so native kernels can reproduce it bit for bit.
    hashed = (
        (idx3[..., 0] * PRIMES[0]) ^ (idx3[..., 1] * PRIMES[1]) ^ (idx3[..., 2] * PRIMES[2])
    ) & 0xFFFFFFFF
    idx = torch.where(dense[None, :, None], dense_idx, hashed) % table_size
    idx = idx + (torch.arange(n_levels, device=x.device) * table_size)[None, :, None]
    feats = table.reshape(-1, n_feat)[idx]  # (P, L, 8, F)
    w = torch.where(corners[None, None].bool(), frac[:, :, None, :], 1 - frac[:, :, None, :])
    w = w.prod(-1)  # (P, L, 8)
    out = (feats * w[..., None]).sum(2)  # (P, L, F)
    if level_mask is not None:
        out = out * level_mask.to(out.dtype)[None, :, None]
    return out.reshape(x.shape[0], n_levels * n_feat)


class HashGrid(nn.Module):
    """Module holding the table; ``forward(x in [0,1]^3, level_mask) -> (P, L*F)``."""

    def __init__(self, cfg: HashGridConfig):
        super().__init__()
        self.cfg = cfg
        res = level_resolutions(cfg)
        table_size = 2**cfg.log2_table
        self.register_buffer("resolutions", torch.tensor(res, dtype=torch.long), persistent=False)
        self.register_buffer(
            "dense", torch.tensor([(r + 1) ** 3 <= table_size for r in res]), persistent=False
        )
        table = torch.empty(cfg.levels, table_size, cfg.features).uniform_(
            -cfg.init_scale, cfg.init_scale
        )
        self.table = nn.Parameter(table)

    @property
    def out_dim(self) -> int:
        return self.cfg.levels * self.cfg.features

    def forward(self, x: torch.Tensor, level_mask: torch.Tensor | None = None) -> torch.Tensor:
        args = (x, self.table, self.resolutions, self.dense, level_mask)
        match self.cfg.backend:
            case "torch":
                return hash_encode(*args)
            case "cpp":
                if x.requires_grad:
                    raise ValueError("the cpp hash-grid backend gives no gradient to the points")
                return hash_encode_cpu(*args)
            case "triton":
                if load_kernels(x.device) is not None:
                    return hash_encode_triton(*args)
                return hash_encode(*args)
            case "auto":
                if x.device.type == "cuda" and not x.requires_grad and load_kernels(x.device):
                    return hash_encode_triton(*args)
                if x.device.type == "cpu" and not x.requires_grad and load_extension():
                    return hash_encode_cpu(*args)
                return hash_encode(*args)
            case other:
                raise ValueError(f"unknown hash-grid backend '{other}'")
