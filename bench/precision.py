"""Would bf16 or TF32 MLPs cost quality? Errors of a trained run's field under each precision.

    python bench/precision.py RUN [--points 20000] [--json out.json]

On GPUs the MLPs could run in bf16 (autocast) or with TF32 tensor-core matmuls. Both round the
matmul inputs (bf16: 8 significant bits, TF32: 11) and accumulate in fp32. This measures what
that rounding does to the quantities training and meshing use, at points within 1% of the
radius of a trained run's surface (samples of its ``mesh.ply`` mapped back to the normalised
frame, jittered), against fp32, per network:

- SDF network: the SDF value, the numerical gradient (the run's scheme and final eps: what the
  eikonal loss and the normals see) as an angle and a norm error, and the Laplacian (the
  curvature loss);
- colour network: the RGB, as a PSNR of the rounded colours against fp32.

bf16 is the real thing (``torch.autocast`` on the CPU: oneDNN bf16 matmuls, fp32 accumulate).
TF32 is emulated: fp32 inputs rounded to nearest with 10 stored mantissa bits, then an fp32
matmul. The numbers are properties of the arithmetic, not of the device, so a CPU measures them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from neuralsurf.eval.metrics import sample_surface
from neuralsurf.field.gradients import sdf_derivatives
from neuralsurf.mesh.io import load_mesh
from neuralsurf.native import use_cpu_settings
from neuralsurf.run import open_run


def round_tf32(x: torch.Tensor) -> torch.Tensor:
    """fp32 -> the nearest value with TF32's 10 explicit mantissa bits (ties away from zero)."""
    bits = x.contiguous().view(torch.int32)
    return ((bits + 0x1000) & ~0x1FFF).view(torch.float32)


@contextlib.contextmanager
def precision(modules: list[nn.Module], mode: str):
    """Run the nn.Linear layers inside ``modules`` in ``mode`` (fp32, tf32, bf16)."""
    linears = [m for mod in modules for m in mod.modules() if isinstance(m, nn.Linear)]
    if mode == "tf32":
        for lin in linears:
            lin.forward = lambda x, lin=lin: F.linear(
                round_tf32(x), round_tf32(lin.weight), lin.bias
            )
    try:
        if mode == "bf16":
            # autocast applies to every matmul inside: scope it to the modules' forwards.
            for lin in linears:
                orig = type(lin).forward

                def fwd(x, lin=lin, orig=orig):
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        return orig(lin, x).float()

                lin.forward = fwd
        yield
    finally:
        for lin in linears:
            lin.__dict__.pop("forward", None)


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    cos = F.cosine_similarity(a, b, dim=-1).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def measure(run, pts: torch.Tensor, mode: str, reference: dict | None) -> dict:
    model, state = run.model, run.field_state()

    def field(p):
        return model.sdf(p, state.level_mask)

    dirs = F.normalize(torch.randn(pts.shape, generator=torch.Generator().manual_seed(1)), dim=-1)
    with torch.no_grad():
        with precision([model.sdf], mode):
            der = sdf_derivatives(field, pts, state.gradient_mode, state.eps)
        # The colour network sees fp32 SDF outputs here, so its own rounding is isolated.
        ref_der = der if reference is None else reference["der"]
        normals = F.normalize(ref_der.gradient, dim=-1)
        with precision([model.color], mode):
            rgb = model.color(pts, normals, dirs, ref_der.feature, None)
    out = {"der": der, "rgb": rgb}
    if reference is None:
        return out
    r = reference["der"]
    q = [0.5, 0.95, 0.999]

    def quant(t: torch.Tensor) -> list[float]:
        return [float(v) for v in torch.quantile(t.double(), torch.tensor(q, dtype=torch.float64))]

    mse = float(((rgb - reference["rgb"]) ** 2).mean())
    out["stats"] = {
        "sdf_abs_err": quant((der.sdf - r.sdf).abs()),
        "grad_angle_deg": quant(angle_deg(der.gradient, r.gradient)),
        "grad_norm_err": quant((der.gradient.norm(dim=-1) - r.gradient.norm(dim=-1)).abs()),
        "laplacian_rel_err": quant(
            (der.laplacian - r.laplacian).abs() / r.laplacian.abs().median().clamp_min(1e-12)
        ),
        "rgb_psnr_db": 10 * math.log10(1.0 / mse) if mse > 0 else float("inf"),
    }
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run", type=Path)
    p.add_argument("--points", type=int, default=20000)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    use_cpu_settings()  # what the neuralsurf command applies
    torch.manual_seed(0)
    run = open_run(args.run, device="cpu")
    mesh = load_mesh(args.run / "mesh.ply")
    world = sample_surface(mesh, args.points, seed=0)
    to_norm = np.linalg.inv(run.to_world)
    pts = world @ to_norm[:3, :3].T + to_norm[:3, 3]
    pts += np.random.default_rng(0).uniform(-0.01, 0.01, pts.shape)
    pts = torch.as_tensor(pts, dtype=torch.float32)
    state = run.field_state()
    print(
        f"{args.run}: step {run.step}, {args.points} points near the surface, gradient "
        f"{state.gradient_mode} eps {state.eps:.2e}"
    )
    ref = measure(run, pts, "fp32", None)
    results = {}
    print(
        f"\n{'mode':5s} {'|d sdf| p50/p95/p99.9':>26s} {'grad angle deg':>22s} "
        f"{'|d |grad|| p50/p95':>18s} {'lap rel p50/p95':>16s} {'rgb PSNR':>9s}"
    )
    for mode in ("tf32", "bf16"):
        s = measure(run, pts, mode, ref)["stats"]
        results[mode] = s
        a, g, n, lap = (
            s["sdf_abs_err"],
            s["grad_angle_deg"],
            s["grad_norm_err"],
            s["laplacian_rel_err"],
        )
        print(
            f"{mode:5s} {a[0]:8.1e} {a[1]:8.1e} {a[2]:8.1e} {g[0]:7.3f} {g[1]:7.3f} {g[2]:7.3f} "
            f"{n[0]:8.1e} {n[1]:8.1e} {lap[0]:7.3f} {lap[1]:7.3f} {s['rgb_psnr_db']:8.1f}"
        )
    print(
        "\nerrors against fp32 at the same points; SDF in normalised units (radius 1); Laplacian "
        "error relative to the median |Laplacian|; only the named network's matmuls rounded"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
