"""The fused Triton hash-encoding kernels (GPU), defined on first use.

Forward: one program per block of points loops over the levels and gathers the 8 corners of
each point's cell (``F`` features per corner, any ``F``: the feature axis is padded to a power
of two). Backward: the same walk, adding ``mask * w_c * grad_out`` into the table gradient with
atomic adds and, when the points require it, accumulating the gradient with respect to the
points in registers (no atomics: a program owns its points). Both reproduce
:func:`neuralsurf.encoding.hashgrid.hash_encode`: the same uint32 hash, the same dense/hashed
levels, the same cell clamping (taps outside the cube extrapolate the boundary cell) and the
same level-mask semantics (masked levels are skipped, so their features and gradients are
exactly zero).

The kernels are differentiable once. Analytical SDF gradients (``schedule.gradient =
analytical``) need double backward through the encoding, which only the reference gives;
``backend = "auto"`` therefore takes the reference whenever the points require a gradient.

Triton compiles for GPUs only. ``TRITON_INTERPRET=1`` set before the kernels are first defined
runs them in Triton's interpreter on CPU tensors instead (slow, for the parity tests). When
Triton is missing, or the kernels cannot run on a device, :func:`load_kernels` warns once per
device type and the caller uses the reference.
"""

from __future__ import annotations

import warnings
from types import ModuleType

import torch

ELEMENTS = 4096
"""Elements of a program's (BLOCK, 8, F_PAD) corner tensors on a GPU (64 points at F = 8)."""
INTERPRETER_ELEMENTS = 32768
"""The same under the interpreter, whose cost is per tensor operation, not per element."""

_kernels: ModuleType | None = None
_interpreted = False
_usable: dict[str, bool] = {}


def _launch(kernel, x, table, resolutions, dense, offsets, mask, *tensors, **flags) -> None:
    """Run ``kernel`` over x (P, 3) with the per-level settings; ``tensors`` follow them."""
    n_levels, n_feat = resolutions.shape[0], table.shape[1]
    dev = x.device
    f_pad = 1 << max(n_feat - 1, 0).bit_length()
    block = (INTERPRETER_ELEMENTS if _interpreted else ELEMENTS) // (8 * f_pad)
    kernel[(max(1, -(-x.shape[0] // block)),)](
        x, table,
        resolutions.to(dev, torch.int32).contiguous(),
        dense.to(dev, torch.int32).contiguous(),
        offsets.to(dev, torch.int64).contiguous(),
        mask.to(dev, torch.float32).contiguous(),
        *tensors, x.shape[0], n_levels,
        F=n_feat, F_PAD=f_pad, BLOCK=block,
        **flags,
    )  # fmt: skip


def _forward(x, table, resolutions, dense, offsets, mask) -> torch.Tensor:
    out = torch.empty(x.shape[0], resolutions.shape[0] * table.shape[1], device=x.device)
    _launch(_kernels.forward_kernel, x, table, resolutions, dense, offsets, mask, out)
    return out


def _backward(
    grad_out, x, table, resolutions, dense, offsets, mask, table_grad: bool, x_grad: bool
):
    grad_table = torch.zeros_like(table) if table_grad else table
    grad_x = torch.empty_like(x) if x_grad else x
    _launch(
        _kernels.backward_kernel, x, table, resolutions, dense, offsets, mask, grad_out, grad_table,
        grad_x, TABLE_GRAD=table_grad, X_GRAD=x_grad,
    )  # fmt: skip
    return (grad_table if table_grad else None), (grad_x if x_grad else None)


def load_kernels(device: torch.device | str) -> ModuleType | None:
    """The kernels when they run on ``device``'s type, else None (after one warning)."""
    global _kernels, _interpreted
    kind = torch.device(device).type
    if kind not in _usable:
        try:
            from triton.runtime.interpreter import InterpretedFunction

            from neuralsurf.encoding import triton_kernels

            _kernels = triton_kernels
            _interpreted = isinstance(triton_kernels.forward_kernel, InterpretedFunction)
            # Compile (or interpret) once on a tiny input, so a failure shows here and not
            # in the middle of a training step.
            x = torch.full((1, 3), 0.5, device=kind)
            table = torch.zeros(27, 2, device=kind)
            res, offsets = torch.tensor([2]), torch.tensor([0, 27])
            dense, mask = torch.tensor([True]), torch.ones(1)
            out = _forward(x, table, res, dense, offsets, mask)
            _backward(out, x, table, res, dense, offsets, mask, True, True)
            _usable[kind] = True
        except Exception as exc:  # noqa: BLE001 - any failure means: use the reference
            _usable[kind] = False
            reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
            slow = kind == "cpu" and not _interpreted
            hint = " (TRITON_INTERPRET=1 runs it on CPU, slowly)" if slow else ""
            warnings.warn(
                f"neuralsurf: the Triton hash-grid kernel cannot run on {kind}{hint}: {reason}; "
                "using the pure-PyTorch reference (slower)",
                RuntimeWarning,
                stacklevel=2,
            )
    return _kernels if _usable[kind] else None


class _HashEncodeTriton(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, resolutions, dense, offsets, mask):
        # The inputs themselves are saved: under create_graph their graph reaches the backward
        # function below, whose own backward then explains that it does not exist.
        ctx.save_for_backward(x, table, resolutions, dense, offsets, mask)
        xf = x.detach().float().contiguous()
        return _forward(xf, table.detach().contiguous(), resolutions, dense, offsets, mask)

    @staticmethod
    def backward(ctx, grad_out):
        x, table, resolutions, dense, offsets, mask = ctx.saved_tensors
        x_grad, table_grad = ctx.needs_input_grad[:2]
        grad_x, grad_table = _HashEncodeTritonGrad.apply(
            grad_out, x, table, resolutions, dense, offsets, mask, x_grad, table_grad
        )
        return grad_x, grad_table, None, None, None, None


class _HashEncodeTritonGrad(torch.autograd.Function):
    """The backward pass as a function of its own, so differentiating it says why it cannot."""

    @staticmethod
    def forward(ctx, grad_out, x, table, resolutions, dense, offsets, mask, x_grad, table_grad):
        xf = x.detach().float().contiguous()
        grad_out = grad_out.detach().float().contiguous()
        table = table.detach().contiguous()
        grad_table, grad_x = _backward(
            grad_out, xf, table, resolutions, dense, offsets, mask, table_grad, x_grad
        )
        return (None if grad_x is None else grad_x.to(x.dtype)), grad_table

    @staticmethod
    def backward(ctx, *grads):
        raise RuntimeError(
            "neuralsurf: the triton hash-grid backend is differentiable once; double backward "
            "(analytical SDF gradients) needs model.sdf.grid.backend=torch or auto"
        )


def hash_encode_triton(x, table, resolutions, dense, offsets, level_mask=None) -> torch.Tensor:
    """Same contract as :func:`neuralsurf.encoding.hashgrid.hash_encode`, on the Triton kernels.

    x: (P, 3); table: (N, F) float32, the levels end to end; resolutions: (L,); dense: (L,)
    bool; offsets: (L+1,) long; level_mask: (L,) or None. Returns (P, L * F) float32.
    Gradients flow to the table and, once, to x. The kernels must be usable on x's device (see
    :func:`load_kernels`).
    """
    if load_kernels(x.device) is None:
        raise RuntimeError(f"neuralsurf: the Triton hash-grid kernel cannot run on {x.device}")
    if table.dtype != torch.float32:
        raise ValueError(f"the triton hash-grid backend needs a float32 table, got {table.dtype}")
    if level_mask is None:
        level_mask = torch.ones(resolutions.shape[0], device=x.device)
    return _HashEncodeTriton.apply(x, table, resolutions, dense, offsets, level_mask.detach())
