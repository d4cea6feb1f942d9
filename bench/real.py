"""Image fidelity versus training time on real captures: held-out and training-view PSNR/SSIM.

    python bench/real.py --data ../shared/data/dtu_scan24 --downscale 4 --minutes 15 \
        [--points 5,10] [--views N] [--train-views 3] [--set key=value ...] [--iterations N] \
        [--output RUN] [--no-fit] [--json out.json] [--plot curves.png] [--renders DIR]

Runs ``neuralsurf fit DATA --minutes M`` (the schedule laid over the budget; with
``--iterations N`` a fixed-step schedule stopped at the budget instead) with snapshots at
``--points``, then renders every held-out view (or ``--views`` of them, evenly spread) and
``--train-views`` training views at the training resolution from every snapshot and the final
checkpoint, and reports PSNR and SSIM against the photos (and, where the capture has masks, the
PSNR inside them: the object alone, and where the rest of the error is: the scenery the SDF
renders, inside the sphere, or the background network's beyond it). ``--renders DIR`` saves
each view as photo | render | error | opacity. Three of DTU scan 24's seven
held-out views (0, 24, 48: ``--views 3``, what the README's earlier rows used) put a 60-minute
run 1.5 dB above all seven. Training-view PSNR beside held-out PSNR tells
underfitting (both low) from overfitting (training high, held-out low). The snapshots of a
budget run are points of *that* run, whose schedule is not finished at them: compare runs
at their own budgets.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from neuralsurf.checkpoint import CHECKPOINT
from neuralsurf.chunks import Chunks
from neuralsurf.eval.image import psnr, psnr_inside, ssim_or_none
from neuralsurf.native import use_cpu_settings
from neuralsurf.run import open_run

sys.path.insert(0, str(Path(__file__).parent))
import children  # noqa: E402  (beside this file)


def spread(n: int, k: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(k, n))})


# Where a held-out view's error is, on a capture with masks: the object (inside the mask), the
# scenery the SDF renders (outside the mask, rendered opacity >= 0.5: DTU's table inside the
# sphere) and the scenery the background network renders (opacity < 0.5: beyond the sphere).
REGIONS = ("object", "scenery_in_sphere", "beyond_sphere")


def error_split(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, opacity: np.ndarray) -> dict:
    """Per region of :data:`REGIONS`: its PSNR, its share of the pixels and of the squared
    error (None where it holds no pixel). pred, gt (H, W, 3); mask, opacity (H, W)."""
    se = ((pred - gt) ** 2).mean(-1)
    total = max(float(se.sum()), 1e-20)
    mask = mask.astype(bool)
    regions = (mask, ~mask & (opacity >= 0.5), ~mask & (opacity < 0.5))
    out = {}
    for name, sel in zip(REGIONS, regions, strict=True):
        if not sel.any():
            out[name] = None
            continue
        mse = max(float(se[sel].mean()), 1e-20)
        out[name] = {
            "psnr": round(-10.0 * float(np.log10(mse)), 2),
            "pixels": round(float(sel.mean()), 4),
            "error": round(float(se[sel].sum()) / total, 4),
        }
    return out


def save_render(path: Path, pred: np.ndarray, gt: np.ndarray, opacity: np.ndarray) -> None:
    """photo | render | error (RMS over the channels, x4) | opacity, side by side."""
    from PIL import Image

    err = np.clip(np.sqrt(((pred - gt) ** 2).mean(-1)) * 4.0, 0.0, 1.0)
    grey = [np.repeat(a[..., None], 3, -1) for a in (err, np.clip(opacity, 0.0, 1.0))]
    row = np.concatenate([gt, pred, *grey], 1)
    Image.fromarray((np.clip(row, 0.0, 1.0) * 255).astype(np.uint8)).save(path)


def image_scores(
    run_dir: Path, checkpoint: Path, split: str, views: int, renders: Path | None = None
) -> dict:
    r = open_run(run_dir, "cpu", checkpoint)
    scene = r.data.load(split, r.cfg.downscale)
    occ = r.occupancy()
    chunks = Chunks(r.cfg.render_chunk, "rays")
    scores, on_object, splits = [], [], []
    for i in range(len(scene)) if views <= 0 else spread(len(scene), views):
        dist = None if scene.distortion is None else scene.distortion[i]
        with torch.no_grad():
            img = r.render(scene.K[i], scene.c2w[i], scene.width, scene.height, dist, occ, chunks)
        pred, gt, opacity = img.rgb.numpy(), scene.image(i).numpy(), img.opacity.numpy()
        scores.append((psnr(pred, gt), ssim_or_none(pred, gt)))
        mask = scene.mask(i)
        if (inside := psnr_inside(pred, gt, mask)) is not None:  # DTU's object alone
            on_object.append(inside)
            splits.append(error_split(pred, gt, mask.numpy(), opacity))
        if renders is not None:
            renders.mkdir(parents=True, exist_ok=True)
            save_render(renders / f"{checkpoint.stem}_{split}_{i:03d}.png", pred, gt, opacity)
    out = {
        f"{split}_psnr": float(np.mean([s[0] for s in scores])),
        f"{split}_ssim": None
        if any(s[1] is None for s in scores)
        else float(np.mean([s[1] for s in scores])),
        f"{split}_views": len(scores),
        f"{split}_psnr_per_view": [round(float(s[0]), 2) for s in scores],
    }
    if on_object:
        out[f"{split}_object_psnr"] = float(np.mean(on_object))
        out[f"{split}_object_psnr_per_view"] = [round(float(v), 2) for v in on_object]
        out[f"{split}_error_split_per_view"] = splits
    return out


def measure(
    run_dir: Path, checkpoint: Path, views: int, train_views: int, renders: Path | None = None
) -> dict:
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    row = {
        "checkpoint": str(checkpoint),
        "step": int(state["step"]),
        "train_minutes": float(state["elapsed"]) / 60,
    }
    t0 = time.perf_counter()
    row |= image_scores(run_dir, checkpoint, "test", views, renders)
    row |= image_scores(run_dir, checkpoint, "train", train_views, renders)
    row["eval_s"] = time.perf_counter() - t0
    return row


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    t = [r["train_minutes"] for r in rows]
    ax.plot(t, [r["test_psnr"] for r in rows], "o-", label="held-out views")
    ax.plot(t, [r["train_psnr"] for r in rows], "s--", label="training views")
    ax.set_xlabel("training minutes")
    ax.set_ylabel("PSNR (dB)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).parents[1] / "../shared/data/dtu_scan24"))
    p.add_argument("--downscale", type=int, default=4)
    p.add_argument("--preset", default="neuralangelo-fast")
    p.add_argument("--minutes", type=float, default=15.0)
    p.add_argument("--iterations", type=int, help="fixed-step schedule, stopped at --minutes")
    p.add_argument("--points", default="", help="snapshot minutes to measure besides the end")
    p.add_argument("--views", type=int, default=0, help="held-out views rendered (0: all)")
    p.add_argument("--train-views", type=int, default=3, help="training views rendered")
    p.add_argument("--set", action="append", default=[], help="config override for fit")
    p.add_argument("--center", type=float, nargs=3, help="bounding-sphere centre, passed to fit")
    p.add_argument("--radius", type=float, help="bounding-sphere radius, passed to fit")
    p.add_argument("--output", help="run folder (default: a new folder under bench/runs/)")
    p.add_argument("--no-fit", action="store_true", help="measure the existing --output run")
    p.add_argument("--json")
    p.add_argument("--plot", help="PNG of PSNR versus minutes")
    p.add_argument(
        "--renders", help="folder for each rendered view: photo | render | error x4 | opacity"
    )
    args = p.parse_args()
    use_cpu_settings()  # what the neuralsurf command applies

    points = [float(m) for m in args.points.split(",") if m]
    renders = Path(args.renders) if args.renders else None
    run_dir = Path(args.output or f"bench/runs/real-{time.strftime('%Y%m%d-%H%M%S')}")
    cmd = [sys.executable, "-m", "neuralsurf", "fit", args.data, "-o", str(run_dir), "--quiet"]
    cmd += ["--downscale", str(args.downscale), "--preset", args.preset, "--no-mesh"]
    cmd += ["--minutes", f"{args.minutes:g}"]
    if args.iterations:
        cmd += ["--iterations", str(args.iterations)]
    if points:
        cmd += ["--set", "snapshot_minutes=[" + ",".join(f"{m:g}" for m in points) + "]"]
    for s in args.set:
        cmd += ["--set", s]
    if args.center:
        cmd += ["--center", *(f"{c:g}" for c in args.center)]
    if args.radius:
        cmd += ["--radius", f"{args.radius:g}"]
    fit_wall = None
    if not args.no_fit:
        print(" ".join(cmd), flush=True)
        t0 = time.perf_counter()
        children.check(cmd)
        fit_wall = time.perf_counter() - t0

    rows = []
    for m in points:
        snap = run_dir / "snapshots" / f"min{m:g}.pt"
        if snap.exists():
            row = measure(run_dir, snap, args.views, args.train_views, renders)
            rows.append({"minutes": m, **row})
            print(json.dumps(rows[-1]), flush=True)
    final = measure(run_dir, run_dir / CHECKPOINT, args.views, args.train_views, renders)
    rows.append({"minutes": final["train_minutes"], **final})
    print(json.dumps(rows[-1]), flush=True)

    masked = "test_object_psnr" in rows[-1]
    print(
        f"\n{'min':>6} {'step':>6} {'test PSNR':>9} {'SSIM':>6} {'train PSNR':>10} {'SSIM':>6}"
        + (f" {'test, object':>12}" if masked else "")
    )

    def sim(value: float | None) -> str:  # None: images smaller than SSIM's window
        return f"{'n/a':>6}" if value is None else f"{value:6.3f}"

    for r in rows:
        print(
            f"{r['train_minutes']:6.1f} {r['step']:6d} {r['test_psnr']:9.2f} "
            f"{sim(r['test_ssim'])} {r['train_psnr']:10.2f} {sim(r['train_ssim'])}"
            + (f" {r['test_object_psnr']:12.2f}" if masked else "")
        )
    for view, split in enumerate(rows[-1].get("test_error_split_per_view", [])):
        parts = [
            f"{name} {v['psnr']:.2f} dB ({v['pixels']:.0%} of pixels, {v['error']:.0%} of error)"
            for name, v in split.items()
            if v is not None
        ]
        print(f"held-out view {view}: " + "; ".join(parts))
    result = {
        "data": args.data,
        "downscale": args.downscale,
        "preset": args.preset,
        "minutes": args.minutes,
        "iterations": args.iterations,
        "overrides": args.set,
        "fit_wall_s": fit_wall,
        "points": rows,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    if args.plot:
        plot(rows, Path(args.plot), f"{Path(args.data).name} x{args.downscale}, {args.preset}")


if __name__ == "__main__":
    main()
