"""Does ``fit`` on ``neuralsurf process`` output give the mesh the original cameras give?

    python bench/process_fit.py ORIGINAL_RUN PROCESSED_RUN [--control RUN ...]
        [--processed-data bench/runs/process/dtu] [--png out.png] [--json out.json]

For DTU scan 24: ORIGINAL_RUN is ``neuralsurf fit ../shared/data/dtu_scan24 --downscale 4``,
PROCESSED_RUN is ``neuralsurf fit bench/runs/process/dtu`` (SfM cameras, SfM frame). Each run
writes its mesh in its input's world coordinates, so the processed mesh is first mapped into
DTU's frame by the similarity (Umeyama) that best aligns the SfM camera centres of
``--processed-data``'s ``sparse/0`` with the ``cameras_sphere.npz`` centres. Then
:func:`evaluate_geometry` compares it with the original mesh, in two regions:

- ``object``: surface inside every DTU mask that sees it (the visual hull of the red house);
  the table and background are where the two runs are least constrained;
- ``both spheres``: everything inside the DTU sphere and the processed capture's own sphere.

Distances are given in % of the DTU sphere's radius (the ``scale_mat`` radius): means (accuracy,
completeness, their average the Chamfer distance), the median, and F-scores at 0.5, 1 and 2%.
The camera alignment carries SfM's pose error; an ICP refinement of the object surface on top
of it (reported with how far it moved the mesh) separates that from differences of shape.
``--control`` runs (e.g. the original data with another ``--set seed=``) are compared with
ORIGINAL_RUN the same way, without mapping: how far two runs of the *same* cameras land apart,
the yardstick for the processed run's figure. ``--png`` renders the meshes side by side, shaded,
from three DTU cameras.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from align import (
    Similarity,
    align_centres,
    capture_centres,
    model_centres,
    umeyama,
)
from PIL import Image
from scipy.spatial import cKDTree

from neuralsurf.data import neus
from neuralsurf.data.capture import Capture
from neuralsurf.eval.cull import scene_filter
from neuralsurf.eval.metrics import sample_surface, surface_distances
from neuralsurf.mesh.extract import Mesh
from neuralsurf.mesh.io import load_mesh

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "dtu_scan24"


def sfm_to_dtu(processed: Path, cap: Capture) -> tuple[Similarity, np.ndarray]:
    """The similarity from the processed capture's SfM frame to DTU's, and the per-camera
    residuals (DTU units) of the centres it was fitted to."""
    residual, sim = align_centres(model_centres(processed / "sparse" / "0"), capture_centres(cap))
    return sim, residual


def mapped(mesh: Mesh, sim: Similarity) -> Mesh:
    """The mesh with its vertices moved by ``sim`` (a proper similarity keeps the winding)."""
    return Mesh(sim.apply(mesh.vertices.astype(np.float64)), mesh.faces)


TAUS = (0.005, 0.01, 0.02)  # F-score thresholds, fractions of the DTU radius


def summary(d_pred: np.ndarray, d_ref: np.ndarray, radius: float) -> dict:
    pct = 100.0 / radius
    row = {
        "accuracy_pct": float(d_pred.mean() * pct),
        "completeness_pct": float(d_ref.mean() * pct),
        "chamfer_pct": float(0.5 * (d_pred.mean() + d_ref.mean()) * pct),
        "median_pct": float(np.median(np.r_[d_pred, d_ref]) * pct),
        "n_pred": len(d_pred),
        "n_ref": len(d_ref),
    }
    for tau in TAUS:
        p, r = float(np.mean(d_pred < tau * radius)), float(np.mean(d_ref < tau * radius))
        row[f"fscore@{tau:g}"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return row


def refine(points: np.ndarray, ref: Mesh, iterations: int = 15) -> Similarity:
    """ICP: the similarity that best maps ``points`` (samples of one mesh) onto the nearest
    samples of ``ref``, each round fitted (Umeyama) to the 80% closest pairs."""
    target = cKDTree(sample_surface(ref, 400_000, seed=3))
    total = Similarity(1.0, np.eye(3), np.zeros(3))
    x = points
    for _ in range(iterations):
        d, j = target.query(x, workers=-1)
        close = d <= np.quantile(d, 0.8)
        step = umeyama(x[close], target.data[j[close]])
        x = step.apply(x)
        total = Similarity(
            step.scale * total.scale,
            step.rotation @ total.rotation,
            step.scale * step.rotation @ total.translation + step.translation,
        )
    return total


def shaded(mesh: Mesh, K: np.ndarray, c2w: np.ndarray, w: int, h: int) -> np.ndarray:
    """A (h, w) grey image of the mesh seen by one camera: every face's centre splatted with a
    z-buffer, lit from the camera (|cos| of the face normal and the view ray)."""
    v = mesh.vertices.astype(np.float64)
    tri = v[mesh.faces]
    centre = tri.mean(1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    w2c = np.linalg.inv(c2w)
    cam = centre @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = cam @ K.T
    u = np.floor(uv[:, 0] / np.maximum(z, 1e-9)).astype(np.int64)
    r = np.floor(uv[:, 1] / np.maximum(z, 1e-9)).astype(np.int64)
    ok = (z > 0) & (u >= 0) & (u < w) & (r >= 0) & (r < h)
    ray = centre - c2w[:3, 3]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    light = np.abs((normal * ray).sum(1))
    pix, z, light = r[ok] * w + u[ok], z[ok], light[ok]
    order = np.lexsort((z, pix))  # per pixel, nearest first
    pix, light = pix[order], light[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    img = np.full(h * w, 0.15)
    img[pix[first]] = 0.1 + 0.9 * light[first]
    return img.reshape(h, w)


def render_grid(meshes: list[Mesh], cap: Capture, views: list[int], scale: int) -> np.ndarray:
    """Rows: views; columns: meshes; uint8 (H, W)."""
    w, h = cap.width // scale, cap.height // scale
    rows = []
    for i in views:
        K = cap.K[i].copy()
        K[:2] /= scale
        rows.append(np.concatenate([shaded(m, K, cap.c2w[i], w, h) for m in meshes], 1))
    return (np.concatenate(rows, 0) * 255).astype(np.uint8)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("original", type=Path, help="run folder of fit on the original DTU cameras")
    p.add_argument("processed", type=Path, help="run folder of fit on the processed capture")
    p.add_argument("--processed-data", type=Path, default=Path("bench/runs/process/dtu"))
    p.add_argument("--control", type=Path, nargs="*", default=[])
    p.add_argument("--views", type=int, nargs="+", default=[0, 16, 32])
    p.add_argument("--png", type=Path)
    p.add_argument("--json", type=Path)
    args = p.parse_args()

    cap = neus.load(DATA)
    centre, radius = cap.region.center, cap.region.radius
    sim, residual = sfm_to_dtu(args.processed_data, cap)
    print(
        f"SfM -> DTU similarity from {len(residual)} camera centres: scale {sim.scale:.3f}, "
        f"residual median {100 * np.median(residual) / radius:.2f}% / max "
        f"{100 * residual.max() / radius:.2f}% of the radius ({radius:.1f} DTU units)"
    )
    meta = json.loads((args.processed_data / "transforms.json").read_text())
    proc_centre = sim.apply(np.asarray(meta["sphere_center"])[None])[0]
    proc_radius = sim.scale * float(meta["sphere_radius"])
    in_hull = scene_filter(str(DATA))

    def in_spheres(pts: np.ndarray) -> np.ndarray:
        return (np.linalg.norm(pts - centre, axis=1) <= radius) & (
            np.linalg.norm(pts - proc_centre, axis=1) <= proc_radius
        )

    original = load_mesh(args.original / "mesh.ply")
    runs = {"processed": mapped(load_mesh(args.processed / "mesh.ply"), sim)}
    runs.update({f"control {c.name}": load_mesh(c / "mesh.ply") for c in args.control})
    results = {"similarity_residual_median_pct": float(100 * np.median(residual) / radius)}
    head = " ".join(f"{'F@' + format(100 * t, 'g') + '%':>7s}" for t in TAUS)
    print(
        f"\n{'mesh vs original':30s} {'region':13s} {'acc %':>6s} {'comp %':>6s} "
        f"{'chamf %':>7s} {'median %':>8s} {head}"
    )

    def report(name: str, mesh: Mesh, region: str, keep) -> np.ndarray:
        d_pred, d_ref, pts = surface_distances(mesh, original, keep=keep)
        r = summary(d_pred, d_ref, radius)
        results[f"{name} / {region}"] = r
        fs = " ".join(f"{r[f'fscore@{t:g}']:7.1%}" for t in TAUS)
        print(
            f"{name:30s} {region:13s} {r['accuracy_pct']:6.2f} {r['completeness_pct']:6.2f} "
            f"{r['chamfer_pct']:7.2f} {r['median_pct']:8.2f} {fs}"
        )
        return pts

    for name, mesh in runs.items():
        for region, keep in (("object", in_hull), ("both spheres", in_spheres)):
            pts = report(name, mesh, region, keep)
            if region == "object":
                icp = refine(pts, original)
                angle = np.degrees(np.arccos(np.clip((np.trace(icp.rotation) - 1) / 2, -1, 1)))
                shift = 100 * np.linalg.norm(icp.apply(centre[None])[0] - centre) / radius
                results[f"{name} / icp"] = {
                    "scale": icp.scale,
                    "rotation_deg": float(angle),
                    "centre_shift_pct": float(shift),
                }
                report(f"{name}, ICP-refined", mapped(mesh, icp), region, in_hull)
                print(
                    f"{'':30s} ICP moved it by scale {icp.scale:.4f}, {angle:.2f} deg, "
                    f"{shift:.2f}% of the radius at the sphere's centre"
                )
    if args.png:
        grid = render_grid([original, *runs.values()], cap, args.views, scale=4)
        Image.fromarray(grid).save(args.png)
        print(f"\nwrote {args.png}: columns original, {', '.join(runs)}; rows views {args.views}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
