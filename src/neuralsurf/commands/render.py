"""``neuralsurf render RUN``: held-out views or an orbit, as PNGs and a video."""

from __future__ import annotations

import argparse
from pathlib import Path

from neuralsurf.atomic import check_writable
from neuralsurf.chunks import Chunks
from neuralsurf.errors import NeuralsurfError
from neuralsurf.render.files import save_png, write_video
from neuralsurf.render.image import depth_to_image, normal_to_image, shaded_normals, to_uint8
from neuralsurf.render.orbit import orbit_cameras
from neuralsurf.run import open_run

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


def scaled_size(width: int, height: int, downscale: int) -> tuple[int, int]:
    w, h = width // downscale, height // downscale
    if w < 1 or h < 1:
        raise NeuralsurfError(
            f"--downscale {downscale} leaves no pixels of the run's {width}x{height} views"
        )
    return w, h


def run(args: argparse.Namespace) -> int:
    what = [w.strip() for w in args.what.split(",") if w.strip()]
    if not what or any(w not in WHAT for w in what):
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
            img = r.render(K, c2w, w, h, occupancy=occ, chunks=chunks)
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
        img = r.render(K, scene.c2w[i], w, h, dist, occupancy=occ, chunks=chunks)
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
