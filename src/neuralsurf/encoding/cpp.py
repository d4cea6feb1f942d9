"""The fused C++/OpenMP hash-encoding kernel (``neuralsurf/csrc/hashgrid_cpu.cpp``, built on
first use by :func:`neuralsurf.native.load_extension`); without a compiler the caller falls
back to the pure-PyTorch reference after one warning.

The kernel gives gradients with respect to the table only, which is all numerical SDF
gradients need; points that require a gradient (analytical mode) use the reference.
"""

from __future__ import annotations

import torch

from neuralsurf.native import load_extension


class _HashEncodeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, resolutions, dense, offsets, mask):
        ext = load_extension()
        ctx.save_for_backward(x, resolutions, dense, offsets, mask)
        ctx.table_shape = table.shape
        return ext.forward(x, table, resolutions, dense, offsets, mask)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, resolutions, dense, offsets, mask = ctx.saved_tensors
        ext = load_extension()
        ref = torch.empty(ctx.table_shape, device="meta")
        grad_table = ext.backward(grad_out, x, ref, resolutions, dense, offsets, mask)
        return None, grad_table, None, None, None, None


def hash_encode_cpu(x, table, resolutions, dense, offsets, level_mask=None) -> torch.Tensor:
    """Same contract as :func:`neuralsurf.encoding.hashgrid.hash_encode`; no gradient to x."""
    if level_mask is None:
        level_mask = torch.ones(resolutions.shape[0])
    return _HashEncodeCPU.apply(
        x.detach().float().contiguous(),
        table,
        resolutions,
        dense,
        offsets,
        level_mask.detach().float().cpu(),
    )
