"""Fine detail: how much of a known relief a reconstruction keeps, band by band.

    python bench/relief.py [--data-dir ~/.cache/neuralsurf/relief] \
        [--minutes 10] [--resolution 512] [--output RUN] [--json out.json] [--png out.png]

1. Data, made once (when ``DATA_DIR/relief.json`` is missing): ``relief_scene.py`` makes the
   mesh, Blender from Debian (``apt-get install blender``) renders it headless with
   ``blender -b --factory-startup --python bench/relief_blender.py``. The object is a blob
   (radius 0.56–0.84) carrying three bands of gyroid relief of known peak amplitude,
   0.04 / 0.015 / 0.006 at surface wavelengths 0.55 / 0.18 / 0.069, with a diffuse noise
   albedo; 100 training and 10 held-out views of 200×200 from 3.0 away, Cycles on the CPU,
   NeRF-synthetic layout with ``gt_mesh.ply`` (the triangles rendered, world units).
2. ``neuralsurf fit DATA -o RUN --minutes M``, ``neuralsurf mesh RUN --resolution R`` and
   ``neuralsurf eval MESH --gt DATA/gt_mesh.ply``: Chamfer and F-score (world units), and with
   ``--images N`` PSNR on N held-out views.
3. Relief gain per band: points sampled on the mesh, their radius regressed on the bands'
   patterns at their direction, ``r(d) - R0 ~ sum_i c_i g_i(d) + b``; gain_i = c_i / A_i is 1
   where a band is reproduced at full amplitude and 0 where it is smoothed away; also on the
   side the sun lights and on the side only the sky lights. Chamfer
   averages every error into one number; the gains say which scale of detail was lost. The
   ground-truth mesh's own gains (about 1, its triangles' interpolation) are reported beside.
4. ``--png``: the ground truth and the mesh side by side from two held-out cameras, shaded
   (pyrender on OSMesa, see ``bench/texture.py`` for its install) and coloured by relief height.

``--no-fit`` measures the existing ``--output`` run again.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
import children  # noqa: E402  (beside this file)
import relief_scene  # noqa: E402

BLENDER_SCRIPT = Path(__file__).with_name("relief_blender.py")


def generate(data_dir: Path, views: int, test_views: int, size: int, samples: int) -> dict:
    """Make the data set in ``data_dir`` unless it is there; its ``relief.json``."""
    done = data_dir / "relief.json"
    if done.exists():
        return json.loads(done.read_text())
    blender = shutil.which("blender")
    if blender is None:
        raise SystemExit("relief.py: no 'blender' on PATH (apt-get install blender)")
    tmp = data_dir.with_name(data_dir.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    vertices, faces = relief_scene.make_mesh()
    relief_scene.write_ply(tmp / "gt_mesh.ply", vertices, faces)
    job = {
        "mesh": str(tmp / "gt_mesh.ply"),
        "out": str(tmp),
        "cameras": relief_scene.camera_positions(views, test_views),
        "sun": relief_scene.SUN,
        "camera_angle_x": relief_scene.CAMERA_ANGLE_X,
        "size": size,
        "samples": samples,
    }
    (tmp / "job.json").write_text(json.dumps(job))
    cmd = [blender, "-b", "--factory-startup", "--python-exit-code", "1"]
    cmd += ["--python", str(BLENDER_SCRIPT), "--", str(tmp / "job.json")]
    print(" ".join(cmd), flush=True)
    log = tmp / "blender.log"
    with open(log, "w") as f:
        if children.run(cmd, stdout=f, stderr=subprocess.STDOUT) != 0:
            raise SystemExit(f"relief.py: Blender failed, see {log}")
    info = {
        "r0": relief_scene.R0,
        "bands": [
            {"k": k, "amplitude": a, "wavelength": 2 * math.pi * relief_scene.R0 / k}
            for k, a in relief_scene.BANDS
        ],
        "vertices": len(vertices),
        "faces": len(faces),
        "views": views,
        "test_views": test_views,
        "size": size,
        "samples": samples,
        **json.loads((tmp / "render.json").read_text()),
    }
    (tmp / "relief.json").write_text(json.dumps(info, indent=1))
    tmp.rename(data_dir)
    return info


def check_cameras(data_dir: Path, gt, every: int = 10) -> dict:
    """Ground-truth vertices projected through the cameras as neuralsurf reads them: the
    fraction landing on the object (alpha > 0) in every ``every``-th view, and the silhouette
    IoU of the projected vertices against alpha >= 0.5. A flipped axis or a wrong focal length
    drops both far below 1."""
    from neuralsurf.data import transforms
    from neuralsurf.data.images import read_image

    cap = transforms.load(data_dir)
    v = np.asarray(gt.vertices)
    hits, ious = [], []
    for i in range(0, len(cap.names), every):
        alpha = read_image(cap.image_paths[i])[..., 3]
        w2c = np.linalg.inv(cap.c2w[i])
        p = v @ w2c[:3, :3].T + w2c[:3, 3]
        uv = p @ cap.K[i].T
        u, w = (uv[:, :2] / uv[:, 2:]).astype(int).T
        inside = (p[:, 2] > 0) & (u >= 0) & (u < cap.width) & (w >= 0) & (w < cap.height)
        hits.append(float((alpha[w[inside], u[inside]] > 0).mean() * inside.mean()))
        drawn = np.zeros_like(alpha, dtype=bool)
        drawn[w[inside], u[inside]] = True
        mask = alpha >= 0.5
        ious.append(float((drawn & mask).sum() / (drawn | mask).sum()))
    return {"views": len(hits), "vertices_on_object_min": min(hits), "iou_min": min(ious)}


def relief_gains(vertices: np.ndarray, faces: np.ndarray, n: int = 200_000) -> dict:
    """Least-squares amplitude of each band in the surface's radius, over the amplitude built
    in: over the whole surface, and over the side the sun lights and the side it does not
    (directions more than 0.2 either way of the terminator, in cosine). Points farther than 0.2
    from the base sphere (floaters) are left out."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    p, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    r = np.linalg.norm(p, axis=1)
    keep = np.abs(r - relief_scene.R0) < 0.2
    d = p[keep] / r[keep, None]
    h = r[keep] - relief_scene.R0
    a = np.c_[relief_scene.relief(d), np.ones(len(d))]
    amplitude = np.array([amp for _, amp in relief_scene.BANDS])
    lit = d @ np.array(relief_scene.SUN)

    def fit(rows: np.ndarray) -> tuple[dict, np.ndarray]:
        coef, *_ = np.linalg.lstsq(a[rows], h[rows], rcond=None)
        bands = zip(relief_scene.BANDS, coef[:-1] / amplitude, strict=True)
        return {f"k{k}": float(g) for (k, _), g in bands}, coef

    gains, coef = fit(np.ones(len(d), dtype=bool))
    return {
        "gains": gains,
        "gains_sunlit": fit(lit > 0.2)[0],
        "gains_skylit": fit(lit < -0.2)[0],
        "offset": float(coef[-1]),
        "residual_rms": float(np.sqrt(np.mean((h - a @ coef) ** 2))),
        "kept_fraction": float(keep.mean()),
    }


def render_panel(gt, pred, data_dir: Path, out: Path, size: int = 400) -> None:
    """Rows: two held-out cameras; columns: ground truth and mesh shaded, then coloured by
    the relief: the radius less the blob's shape, blue -0.061 … white 0 … red +0.061 (the
    three bands' amplitudes summed)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    import pyrender
    from PIL import Image

    test = json.loads((data_dir / "transforms_test.json").read_text())
    frames, angle = test["frames"], test["camera_angle_x"]
    renderer = pyrender.OffscreenRenderer(size, size)
    (_, shape), *bands = relief_scene.BANDS
    span = sum(a for _, a in bands)

    def draw(mesh: trimesh.Trimesh, pose: np.ndarray, colored: bool) -> np.ndarray:
        m = mesh.copy()
        if colored:
            r = np.linalg.norm(m.vertices, axis=1)
            h = r - relief_scene.R0 - shape * relief_scene.relief(m.vertices / r[:, None])[:, 0]
            t = np.clip(h / span, -1, 1)[:, None]
            rgb = 1 - np.where(t > 0, t * [0, 1, 1], -t * [1, 1, 0])  # red up, blue down
            m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=(rgb * 255).astype(np.uint8))
        else:
            m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=[200, 200, 200, 255])
        scene = pyrender.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[0.2] * 3)
        scene.add(pyrender.Mesh.from_trimesh(m, smooth=False))
        scene.add(pyrender.PerspectiveCamera(yfov=angle, znear=0.1, zfar=10.0), pose=pose)
        # A headlight turned up and to the left, so that relief shades.
        tilt = trimesh.transformations.rotation_matrix(0.6, [1, 1, 0])
        scene.add(pyrender.DirectionalLight(intensity=3.0), pose=pose @ tilt)
        flags = pyrender.RenderFlags.FLAT if colored else pyrender.RenderFlags.NONE
        color, _ = renderer.render(scene, flags=flags)
        return color

    rows = []
    for frame in (frames[1], frames[6]):
        pose = np.asarray(frame["transform_matrix"], dtype=np.float64)
        rows.append(
            np.concatenate(
                [
                    draw(gt, pose, False),
                    draw(pred, pose, False),
                    draw(gt, pose, True),
                    draw(pred, pose, True),
                ],
                axis=1,
            )
        )
    renderer.delete()
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)


def neuralsurf(*args: str) -> None:
    cmd = [sys.executable, "-m", "neuralsurf", *args]
    print(" ".join(cmd), flush=True)
    children.check(cmd)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data-dir", default=str(Path.home() / ".cache/neuralsurf/relief"))
    p.add_argument("--views", type=int, default=100, help="training views rendered")
    p.add_argument("--test-views", type=int, default=10, help="held-out views rendered")
    p.add_argument("--size", type=int, default=200, help="render width and height, pixels")
    p.add_argument("--samples", type=int, default=64, help="Cycles samples per pixel")
    p.add_argument("--preset", default="neuralangelo-fast")
    p.add_argument("--minutes", type=float, default=10.0, help="the budget the schedule fills")
    p.add_argument("--set", action="append", default=[], help="config override for fit")
    p.add_argument("--resolution", type=int, default=512, help="marching-cubes resolution")
    p.add_argument("--tau", type=float, default=0.01)
    p.add_argument("--images", type=int, default=4, help="held-out views for PSNR (0: none)")
    p.add_argument("--output", help="run folder (default: a new folder under bench/runs/)")
    p.add_argument("--no-fit", action="store_true", help="measure the existing --output run")
    p.add_argument("--json")
    p.add_argument("--png", help="side-by-side renders (default RUN/relief.png)")
    args = p.parse_args()

    data_dir = Path(args.data_dir).expanduser()
    scene = generate(data_dir, args.views, args.test_views, args.size, args.samples)
    print(f"data: {data_dir} (rendered in {scene['render_s']:.0f} s)", flush=True)
    gt_path = data_dir / "gt_mesh.ply"
    gt = trimesh.load(gt_path, process=False)
    cameras = check_cameras(data_dir, gt)
    print(f"cameras: {cameras}", flush=True)
    if cameras["vertices_on_object_min"] < 0.99:
        raise SystemExit(f"relief.py: the cameras miss the object in {data_dir}: {cameras}")

    run_dir = Path(args.output or f"bench/runs/relief-{time.strftime('%Y%m%d-%H%M%S')}")
    fit_wall = None
    if not args.no_fit:
        t0 = time.perf_counter()
        fit = [str(data_dir), "-o", str(run_dir), "--preset", args.preset, "--no-mesh"]
        fit += ["--minutes", f"{args.minutes:g}", "--quiet"]
        for s in args.set:
            fit += ["--set", s]
        neuralsurf("fit", *fit)
        fit_wall = time.perf_counter() - t0
    mesh_path = run_dir / f"mesh{args.resolution}.ply"
    t0 = time.perf_counter()
    neuralsurf("mesh", str(run_dir), "--resolution", str(args.resolution), "-o", str(mesh_path))
    mesh_s = time.perf_counter() - t0
    geometry_json = run_dir / "relief_geometry.json"
    gt_args = ["--gt", str(gt_path), "--tau", f"{args.tau:g}"]
    neuralsurf("eval", str(mesh_path), *gt_args, "--json", str(geometry_json))
    images = None
    if args.images:
        images_json = run_dir / "relief_images.json"
        views = ["--max-views", str(args.images)]
        neuralsurf("eval", str(run_dir), "--images", *views, "--json", str(images_json))
        images = json.loads(images_json.read_text())

    state = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    pred = trimesh.load(mesh_path, process=False)
    png = Path(args.png or run_dir / "relief.png")
    render_panel(gt, pred, data_dir, png)

    result = {
        "data": str(data_dir),
        "scene": scene,
        "cameras": cameras,
        "preset": args.preset,
        "minutes": args.minutes,
        "overrides": args.set,
        "run": str(run_dir),
        "fit_wall_s": fit_wall,
        "step": int(state["step"]),
        "train_minutes": float(state["elapsed"]) / 60,
        "resolution": args.resolution,
        "mesh_s": mesh_s,
        "faces": int(len(pred.faces)),
        "geometry": json.loads(geometry_json.read_text()),
        "relief": relief_gains(pred.vertices, pred.faces),
        "relief_gt": relief_gains(gt.vertices, gt.faces),
        "images": images,
        "png": str(png),
    }
    g, rel = result["geometry"], result["relief"]
    print(f"Chamfer {g['chamfer']:.5f}, F@{args.tau:g} {100 * g['fscore']:.1f} %", end="; ")
    print(f"step {result['step']} in {result['train_minutes']:.1f} min, {result['faces']} faces")
    for name, gains in (
        ("relief gains", rel["gains"]),
        ("  sunlit side", rel["gains_sunlit"]),
        ("  sky-lit side", rel["gains_skylit"]),
        ("ground truth", result["relief_gt"]["gains"]),
    ):
        print(f"{name:<14} " + "  ".join(f"{k} {v:.2f}" for k, v in gains.items()))
    print(f"renders: {png}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
