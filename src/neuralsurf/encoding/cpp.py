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
# Table-gradient buffers handed back by give_back_grad, one per table shape, for the next
# backward pass to fill instead of allocating (and page-faulting in) a new table.
_spare: dict[tuple[int, ...], torch.Tensor] = {}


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
        into = _spare.pop(tuple(ctx.table_shape), None)
        # Autograd keeps the returned tensor as table.grad only while nothing else refers
        # to it (otherwise it copies it): _spare no longer does.
        grad_table = ext.backward(grad_out, x, ref, resolutions, dense, mask, into=into)
        return None, grad_table, None, None, None


def give_back_grad(table: torch.nn.Parameter) -> None:
    """Set ``table.grad`` to None, keeping its memory for the next backward pass to reuse.

    On a CPU a fresh table gradient costs more in page faults than the backward pass itself
    (12 x 2^19 x 2 floats: 11 ms against 1 ms to zero a mapped buffer). The caller hands the
    gradient over: nothing else may hold a reference to it, as it will be overwritten."""
    grad = table.grad
    table.grad = None
    if (
        grad is not None
        and grad.device.type == "cpu"
        and grad.dtype == torch.float32
        and grad.is_contiguous()
        and grad.layout == torch.strided
    ):
        _spare[tuple(grad.shape)] = grad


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
