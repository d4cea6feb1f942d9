"""Triton kernels of the hash encoding; imported by :mod:`neuralsurf.encoding.triton` on first use.

Triton resolves the helpers a kernel calls through the module's globals, so the kernels live
at module level here, and importing this module needs Triton. Whether they are compiled or
interpreted is decided when this module is imported (``TRITON_INTERPRET``).

A program handles BLOCK points and loops over the levels; within a level the 8 corners and
the F features are tensor axes, (BLOCK, 8, F_PAD), rather than loops, which keeps the
interpreter (one Python call per tensor operation) fast enough for the tests.
"""

import triton
import triton.language as tl


@triton.jit
def level_corners(x, y, z, res, dense, n_rows):
    """Rows (BLOCK, 8) int32 of the 8 corners of each point's cell in one level's table (of
    ``n_rows`` rows, a power of two where the level is hashed), and
    the trilinear factors along x, y, z (BLOCK, 8); corner c is offset by bit 0 along x, bit 1
    along y, bit 2 along z. Same arithmetic as the pure-PyTorch reference."""
    c = tl.arange(0, 8)
    cx = (c & 1)[None, :]
    cy = ((c >> 1) & 1)[None, :]
    cz = ((c >> 2) & 1)[None, :]
    r = res.to(tl.float32)
    # Cells clamped to the grid: taps just outside the cube extrapolate the boundary cell.
    px, py, pz = x * r, y * r, z * r
    bx = tl.minimum(tl.maximum(tl.floor(px).to(tl.int32), 0), res - 1)
    by = tl.minimum(tl.maximum(tl.floor(py).to(tl.int32), 0), res - 1)
    bz = tl.minimum(tl.maximum(tl.floor(pz).to(tl.int32), 0), res - 1)
    fx = (px - bx.to(tl.float32))[:, None]
    fy = (py - by.to(tl.float32))[:, None]
    fz = (pz - bz.to(tl.float32))[:, None]
    # uint32 arithmetic, as in Instant-NGP (2654435761 does not fit an int32). A dense level's
    # (res+1)^3 fits the table, so its index never wraps.
    i = (bx[:, None] + cx).to(tl.uint32)
    j = (by[:, None] + cy).to(tl.uint32)
    k = (bz[:, None] + cz).to(tl.uint32)
    stride = (res + 1).to(tl.uint32)
    hashed = i ^ (j * 2654435761) ^ (k * 805459861)
    lin = tl.where(dense, i + stride * (j + stride * k), hashed & (n_rows - 1).to(tl.uint32))
    idx = lin.to(tl.int32)
    wx = tl.where(cx != 0, fx, 1.0 - fx)
    wy = tl.where(cy != 0, fy, 1.0 - fy)
    wz = tl.where(cz != 0, fz, 1.0 - fz)
    return idx, wx, wy, wz


@triton.jit
def forward_kernel(
    x_ptr,  # (P, 3) float32
    table_ptr,  # (N, F) float32, the levels end to end
    res_ptr,  # (L,) int32
    dense_ptr,  # (L,) int32
    offsets_ptr,  # (L+1,) int64: level l's rows are offsets[l]..offsets[l+1]
    mask_ptr,  # (L,) float32
    out_ptr,  # (P, L * F) float32
    n_points,
    n_levels,
    F: tl.constexpr,
    F_PAD: tl.constexpr,
    BLOCK: tl.constexpr,
):
    p = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    valid = p < n_points
    x = tl.load(x_ptr + 3 * p, mask=valid, other=0.0)
    y = tl.load(x_ptr + 3 * p + 1, mask=valid, other=0.0)
    z = tl.load(x_ptr + 3 * p + 2, mask=valid, other=0.0)
    f = tl.arange(0, F_PAD)[None, :]
    fmask = valid[:, None] & (f < F)  # (BLOCK, F_PAD)
    out_row = out_ptr + p.to(tl.int64)[:, None] * (n_levels * F) + f
    for lvl in range(n_levels):
        m = tl.load(mask_ptr + lvl)
        if m != 0.0:
            start = tl.load(offsets_ptr + lvl)  # int64: no overflow of the row times F
            level_table = table_ptr + start * F
            res = tl.load(res_ptr + lvl)
            dense = tl.load(dense_ptr + lvl) != 0
            n_rows = tl.load(offsets_ptr + lvl + 1) - start
            idx, wx, wy, wz = level_corners(x, y, z, res, dense, n_rows)
            corners = level_table + idx[:, :, None] * F + f[:, None, :]
            rows = tl.load(corners, mask=fmask[:, None, :], other=0.0)
            acc = tl.sum(rows * (wx * wy * wz)[:, :, None], axis=1)  # (BLOCK, F_PAD)
            tl.store(out_row + lvl * F, acc * m, mask=fmask)
        else:
            tl.store(out_row + lvl * F, tl.zeros([BLOCK, F_PAD], dtype=tl.float32), mask=fmask)


@triton.jit
def backward_kernel(
    x_ptr,  # (P, 3) float32
    table_ptr,  # (N, F) float32, the levels end to end; read for the gradient to the points
    res_ptr,  # (L,) int32
    dense_ptr,  # (L,) int32
    offsets_ptr,  # (L+1,) int64: level l's rows are offsets[l]..offsets[l+1]
    mask_ptr,  # (L,) float32
    grad_out_ptr,  # (P, L * F) float32
    grad_table_ptr,  # (N, F) float32, zero-initialised
    grad_x_ptr,  # (P, 3) float32
    n_points,
    n_levels,
    F: tl.constexpr,
    F_PAD: tl.constexpr,
    BLOCK: tl.constexpr,
    TABLE_GRAD: tl.constexpr,
    X_GRAD: tl.constexpr,
):
    p = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    valid = p < n_points
    x = tl.load(x_ptr + 3 * p, mask=valid, other=0.0)
    y = tl.load(x_ptr + 3 * p + 1, mask=valid, other=0.0)
    z = tl.load(x_ptr + 3 * p + 2, mask=valid, other=0.0)
    f = tl.arange(0, F_PAD)[None, :]
    fmask = valid[:, None] & (f < F)  # (BLOCK, F_PAD)
    grad_row = grad_out_ptr + p.to(tl.int64)[:, None] * (n_levels * F) + f
    gx = tl.zeros([BLOCK], dtype=tl.float32)
    gy = tl.zeros([BLOCK], dtype=tl.float32)
    gz = tl.zeros([BLOCK], dtype=tl.float32)
    for lvl in range(n_levels):
        m = tl.load(mask_ptr + lvl)
        if m != 0.0:
            start = tl.load(offsets_ptr + lvl)  # int64: no overflow of the row times F
            level_table = table_ptr + start * F
            level_grad = grad_table_ptr + start * F
            res = tl.load(res_ptr + lvl)
            dense = tl.load(dense_ptr + lvl) != 0
            n_rows = tl.load(offsets_ptr + lvl + 1) - start
            idx, wx, wy, wz = level_corners(x, y, z, res, dense, n_rows)
            g = tl.load(grad_row + lvl * F, mask=fmask, other=0.0)[:, None, :] * m
            rows = idx[:, :, None] * F + f[:, None, :]  # (BLOCK, 8, F_PAD)
            if TABLE_GRAD:
                w = (wx * wy * wz)[:, :, None]
                # Relaxed: only the sum matters, not the order the adds land in.
                tl.atomic_add(level_grad + rows, g * w, mask=fmask[:, None, :], sem="relaxed")
            if X_GRAD:
                # d w_c / d frac_x = (+1 or -1) wy wz (sign: corner on the +x side), and
                # d frac / d x = res; likewise along y and z.
                corner = tl.load(level_table + rows, mask=fmask[:, None, :], other=0.0)
                s = tl.sum(corner * g, axis=2) * res.to(tl.float32)  # (BLOCK, 8)
                c = tl.arange(0, 8)[None, :]
                sx = tl.where((c & 1) != 0, s, -s)
                sy = tl.where(((c >> 1) & 1) != 0, s, -s)
                sz = tl.where(((c >> 2) & 1) != 0, s, -s)
                gx += tl.sum(sx * wy * wz, axis=1)
                gy += tl.sum(sy * wx * wz, axis=1)
                gz += tl.sum(sz * wx * wy, axis=1)
    if X_GRAD:
        tl.store(grad_x_ptr + 3 * p, gx, mask=valid)
        tl.store(grad_x_ptr + 3 * p + 1, gy, mask=valid)
        tl.store(grad_x_ptr + 3 * p + 2, gz, mask=valid)
