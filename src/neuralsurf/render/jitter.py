"""Per-ray random numbers derived from an integer key per ray (counter-based, SplitMix64).

A ray's jitter depends only on its key, not on which other rays share the batch or which
process renders it. The trainer keys a ray by its position in the global batch of its step,
so training is identical whether one process renders all rays or several share them.
"""

from __future__ import annotations

import torch

_GOLDEN = 0x9E3779B97F4A7C15 - 2**64  # SplitMix64 constants as signed 64-bit integers
_MIX1 = 0xBF58476D1CE4E5B9 - 2**64
_MIX2 = 0x94D049BB133111EB - 2**64


def _shr(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int64 values (torch's >> is arithmetic)."""
    return (x >> bits) & ((1 << (64 - bits)) - 1)


def splitmix64(x: torch.Tensor) -> torch.Tensor:
    """SplitMix64 finaliser of int64 values (wrapping arithmetic)."""
    z = x + _GOLDEN
    z = (z ^ _shr(z, 30)) * _MIX1
    z = (z ^ _shr(z, 27)) * _MIX2
    return z ^ _shr(z, 31)


def keyed_uniform(keys: torch.Tensor, n: int, stream: int) -> torch.Tensor:
    """Uniform numbers in [0, 1) (R, n), float32, a function of (key, column, stream) only.

    keys: (R,) int64; ``stream`` separates independent uses (coarse jitter, background).
    """
    j = torch.arange(n, device=keys.device, dtype=torch.int64)
    x = (keys.to(torch.int64)[:, None] * 8 + stream) * 65536 + j
    # The top 24 bits are exact in float32, so the result is < 1.
    return _shr(splitmix64(x), 40).to(torch.float32) * 2.0**-24


def random_keys(n: int, device: torch.device | str) -> torch.Tensor:
    """Fresh keys from torch's global random generator, for callers without their own."""
    return torch.randint(0, 2**62, (n,), device=device, dtype=torch.int64)
