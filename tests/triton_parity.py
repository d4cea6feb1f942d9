"""Parity of the Triton hash-grid kernels with the pure-PyTorch reference.

    python tests/triton_parity.py --device cpu    # Triton's interpreter (TRITON_INTERPRET=1)
    python tests/triton_parity.py --device cuda   # compiled, on a GPU (bench/gpu_check.sh)

A script rather than a test module because ``TRITON_INTERPRET`` must be set before the kernels
are defined, which a pytest process that already imported Triton cannot guarantee;
tests/test_encoding_triton.py runs the CPU form in a subprocess. Every case compares the
forward pass, the table gradient and the gradient to the points (each backward variant: both,
table only, points only) on dense, hashed and mixed grids, masked levels, odd batch sizes and
F = 1, 2, 3, 4, 8. Prints one line per case and exits non-zero when any case fails.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback

TOL = dict(rtol=1e-5, atol=1e-5)


def grids(features: int):
    """Named (table size, resolutions) of the grid kinds; dense where (res+1)^3 fits."""
    from neuralsurf.encoding.hashgrid import HashGridConfig, level_resolutions

    def cfg(*args):
        c = HashGridConfig(*args)
        return 2**c.log2_table, level_resolutions(c)

    return {
        # levels 4, 8, 14 dense, 26, 51, 96 hashed
        "mixed": cfg(6, features, 12, 4, 96),
        "dense": cfg(3, features, 12, 4, 15),
        # up to max_res 2048: corner indices where the uint32 products wrap several times
        "hashed": cfg(3, features, 8, 8, 2048),
        # a dense level whose (res+1)^3 is the table size exactly, then hashed ones
        "exact": (4096, [4, 15, 20, 50]),
    }


def assert_rows_close(out, ref, rtol: float = 1e-5) -> None:
    """``|out - ref| <= rtol (|ref| + max |ref| of the row)``: a point's gradient sums terms of
    size ``res * |table|``, up to 2048 here (and more for taps outside the cube, whose cell is
    extrapolated), so float32 rounding is relative to the row's scale, not to each entry."""
    import torch

    err = (out - ref).abs()
    bound = rtol * (ref.abs() + ref.abs().amax(1, keepdim=True))
    worst = torch.argmax(err - bound)
    assert torch.all(err <= bound), (
        f"gradient to the points differs at {divmod(worst.item(), ref.shape[1])}: "
        f"{out.flatten()[worst].item()} vs {ref.flatten()[worst].item()} (reference)"
    )


def run_case(device, kind, features, n_points, masked) -> None:
    import torch

    from neuralsurf.encoding.hashgrid import hash_encode, level_offsets, level_rows
    from neuralsurf.encoding.triton import hash_encode_triton

    table_size, res = grids(features)[kind]
    n_levels = len(res)
    gen = torch.Generator().manual_seed(1000 * n_points + 10 * features + masked)
    resolutions = torch.tensor(res, device=device)
    dense = torch.tensor([(r + 1) ** 3 <= table_size for r in res], device=device)
    assert kind != "mixed" or (dense.any() and not dense.all())
    assert kind != "dense" or dense.all()
    assert kind != "hashed" or not dense.any()
    rows = level_rows(res, table_size)
    offsets = level_offsets(rows).to(device)
    table = torch.randn(sum(rows), features, generator=gen).to(device)
    x = (torch.rand(n_points, 3, generator=gen) * 1.04 - 0.02).to(device)  # taps just outside
    inactive = list(range(n_levels // 2, n_levels)) if masked else []
    mask = None
    if masked:
        mask = torch.ones(n_levels, device=device)
        mask[inactive] = 0
        mask[0] = 0.5  # the kernel scales by the mask, as the reference does, not only skips
    grad = torch.randn(n_points, n_levels * features, generator=gen).to(device)

    def run(fn, x_grad: bool, table_grad: bool):
        xs = x.clone().requires_grad_(x_grad)
        ts = table.clone().requires_grad_(table_grad)
        out = fn(xs, ts, resolutions, dense, offsets, mask)
        wrt = {n: t for n, t, need in (("points", xs, x_grad), ("table", ts, table_grad)) if need}
        return out, dict(zip(wrt, torch.autograd.grad(out, list(wrt.values()), grad), strict=True))

    for x_grad, table_grad in ((True, True), (False, True), (True, False)):
        ref, ref_grads = run(hash_encode, x_grad, table_grad)
        out, out_grads = run(hash_encode_triton, x_grad, table_grad)
        assert out.shape == ref.shape and out.dtype == ref.dtype
        torch.testing.assert_close(out, ref, **TOL)
        assert out_grads.keys() == ref_grads.keys()
        if table_grad:
            torch.testing.assert_close(out_grads["table"], ref_grads["table"], **TOL)
        if x_grad:
            assert_rows_close(out_grads["points"], ref_grads["points"])
        if masked:
            assert torch.all(out.reshape(n_points, n_levels, features)[:, inactive] == 0)
            if table_grad:
                first = sum(rows[: inactive[0]])  # the inactive levels' rows, the last ones
                assert torch.all(out_grads["table"][first:] == 0), "masked levels got a gradient"


def cases():
    for features in (2, 8):
        for n_points in (1, 7, 1013):
            for masked in (False, True):
                yield "mixed", features, n_points, masked
    for features in (1, 3, 4):
        yield "mixed", features, 1013, False
    for masked in (False, True):
        yield "dense", 2, 1013, masked
        yield "hashed", 8, 1013, masked
    yield "exact", 2, 1013, True


def check_module(device) -> None:
    """HashGrid's dispatch: ``triton`` runs the kernels; ``auto`` does on CUDA when the points
    need no gradient; double backward says which backend to use instead."""
    import torch

    from neuralsurf.encoding.hashgrid import HashGrid, HashGridConfig, hash_encode

    grid = HashGrid(HashGridConfig(4, 2, 10, 4, 32, backend="triton")).to(device)
    x = torch.rand(33, 3, device=device)
    out = grid(x)
    assert type(out.grad_fn).__name__ == "_HashEncodeTritonBackward", out.grad_fn
    ref = hash_encode(x, grid.table, grid.resolutions, grid.dense, grid.offsets)
    torch.testing.assert_close(out, ref)
    if device == "cuda":
        grid.cfg.backend = "auto"
        assert type(grid(x).grad_fn).__name__ == "_HashEncodeTritonBackward"
        xg = x.clone().requires_grad_(True)
        assert type(grid(xg).grad_fn).__name__ != "_HashEncodeTritonBackward"
        grid.cfg.backend = "triton"
    xg = x.clone().requires_grad_(True)
    sdf = (grid(xg) ** 2).sum()
    (gx,) = torch.autograd.grad(sdf, xg, create_graph=True)
    try:
        gx.sum().backward()
    except RuntimeError as exc:
        assert "differentiable once" in str(exc), exc
    else:
        raise AssertionError("double backward through the triton backend did not raise")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    args = p.parse_args(argv)
    if args.device == "cpu":
        os.environ["TRITON_INTERPRET"] = "1"
    try:
        import triton  # noqa: F401
    except ImportError as exc:
        print(f"triton is not installed ({exc}); pip install -e '.[dev]' brings it on Linux")
        return 1
    import torch

    from neuralsurf.encoding import triton as triton_encoding

    if args.device == "cuda" and not torch.cuda.is_available():
        print("--device cuda: no CUDA device is available")
        return 1
    if triton_encoding.load_kernels(args.device) is None:
        print(f"the Triton kernels do not run on {args.device} (see the warning above)")
        return 1
    if triton_encoding._interpreted != (args.device == "cpu"):
        print(f"expected {'interpreted' if args.device == 'cpu' else 'compiled'} kernels")
        return 1
    checks = [
        (f"{k} F={f} n={n}{' masked' if m else ''}", run_case, (k, f, n, m))
        for k, f, n, m in cases()
    ]
    checks.append(("HashGrid dispatch and double backward", check_module, ()))
    failed = 0
    for name, fn, extra in checks:
        try:
            fn(args.device, *extra)
            print(f"ok      {name}", flush=True)
        except Exception:  # noqa: BLE001 - report every failing case, then fail
            failed += 1
            print(f"FAILED  {name}\n{traceback.format_exc()}", flush=True)
    print(f"{len(checks) - failed} of {len(checks)} checks passed on {args.device}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
