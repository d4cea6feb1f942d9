"""``neuralsurf process INPUT --output DATA``: your own photos or video -> a capture to fit."""

from __future__ import annotations

import argparse
from pathlib import Path

from neuralsurf.process import ProcessOptions, process
from neuralsurf.process.frames import DEFAULT_VIDEO_FPS
from neuralsurf.process.sfm import EXHAUSTIVE_MAX_IMAGES


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "process",
        help="structure from motion on photos or a video: posed images for 'fit'",
        description="Decode the photos (a folder) or a video, run structure from motion with "
        "pycolmap (SIFT, matching, incremental mapping, undistortion), choose the bounding "
        "sphere and write DATA/ (images/, sparse/0/, transforms.json, preview.png) for "
        "'neuralsurf fit'. Check DATA/preview.png before training.",
    )
    p.add_argument("input", help="folder of photos (jpg, png; heic with pillow-heif) or a video")
    p.add_argument("--output", "-o", required=True, help="capture folder to write (DATA)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--video-fps",
        type=float,
        metavar="F",
        help=f"keep F frames per second of video (default {DEFAULT_VIDEO_FPS:g})",
    )
    g.add_argument("--every", type=int, metavar="N", help="keep every N-th frame or photo")
    p.add_argument(
        "--max-size",
        type=int,
        default=ProcessOptions.max_size,
        metavar="PX",
        help="shrink images so their longer side is at most PX "
        f"(default {ProcessOptions.max_size}; 0 keeps the size)",
    )
    p.add_argument(
        "--matcher",
        choices=["auto", "exhaustive", "sequential"],
        default="auto",
        help="image pairs to match: every pair, or neighbours in name order (default auto: "
        f"sequential for a video or more than {EXHAUSTIVE_MAX_IMAGES} photos)",
    )
    p.add_argument(
        "--masks",
        metavar="DIR",
        help="object masks (white = object), named like the images; they pick the object's "
        "SfM points for the sphere and become the images' alpha channel",
    )
    p.add_argument(
        "--scene",
        choices=["auto", "object", "indoor", "outdoor"],
        default="auto",
        help="bounding-sphere rule (default auto, which says what it picked)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty DATA folder")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    options = ProcessOptions(
        video_fps=args.video_fps,
        every=args.every,
        max_size=args.max_size or None,
        matcher=args.matcher,
        masks=Path(args.masks) if args.masks else None,
        scene=args.scene,
        overwrite=args.overwrite,
        verbose=args.verbose,
        progress=not args.quiet,
    )
    result = process(Path(args.input), Path(args.output), options)
    s = result.sphere
    center = " ".join(f"{v:.6g}" for v in s.center)
    lines = [
        f"registered     {len(result.registered)} of {result.images} images "
        f"({result.matcher} matching)",
        f"scene          {result.scene}: {s.detail}",
        f"sphere         centre ({center}), radius {s.radius:.6g} (SfM units)",
        f"wrote          {result.output}/ (images/, sparse/0/, transforms.json, preview.png)",
        f"time           {sum(result.seconds.values()):.1f} s",
    ]
    lines += [f"note           {note}" for note in result.notes]
    lines += [
        f"next           check {result.output / 'preview.png'}, then",
        f"               neuralsurf fit {result.output} -o RUN   (it reads the sphere from "
        "transforms.json)",
    ]
    print("\n".join(lines))
    return 0
