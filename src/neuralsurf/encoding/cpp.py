"""The fused C++/OpenMP hash-encoding kernel (``neuralsurf/csrc/hashgrid_cpu.cpp``, built on
first use by :func:`neuralsurf.native.load_extension`); without a compiler the caller falls
back to the pure-PyTorch reference after one warning.

The kernel gives gradients with respect to the table only, which is all numerical SDF
gradients need; points that require a gradient (analytical mode) use the reference.
"""

from __future__ import annotations

import torch

from neuralsurf.native import load_extension

# Table-gradient buffers handed back by give_back_grad, one per table shape, for the next
# backward pass to fill instead of allocating (and page-faulting in) a new table.
_spare: dict[tuple[int, ...], torch.Tensor] = {}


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
