"""``neuralsurf eval MESH --gt GT``: surface accuracy, completeness, Chamfer and F-score."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from neuralsurf.atomic import atomic_write_json, check_writable
from neuralsurf.chunks import Chunks
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.eval.cull import scene_filter
from neuralsurf.eval.image import lpips_or_none, psnr, psnr_inside, ssim_or_none
from neuralsurf.eval.metrics import GeometryMetrics, evaluate_geometry, surface_area
from neuralsurf.mesh.extract import Mesh
from neuralsurf.mesh.io import load_geometry, load_mesh


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval", help="compare a mesh with a ground-truth mesh or point cloud (Chamfer, F-score)"
    )
    p.add_argument(
        "mesh",
        help="predicted mesh (.ply, .obj, .glb, .off, .stl), or a run folder "
        "(its mesh.ply; with --images, its renders of held-out views)",
    )
    p.add_argument("--gt", help="ground-truth mesh or point cloud (.ply, ...)")
    p.add_argument(
        "--images",
        action="store_true",
        help="render the run's views of --split and report PSNR, SSIM (and LPIPS "
        "when the lpips package is installed), per view and mean",
    )
    p.add_argument(
        "--split",
        default="test",
        choices=["train", "test", "all"],
        help="views for --images (default test)",
    )
    p.add_argument("--max-views", type=int, default=0, help="--images: at most this many views")
    p.add_argument(
        "--tau",
        type=float,
        default=0.01,
        help="F-score distance threshold, in the meshes' units (default 0.01)",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=200_000,
        help="points sampled on each surface (default 200000)",
    )
    p.add_argument(
        "--max-dist",
        type=float,
        default=None,
        help="leave distances above this out of accuracy/completeness (DTU style)",
    )
    p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    p.add_argument(
        "--cull",
        metavar="DATA",
        help="only evaluate surface the cameras of this capture saw (inside its "
        "masks when it has them); meshes must be in its world coordinates",
    )
    p.add_argument("--json", metavar="OUT", help="also write the metrics to this JSON file")
    p.set_defaults(func=run)


def format_table(m: GeometryMetrics) -> str:
    far, pred, gt = "", f"{m.n_pred} samples", f"{m.n_gt} samples"
    if m.max_dist is not None:
        far = f", distances > {m.max_dist:g} left out"
        pred += f", {m.n_pred_excluded} beyond max-dist"
        gt += f", {m.n_gt_excluded} beyond max-dist"
    rows = [
        ("accuracy", f"{m.accuracy:.6g}", f"mean distance pred -> gt ({pred})"),
        ("completeness", f"{m.completeness:.6g}", f"mean distance gt -> pred ({gt})"),
        ("chamfer", f"{m.chamfer:.6g}", f"(accuracy + completeness) / 2{far}"),
        ("precision", f"{100 * m.precision:.2f} %", f"pred samples within tau = {m.tau:g}"),
        ("recall", f"{100 * m.recall:.2f} %", f"gt samples within tau = {m.tau:g}"),
        ("f-score", f"{100 * m.fscore:.2f} %", f"at tau = {m.tau:g}"),
    ]
    return "\n".join(f"{name:<14}{value:>12}   {note}" for name, value, note in rows)


def _image_row(label: str, scores: dict) -> str:
    """A line of ``eval --images``: PSNR, SSIM and (when computed) LPIPS of a view or the mean,
    and the PSNR inside the capture's mask where it has masks."""
    lpips = "" if scores["lpips"] is None else f"   LPIPS {scores['lpips']:.4f}"
    inside = scores.get("psnr_object")
    obj = "" if inside is None else f"   object {inside:6.2f} dB"
    # SSIM's 11-pixel window does not fit an image smaller than that.
    sim = "n/a   " if scores["ssim"] is None else f"{scores['ssim']:.4f}"
    return f"{label:<24} PSNR {scores['psnr']:6.2f} dB   SSIM {sim}{lpips}{obj}"


def run_images(args: argparse.Namespace) -> int:
    """``eval RUN --images``: render held-out views and compare them with the photos."""
    from neuralsurf.report import write_report
    from neuralsurf.run import open_run

    r = open_run(args.mesh)
    check_writable(r.path)
    if args.json:
        check_writable(Path(args.json).parent)
    scene = r.data.load(args.split, r.cfg.downscale)
    n = len(scene) if args.max_views <= 0 else min(args.max_views, len(scene))
    occ = r.occupancy()
    chunks = Chunks(r.cfg.render_chunk, "rays")
    rows = []
    for i in range(n):
        dist = None if scene.distortion is None else scene.distortion[i]
        img = r.render(
            scene.K[i],
            scene.c2w[i],
            scene.width,
            scene.height,
            dist,
            occupancy=occ,
            chunks=chunks,
        )
        pred, gt = img.rgb.numpy(), scene.image(i).numpy()
        row = {
            "view": scene.image_names[i],
            "psnr": psnr(pred, gt),
            "ssim": ssim_or_none(pred, gt),
            "lpips": lpips_or_none(pred, gt),
        }
        # Under the mask loss the scenery is not rendered: the whole image says little there.
        if (inside := psnr_inside(pred, gt, scene.mask(i))) is not None:
            row["psnr_object"] = inside
        rows.append(row)
        print(_image_row(scene.image_names[i], row), flush=True)

    def mean_of(key: str) -> float | None:  # None where a view has none (no LPIPS, no SSIM)
        values = [row[key] for row in rows]
        return None if None in values else float(np.mean(values))

    mean = {"psnr": mean_of("psnr"), "ssim": mean_of("ssim")}
    if all("psnr_object" in row for row in rows):
        mean["psnr_object"] = mean_of("psnr_object")
    mean["lpips"] = mean_of("lpips")
    mean["n_images"] = n
    no_lpips = "   (LPIPS: install the lpips package)" if mean["lpips"] is None else ""
    print(_image_row(f"mean of {n} views", mean) + no_lpips)
    record = {
        "split": args.split,
        "resolution": [scene.width, scene.height],
        **mean,
        "per_view": rows,
    }
    for path in (Path(args.mesh) / f"metrics_images_{args.split}.json", args.json):
        if path:
            atomic_write_json(path, record)
    write_report(Path(args.mesh))
    return 0


def run(args: argparse.Namespace) -> int:
    run_dir = Path(args.mesh) if Path(args.mesh).is_dir() else None
    if args.images:
        if run_dir is None:
            raise NeuralsurfError(f"--images needs a run folder, got {where(args.mesh)}")
        return run_images(args)
    if not args.gt:
        raise NeuralsurfError("eval needs --gt GT (a mesh or point cloud), or --images for a run")
    if run_dir is not None:
        args.mesh = str(run_dir / "mesh.ply")
    if not 0 < args.tau < math.inf:
        raise NeuralsurfError(f"--tau must be a positive distance, got {args.tau}")
    if not 1 <= args.samples <= 10**8:
        raise NeuralsurfError(f"--samples must be between 1 and 10^8, got {args.samples}")
    if args.max_dist is not None and not 0 < args.max_dist < math.inf:
        raise NeuralsurfError(f"--max-dist must be a positive distance, got {args.max_dist}")
    for folder in ([run_dir] if run_dir else []) + ([Path(args.json).parent] if args.json else []):
        check_writable(folder)
    pred = load_mesh(args.mesh)
    gt = load_geometry(args.gt)
    for path, geometry in ((args.mesh, pred), (args.gt, gt)):
        if isinstance(geometry, Mesh) and not surface_area(geometry) > 0:
            raise NeuralsurfError(
                f"mesh {where(path)} has zero surface area (every triangle is degenerate): "
                "there is nothing to measure"
            )
    keep = scene_filter(args.cull) if args.cull else None
    metrics = evaluate_geometry(
        pred,
        gt,
        tau=args.tau,
        samples=args.samples,
        max_dist=args.max_dist,
        seed=args.seed,
        keep=keep,
    )
    print(
        f"mesh {where(args.mesh)} against {where(args.gt)}"
        + (f", culled to the views of {where(args.cull)}" if args.cull else "")
    )
    print(format_table(metrics))
    if args.json:
        record = {
            "mesh": str(Path(args.mesh)),
            "gt": str(Path(args.gt)),
            "gt_kind": "mesh" if isinstance(gt, Mesh) else "points",
            "cull": args.cull,
            "samples": args.samples,
            "seed": args.seed,
            **metrics.as_dict(),
        }
        atomic_write_json(args.json, record)
    if run_dir is not None:
        from neuralsurf.report import write_report

        atomic_write_json(run_dir / "metrics_geometry.json", metrics.as_dict())
        write_report(run_dir)
    return 0
