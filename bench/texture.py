"""Textured and decimated meshes of a trained run, rendered by an independent rasterizer.

    python bench/texture.py RUN [--faces 100000] [--size 2048] [--gt GT.ply] \
        [--views cameras normal] [--out DIR] [--json out.json]

Needs, for the renders only: ``apt-get install libosmesa6`` and ``pip install pyrender`` then
``pip install 'pyopengl>=3.1.7'`` (pyrender pins PyOpenGL 3.1.0, whose OSMesa binding lacks
``OSMesaCreateContextAttribs``; pip warns about the pin and everything works).

Why pyrender on OSMesa: it is a real OpenGL rasterizer that reads the GLB the way a viewer
does (trimesh's glTF loader, the material, the uv, perspective-correct interpolation, bilinear
filtering with mipmaps), so it checks the exported file, with nothing of our code between the
file and the pixels. Our own z-buffer (``render_textured``, used for report previews) would
share our uv convention and could hide a flip. Drawn unlit (``RenderFlags.FLAT``): the texture
holds radiance, as the GLB's KHR_materials_unlit material says.

Steps, each on the run's held-out (``test``) views at the run's resolution:

1. the dense mesh with vertex colours (the run's mesh_resolution; ``neuralsurf mesh --colors``);
2. for each ``--views`` mode: decimation to ``--faces`` and a ``--size`` texture, in a child
   process whose time and peak RSS (``ru_maxrss``) are the texturing's (loading the dense mesh
   and the run, about 0.8 GB with PyTorch, are counted in the peak and reported apart);
3. PSNR against the photos, over the whole image (white background of both) and masked to
   the photo's alpha (the object); the same for the neural render of the run;
4. with ``--gt``: Chamfer of the dense and the decimated mesh (``evaluate_geometry``).

Side-by-side images (photo | textured | vertex colours | neural) go to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MB = 2**20


def texture_child(args: argparse.Namespace) -> None:
    """In a child process: texture the dense mesh; print time and memory as JSON."""
    import torch

    from neuralsurf.mesh import load_mesh, save_mesh, texture
    from neuralsurf.run import open_run

    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))
    r = open_run(args.run, "cpu")
    dense = load_mesh(args.dense)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    tm = texture(r, dense, args.faces, args.size, args.view, progress=False)
    seconds = time.perf_counter() - t0
    save_mesh(tm, args.glb)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        json.dumps(
            {
                "texture_s": seconds,
                "peak_rss_mb": peak,
                "rss_before_mb": before,
                "faces": int(len(tm.faces)),
                "vertices": int(len(tm.vertices)),
            }
        )
    )


def world_cameras(scene, to_world: np.ndarray) -> list[np.ndarray]:
    """The scene's OpenCV camera-to-world matrices mapped into world coordinates (rotation
    kept orthonormal: to_world is a similarity)."""
    scale = np.cbrt(np.linalg.det(to_world[:3, :3]))
    out = []
    for c2w in scene.c2w.double().numpy():
        m = np.eye(4)
        m[:3, :3] = to_world[:3, :3] @ c2w[:3, :3] / scale
        m[:3, 3] = to_world[:3, :3] @ c2w[:3, 3] + to_world[:3, 3]
        out.append(m)
    return out


class GLRenderer:
    """pyrender on OSMesa: unlit renders of a trimesh geometry at pinhole cameras,
    anti-aliased by drawing ``supersample`` times larger and averaging blocks (the photos are
    anti-aliased renders; OSMesa draws without multisampling, and jagged silhouettes would be
    counted against the texture)."""

    def __init__(self, width: int, height: int, supersample: int = 4):
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        import pyrender

        self.pyrender = pyrender
        self.s = supersample
        self.size = (width, height)
        self.renderer = pyrender.OffscreenRenderer(width * supersample, height * supersample)

    def render(self, geometry, K: np.ndarray, c2w: np.ndarray, extent: float) -> np.ndarray:
        pr = self.pyrender
        scene = pr.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[1.0, 1.0, 1.0])
        scene.add(pr.Mesh.from_trimesh(geometry, smooth=False))
        s = self.s
        cam = pr.IntrinsicsCamera(
            s * K[0, 0], s * K[1, 1], s * K[0, 2], s * K[1, 2], 0.01 * extent, 100 * extent
        )
        pose = c2w.copy()
        pose[:3, 1:3] *= -1  # OpenCV -> OpenGL camera axes
        scene.add(cam, pose=pose)
        color, _ = self.renderer.render(scene, flags=pr.RenderFlags.FLAT)
        w, h = self.size
        color = color.astype(np.float32).reshape(h, s, w, s, 3).mean((1, 3))
        return color / 255.0


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = (a - b) ** 2
    mse = d[mask].mean() if mask is not None else d.mean()
    return float(-10 * np.log10(max(mse, 1e-12)))


def run_child(argv: list[str]) -> dict:
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        out.seek(0)
        err.seek(0)
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"{' '.join(argv)} failed:\n{err.read()[-3000:]}")
        result = json.loads(out.read().strip().splitlines()[-1])
    result["child_peak_rss_mb"] = usage.ru_maxrss / 1024
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run")
    p.add_argument("--faces", type=int, default=100_000)
    p.add_argument("--size", type=int, default=2048)
    p.add_argument("--views", nargs="+", default=["cameras", "normal"])
    p.add_argument("--gt", help="ground-truth mesh for Chamfer")
    p.add_argument("--samples", type=int, default=200_000)
    p.add_argument("--max-views", type=int, default=0, help="at most this many test views")
    p.add_argument("--out", default="bench/runs/texture")
    p.add_argument("--supersample", type=int, default=4, help="anti-aliasing of the GL renders")
    p.add_argument(
        "--reuse",
        action="store_true",
        help="take the meshes and texturing figures of an earlier run of this bench in --out",
    )
    p.add_argument("--json")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--dense", help=argparse.SUPPRESS)
    p.add_argument("--glb", help=argparse.SUPPRESS)
    p.add_argument("--view", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        texture_child(args)
        return

    import trimesh
    from PIL import Image

    from neuralsurf.chunks import Chunks
    from neuralsurf.eval.metrics import evaluate_geometry
    from neuralsurf.mesh import load_geometry, load_mesh, save_mesh
    from neuralsurf.run import open_run

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    r = open_run(args.run, "cpu")
    dense_path = out / "dense.ply"
    earlier = json.loads((out / "results.json").read_text()) if args.reuse else None
    if earlier:
        dense = load_mesh(dense_path)
        results = {k: v for k, v in earlier.items() if k in ("run", "dense", "faces", "size")}
    else:
        t0 = time.perf_counter()
        dense = r.mesh(r.cfg.mesh_resolution, r.cfg.mesh_block, True, False, progress=False)
        save_mesh(dense, dense_path)
        results = {
            "run": args.run,
            "dense": {"faces": int(len(dense.faces)), "extract_colour_s": time.perf_counter() - t0},
            "faces": args.faces,
            "size": args.size,
        }
    print(f"dense mesh: {len(dense.faces)} faces, {results['dense']['extract_colour_s']:.1f} s")
    results["supersample"] = args.supersample

    textured = {}
    for view in args.views:
        glb = out / f"textured_{view}.glb"
        child = [sys.executable, __file__, args.run, "--child", "--dense", str(dense_path)]
        child += ["--glb", str(glb), "--faces", str(args.faces), "--size", str(args.size)]
        res = earlier[f"texture_{view}"] if earlier else run_child([*child, "--view", view])
        textured[view] = glb
        results[f"texture_{view}"] = res
        print(
            f"texture ({view}): {res['faces']} faces, {res['texture_s']:.1f} s, peak RSS "
            f"{res['peak_rss_mb']:.0f} MiB ({res['rss_before_mb']:.0f} MiB before texturing)"
        )

    scene = r.data.load("test", r.cfg.downscale)
    n = len(scene) if args.max_views <= 0 else min(args.max_views, len(scene))
    cams = world_cameras(scene, r.to_world)
    extent = float(np.ptp(dense.vertices, axis=0).max())
    gl = GLRenderer(scene.width, scene.height, args.supersample)
    # Loaded back from the files, as a viewer would.
    geometries = {"vertex": trimesh.load(dense_path, process=False)}
    for view, glb in textured.items():
        loaded = trimesh.load(glb, process=False)
        geometries[view] = next(iter(loaded.geometry.values()))
    occ = r.occupancy()
    chunks = Chunks(r.cfg.render_chunk, "rays")
    scores: dict[str, dict[str, list[float]]] = {}

    def score(name: str, image: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> None:
        s = scores.setdefault(name, {"full": [], "masked": []})
        s["full"].append(psnr(image, gt))
        if mask is not None:
            s["masked"].append(psnr(image, gt, mask))

    for i in range(n):
        gt = scene.image(i).numpy()
        mask = scene.mask(i)
        mask = None if mask is None else mask.numpy()
        K = scene.K[i].double().numpy()
        row = [gt]
        for name, geom in geometries.items():
            image = gl.render(geom, K, cams[i], extent)
            score(name, image, gt, mask)
            row.append(image)
        t1 = time.perf_counter()
        cached = out / f"neural_{i:02d}.npy"
        if args.reuse and cached.is_file():
            neural = np.load(cached)
        else:
            neural = r.render(
                scene.K[i], scene.c2w[i], scene.width, scene.height, occupancy=occ, chunks=chunks
            ).rgb.numpy()
            np.save(cached, neural)
        score("neural", neural, gt, mask)
        row.append(neural)
        if i < 4:
            tile = np.concatenate(row, 1)
            Image.fromarray(np.round(np.clip(tile, 0, 1) * 255).astype(np.uint8)).save(
                out / f"view_{i:02d}.png"
            )
        print(
            f"view {i:2d}: "
            + ", ".join(f"{k} {v['full'][-1]:.2f}" for k, v in scores.items())
            + f" dB (neural render {time.perf_counter() - t1:.1f} s)",
            flush=True,
        )
    results["tiles"] = "photo | " + " | ".join(geometries) + " | neural"
    results["psnr"] = {
        k: {
            "full": float(np.mean(v["full"])),
            "masked": float(np.mean(v["masked"])) if v["masked"] else None,
        }
        for k, v in scores.items()
    }
    results["n_views"] = n
    for k, v in results["psnr"].items():
        masked = "" if v["masked"] is None else f", masked to the object {v['masked']:.2f} dB"
        print(f"mean PSNR {k:>8}: whole image {v['full']:.2f} dB{masked} ({n} views)")

    if args.gt:
        gt_geom = load_geometry(args.gt)
        chamfer = {"dense": evaluate_geometry(dense, gt_geom, samples=args.samples).as_dict()}
        if textured:  # decimation does not depend on the view mode: one of them
            small = load_mesh(next(iter(textured.values())))
            chamfer["decimated"] = evaluate_geometry(small, gt_geom, samples=args.samples).as_dict()
        results["chamfer"] = chamfer
        for k, v in chamfer.items():
            print(f"Chamfer {k}: {v['chamfer']:.5f} (F-score {100 * v['fscore']:.1f} %)")
    text = json.dumps(results, indent=2)
    (out / "results.json").write_text(text)
    if args.json:
        Path(args.json).write_text(text)


if __name__ == "__main__":
    main()
