"""``neuralsurf render RUN``: held-out views or an orbit, as PNGs and a video."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from neuralsurf.atomic import atomic_write_bytes, check_writable
from neuralsurf.chunks import Chunks
from neuralsurf.errors import NeuralsurfError
from neuralsurf.render.image import ImageRender, depth_to_image, normal_to_image, render_view
from neuralsurf.train.run import Run, open_run

WHAT = ("rgb", "normal", "depth")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render held-out views or an orbit of a trained run")
    p.add_argument("run", help="run folder written by 'neuralsurf fit'")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--split",
        choices=["train", "test", "all"],
        default=None,
        help="render the views of this split (default: test)",
    )
    g.add_argument(
        "--orbit",
        type=int,
        metavar="N",
        help="render N views on a circle around the object and write orbit videos",
    )
    p.add_argument(
        "--what",
        default="rgb,normal,depth",
        help="comma-separated outputs among rgb, normal, depth",
    )
    p.add_argument(
        "--downscale", type=int, default=1, help="extra downscale on top of the run's (default 1)"
    )
    p.add_argument("--max-views", type=int, default=0, help="render at most this many views")
    p.add_argument("-o", "--output", help="output folder (default RUN/render)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.set_defaults(func=run)


def to_uint8(img: torch.Tensor) -> np.ndarray:
    return (img.clamp(0, 1).numpy() * 255).round().astype(np.uint8)


def shaded_normals(r: ImageRender, c2w: torch.Tensor) -> torch.Tensor:
    """Grey Lambertian shading of the normals with a light at the camera, (H, W, 3)."""
    view = -c2w[:3, 2].to(r.normal)
    shade = (r.normal @ view).clamp(0, 1) * 0.8 + 0.2
    shade = torch.where(r.opacity > 0.5, shade, torch.ones_like(shade))
    return shade[..., None].expand(*shade.shape, 3)


def orbit_cameras(c2w: torch.Tensor, n: int) -> torch.Tensor:
    """n cameras on a circle around the origin at the training cameras' median distance and
    mean elevation, looking at the origin; the up axis is the training cameras' mean up."""
    centers = c2w[:, :3, 3]
    up = -c2w[:, :3, 1].mean(0)
    up = up / up.norm().clamp_min(1e-8)
    dist = centers.norm(dim=-1).median()
    elev = torch.asin(((centers / centers.norm(dim=-1, keepdim=True)) @ up).clamp(-1, 1)).mean()
    elev = float(elev.clamp(math.radians(10), math.radians(60)))
    a = torch.linalg.svd(torch.eye(3) - up[:, None] * up[None])[0][:, 0]
    b = torch.cross(up, a, dim=0)
    out = []
    for k in range(n):
        phi = 2 * math.pi * k / n
        pos = dist * (
            math.cos(elev) * (math.cos(phi) * a + math.sin(phi) * b) + math.sin(elev) * up
        )
        z = -pos / pos.norm()
        x = torch.cross(z, up, dim=0)  # OpenCV: x = y × z with y = -up
        x = x / x.norm()
        y = torch.cross(z, x, dim=0)
        m = torch.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, pos
        out.append(m)
    return torch.stack(out)


def save_png(pixels: np.ndarray, path: Path) -> None:
    """(H, W, 3) uint8 as a PNG, atomically."""
    atomic_write_bytes(path, lambda f: Image.fromarray(pixels).save(f, format="PNG"))


def write_video(frames: list[np.ndarray], path: Path, fps: int = 12) -> Path:
    """mp4 when imageio's ffmpeg plugin is installed (imageio-ffmpeg), else an animated gif;
    either is written under a temporary name and renamed when complete.

    Returns the path written.
    """
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 - only checks that the mp4 writer exists

        mp4 = path.with_suffix(".mp4")
        tmp = mp4.with_name(f".{mp4.name}.tmp.mp4")  # ffmpeg picks the container from the suffix
        try:
            with imageio.get_writer(tmp, format="FFMPEG", fps=fps, macro_block_size=1) as w:
                for f in frames:
                    w.append_data(f)
            os.replace(tmp, mp4)
        finally:
            tmp.unlink(missing_ok=True)
        return mp4
    # ffmpeg fails in many ways (missing binary, broken pipe when the disk fills); the gif is
    # written atomically and reports a full disk itself.
    except (ImportError, RuntimeError, ValueError, OSError, TypeError):
        gif = path.with_suffix(".gif")
        atomic_write_bytes(
            gif,
            lambda f: Image.fromarray(frames[0]).save(
                f,
                format="GIF",
                save_all=True,
                append_images=[Image.fromarray(f) for f in frames[1:]],
                duration=int(1000 / fps),
                loop=0,
            ),
        )
        return gif


def render_camera(
    r: Run, K, c2w, width, height, distortion=None, occupancy=None, chunks: Chunks | None = None
) -> ImageRender:
    return render_view(
        r.model,
        K,
        c2w,
        width,
        height,
        r.field_state(),
        r.cfg.sampling,
        r.background_color,
        distortion,
        chunk=chunks or r.cfg.render_chunk,
        occupancy=occupancy,
    )


def scaled_size(width: int, height: int, downscale: int) -> tuple[int, int]:
    w, h = width // downscale, height // downscale
    if w < 1 or h < 1:
        raise NeuralsurfError(
            f"--downscale {downscale} leaves no pixels of the run's {width}x{height} views"
        )
    return w, h


def run(args: argparse.Namespace) -> int:
    what = [w.strip() for w in args.what.split(",") if w.strip()]
    bad = [w for w in what if w not in WHAT]
    if bad or not what:
        raise NeuralsurfError(f"--what takes a list among {', '.join(WHAT)}, got '{args.what}'")
    if args.downscale < 1:
        raise NeuralsurfError(f"--downscale must be a positive integer, got {args.downscale}")
    if args.orbit is not None and (args.orbit < 1 or args.orbit > 3600):
        raise NeuralsurfError(f"--orbit takes 1 to 3600 views, got {args.orbit}")
    r = open_run(args.run, args.device)
    out = Path(args.output) if args.output else Path(args.run) / "render"
    ds = args.downscale
    chunks = Chunks(r.cfg.render_chunk, "rays")
    if args.orbit is not None:
        train = r.data.load("train", r.cfg.downscale)
        K = train.K[0].clone()
        K[:2] /= ds
        w, h = scaled_size(train.width, train.height, ds)
        check_writable(out)
        videos: dict[str, list] = {name: [] for name in what}
        occ = r.occupancy()
        for k, c2w in enumerate(orbit_cameras(train.c2w, args.orbit)):
            img = render_camera(r, K, c2w, w, h, occupancy=occ, chunks=chunks)
            for name in what:
                match name:
                    case "rgb":
                        frame = to_uint8(img.rgb)
                    case "normal":
                        frame = to_uint8(shaded_normals(img, c2w))
                    case _:
                        frame = to_uint8(depth_to_image(img.depth, img.opacity))
                save_png(frame, out / f"orbit_{k:04d}_{name}.png")
                videos[name].append(frame)
            print(f"orbit view {k + 1}/{args.orbit}", flush=True)
        for name, frames in videos.items():
            print(f"wrote {write_video(frames, out / f'orbit_{name}')}")
        return 0
    split = args.split or "test"
    scene = r.data.load(split, r.cfg.downscale)
    n = len(scene) if args.max_views <= 0 else min(len(scene), args.max_views)
    w, h = scaled_size(scene.width, scene.height, ds)
    check_writable(out)
    occ = r.occupancy()
    for i in range(n):
        K = scene.K[i].clone()
        K[:2] /= ds
        dist = None if scene.distortion is None else scene.distortion[i]
        img = render_camera(r, K, scene.c2w[i], w, h, dist, occupancy=occ, chunks=chunks)
        stem = Path(scene.image_names[i]).stem
        if "rgb" in what:
            save_png(to_uint8(img.rgb), out / f"{stem}_rgb.png")
        if "normal" in what:
            save_png(
                to_uint8(normal_to_image(img.normal, scene.c2w[i])), out / f"{stem}_normal.png"
            )
        if "depth" in what:
            save_png(to_uint8(depth_to_image(img.depth, img.opacity)), out / f"{stem}_depth.png")
        print(f"view {i + 1}/{n}: {scene.image_names[i]}", flush=True)
    print(f"wrote {n} view(s) to {out}")
    return 0
