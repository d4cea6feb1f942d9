"""The fused C++/OpenMP hash-encoding kernel, built on first use and cached.

The extension is compiled with ``torch.utils.cpp_extension.load`` into PyTorch's extension
cache (``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``), so only the first
run pays the ~1 minute build. When no compiler is available the caller falls back to the
pure-PyTorch reference after one warning.

The kernel gives gradients with respect to the table only, which is all numerical SDF
gradients need; points that require a gradient (analytical mode) use the reference.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch

_module = None
_failed: str | None = None
SOURCE = Path(__file__).parent / "csrc" / "hashgrid_cpu.cpp"


def load_extension():
    """The compiled module, or None (after one warning) when it cannot be built."""
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    try:
        from torch.utils.cpp_extension import load

        flags = ["-O3", "-fopenmp"]
        _module = load(
            name="neuralsurf_hashgrid_cpu",
            sources=[str(SOURCE)],
            extra_cflags=flags,
            extra_ldflags=["-fopenmp"],
            verbose=os.environ.get("NEURALSURF_BUILD_VERBOSE") == "1",
        )
    except Exception as exc:  # noqa: BLE001 - any build failure means: use the reference
        _failed = str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
        warnings.warn(
            f"neuralsurf: the fused CPU hash-grid kernel could not be built ({_failed}); "
            "using the pure-PyTorch reference (slower)",
            RuntimeWarning,
            stacklevel=2,
        )
    return _module


class _HashEncodeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, resolutions, dense, mask):
        ext = load_extension()
        ctx.save_for_backward(x, resolutions, dense, mask)
        ctx.table_shape = table.shape
        return ext.forward(x, table, resolutions, dense, mask)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, resolutions, dense, mask = ctx.saved_tensors
        ext = load_extension()
        ref = torch.empty(ctx.table_shape, device="meta")
        grad_table = ext.backward(grad_out, x, ref, resolutions, dense, mask)
        return None, grad_table, None, None, None


def hash_encode_cpu(x, table, resolutions, dense, level_mask=None) -> torch.Tensor:
    """Same contract as :func:`neuralsurf.encoding.hashgrid.hash_encode`; no gradient to x."""
    if level_mask is None:
        level_mask = torch.ones(table.shape[0])
    return _HashEncodeCPU.apply(
        x.detach().float().contiguous(),
        table,
        resolutions,
        dense,
        level_mask.detach().float().cpu(),
    )
