"""Multi-resolution hash encoding (Instant-NGP) with coarse-to-fine level masking.

Level l has resolution ``floor(min_res * b**l)`` with ``b = (max_res / min_res)**(1/(L-1))``;
its grid has ``(res+1)^3`` vertices over the unit cube. A level whose grid fits the table size
T is indexed densely (``i + j (res+1) + k (res+1)^2``) and has ``(res+1)^3`` rows, finer levels
are hashed with Instant-NGP's primes ``(1, 2654435761, 805459861)`` XOR-ed and taken modulo T
(a power of two) and have T rows. The levels' rows lie end to end in one (N, F) table, level l
from row ``offsets[l]`` (as instant-ngp's), so no row is padding that the optimiser would step
and the backward pass zero (12 levels of 2^19 from 16 to 512: 38 % of a per-level-padded
table). Features are
trilinearly interpolated from the 8 corners. Inactive levels (coarse-to-fine) are multiplied
by zero, so both their features and their gradients vanish.

The pure-PyTorch path is vectorised over levels and corners (no Python loop on the hot path)
and differentiable twice with respect to the input points (for analytical gradients).
"""

from __future__ import annotations

import itertools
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


def level_rows(resolutions: list[int], table_size: int) -> list[int]:
    """Rows of each level: ``(res+1)^3`` where the grid fits ``table_size`` (dense), else
    ``table_size`` (hashed)."""
    return [min((r + 1) ** 3, table_size) for r in resolutions]


def level_offsets(rows: list[int]) -> torch.Tensor:
    """(L+1,) long: the first row of each level in the packed table, then its row count."""
    return torch.tensor([0, *itertools.accumulate(rows)], dtype=torch.long)


def hash_encode(
    x: torch.Tensor,
    table: torch.Tensor,
    resolutions: torch.Tensor,
    dense: torch.Tensor,
    offsets: torch.Tensor,
    level_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Encode points with a multi-resolution hash grid (pure PyTorch reference).

    x: (P, 3) in [0, 1]; table: (N, F), the levels end to end; resolutions: (L,) long; dense:
    (L,) bool (level indexed densely); offsets: (L+1,) long, level l's rows are
    ``offsets[l]:offsets[l+1]`` (a power of two of them where hashed); level_mask: (L,) float
    of 0/1 or None. Returns (P, L * F).
    """
    n_levels, n_feat = resolutions.shape[0], table.shape[1]
    offsets = offsets.to(x.device)
    rows = (offsets[1:] - offsets[:-1])[None, :, None]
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
    idx = torch.where(dense[None, :, None], dense_idx, hashed & (rows - 1))
    feats = table[idx + offsets[:-1][None, :, None]]  # (P, L, 8, F)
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
        self.rows = level_rows(res, table_size)
        self.register_buffer("offsets", level_offsets(self.rows), persistent=False)
        table = torch.empty(sum(self.rows), cfg.features).uniform_(-cfg.init_scale, cfg.init_scale)
        self.table = nn.Parameter(table)

    def level(self, lvl: int) -> torch.Tensor:
        """The rows of level ``lvl`` (a view of the table)."""
        start = sum(self.rows[:lvl])
        return self.table[start : start + self.rows[lvl]]

    def pack(self, padded: torch.Tensor) -> torch.Tensor:
        """A table (or its optimiser state) of the layout before the levels were packed, one
        (L, T, F) slab with every level padded to T rows, as this grid's (N, F)."""
        return torch.cat([padded[lvl, :n] for lvl, n in enumerate(self.rows)])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "table"
        if key in state_dict and state_dict[key].dim() == 3:  # a checkpoint of before
            state_dict[key] = self.pack(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def out_dim(self) -> int:
        return self.cfg.levels * self.cfg.features

    def forward(self, x: torch.Tensor, level_mask: torch.Tensor | None = None) -> torch.Tensor:
        args = (x, self.table, self.resolutions, self.dense, self.offsets, level_mask)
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


def pack_optimizer_state(model: nn.Module, state: dict) -> dict:
    """An optimiser state dict over ``model.parameters()`` (in that order) with its hash
    tables' moments packed as :meth:`HashGrid.pack` packs the tables of a checkpoint saved
    before the levels were packed; other state unchanged."""
    index = {id(p): i for i, p in enumerate(model.parameters())}
    for grid in model.modules():
        if isinstance(grid, HashGrid) and id(grid.table) in index:
            entry = state.get("state", {}).get(index[id(grid.table)], {})
            for key, value in entry.items():
                if torch.is_tensor(value) and value.dim() == 3:
                    entry[key] = grid.pack(value)
    return state
