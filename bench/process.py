"""``neuralsurf process`` on the real captures: registration, time, and camera accuracy.

    python bench/process.py [--only dtu fox] [--dtu-size 400] [--fox-size 640]
        [--out bench/runs/process] [--json out.json]

- DTU scan 24 (49 views): SfM on ``image/`` at ``--dtu-size``; the recovered camera centres are
  aligned to the ground-truth cameras of ``cameras_sphere.npz`` by a similarity (Umeyama) and
  the residuals are given as % of the scene radius (the radius of ``scale_mat``). Done when
  >= 45 views register and the median is <= 2%. The chosen sphere is compared with
  ``scale_mat``'s sphere too.
- fox (67 phone photos, treated as raw photos): done when >= 60 register. Its
  ``transforms.json`` poses came from COLMAP as well, so the residuals against them (as % of
  the radius neuralsurf's own ``cameras`` rule picks for that capture) measure consistency,
  not truth.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
from align import align_centres, capture_centres, model_centres

from neuralsurf.data import neus, transforms
from neuralsurf.data.normalize import normalize
from neuralsurf.process import ProcessOptions, process

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def compare(found: dict[str, np.ndarray], reference: dict[str, np.ndarray], radius: float):
    errors, sim = align_centres(found, reference)
    pct = 100 * errors / radius
    return {"median_pct": float(np.median(pct)), "max_pct": float(pct.max())}, sim


def cpu_seconds() -> float:
    """CPU time of this process and its threads (pycolmap runs in-process)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def run_one(name: str, source: Path, out: Path, size: int, reference, radius, gt_sphere=None):
    t0, c0 = time.perf_counter(), cpu_seconds()
    result = process(source, out, ProcessOptions(max_size=size, overwrite=True, progress=False))
    seconds, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    row = {
        "dataset": name,
        "max_size": size,
        "images": result.images,
        "registered": len(result.registered),
        "seconds": seconds,
        "cpu_seconds": cpu,
        "stage_seconds": result.seconds,
        "scene": result.scene,
        "sphere_rule": result.sphere.detail,
    }
    accuracy, sim = compare(model_centres(out / "sparse" / "0"), reference, radius)
    row.update(accuracy)
    if gt_sphere is not None:
        center, r = gt_sphere
        mapped = sim.apply(result.sphere.center[None])[0]
        row["sphere_centre_offset_pct"] = float(100 * np.linalg.norm(mapped - center) / r)
        row["sphere_radius_ratio"] = float(sim.scale * result.sphere.radius / r)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--only", nargs="+", choices=["dtu", "fox"], default=["dtu", "fox"])
    p.add_argument("--dtu-size", type=int, default=400)
    p.add_argument("--fox-size", type=int, default=640)
    p.add_argument("--out", type=Path, default=Path("bench/runs/process"))
    p.add_argument("--json")
    args = p.parse_args()
    rows = []
    if "dtu" in args.only:
        cap = neus.load(DATA / "dtu_scan24")
        reference = capture_centres(cap)
        sphere = (cap.region.center, cap.region.radius)
        rows.append(
            run_one(
                "dtu_scan24",
                DATA / "dtu_scan24" / "image",
                args.out / "dtu",
                args.dtu_size,
                reference,
                cap.region.radius,
                sphere,
            )
        )
    if "fox" in args.only:
        cap = transforms.load(DATA / "fox")
        reference = capture_centres(cap)
        radius = normalize(cap).radius
        rows.append(
            run_one(
                "fox", DATA / "fox" / "images", args.out / "fox", args.fox_size, reference, radius
            )
        )
    print()
    print(
        f"{'dataset':11s} {'px':>4s} {'registered':>10s} {'wall s':>7s} {'cpu s':>7s} "
        f"{'median %':>9s} "
        f"{'max %':>7s}  scene"
    )
    for r in rows:
        print(
            f"{r['dataset']:11s} {r['max_size']:4d} {r['registered']:>4d} of {r['images']:<3d} "
            f"{r['seconds']:7.1f} {r['cpu_seconds']:7.1f} {r['median_pct']:9.2f} "
            f"{r['max_pct']:7.2f}  {r['scene']}"
        )
        if "sphere_radius_ratio" in r:
            print(
                f"{'':11s} sphere vs scale_mat: centre off by {r['sphere_centre_offset_pct']:.1f}% "
                f"of its radius, radius x {r['sphere_radius_ratio']:.2f}"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
