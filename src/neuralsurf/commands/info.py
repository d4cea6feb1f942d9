"""``neuralsurf info PATH``: what neuralsurf sees in a capture, and what looks wrong."""

from __future__ import annotations

import argparse

import numpy as np
import torch

from neuralsurf.commands.options import add_scene_options
from neuralsurf.data.cameras import project
from neuralsurf.data.capture import in_image
from neuralsurf.data.load import load_capture
from neuralsurf.data.scene import Scene, build_scene


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="describe a capture: format, views, cameras, bounding sphere")
    p.add_argument("path", help="capture folder, transforms .json, or synthetic:NAME")
    add_scene_options(p)
    p.set_defaults(func=run)


def describe(scene: Scene) -> list[str]:
    """Warnings for a scene: cameras inside the sphere, views that miss its centre."""
    warnings = []
    centers = scene.c2w[:, :3, 3]
    inside = [n for n, c in zip(scene.image_names, centers, strict=True) if c.norm() < 1.0]
    if inside:
        warnings.append(f"{len(inside)} camera(s) inside the bounding sphere: {inside[:5]}")
    missing = []
    origin = torch.zeros(1, 3)
    for i, name in enumerate(scene.image_names):
        dist = None if scene.distortion is None else scene.distortion[i]
        uv, z = project(origin, scene.K[i], scene.c2w[i], dist)
        if not in_image(uv, z, scene.width, scene.height)[0]:
            missing.append(name)
    if missing:
        warnings.append(f"{len(missing)} view(s) do not see the sphere's centre: {missing[:5]}")
    return warnings


def run(args: argparse.Namespace) -> int:
    capture = load_capture(args.path, args.format)
    kwargs = dict(
        downscale=args.downscale,
        holdout_every=args.holdout_every,
        center=tuple(args.center) if args.center else None,
        radius=args.radius,
        check_images=False,
    )
    splits = ("train",) if capture.splits and "test" not in capture.splits else ("train", "test")
    scenes = {s: build_scene(capture, split=s, **kwargs) for s in splits}
    train = scenes["train"]
    K = capture.K
    norm = train.normalization
    lines = [
        f"path           {capture.root}",
        f"format         {capture.format} ({capture.source})",
        f"views          {len(capture.names)} total: {len(train)} train, "
        f"{len(scenes['test']) if 'test' in scenes else 0} test — {train.split_rule}",
        f"resolution     {capture.width}x{capture.height}"
        + (
            f" -> {train.width}x{train.height} (downscale {args.downscale})"
            if args.downscale > 1
            else ""
        ),
        f"focal (px)     fx {np.median(K[:, 0, 0]):.2f}, fy {np.median(K[:, 1, 1]):.2f} (median"
        f" at full resolution; range {K[:, 0, 0].min():.2f}-{K[:, 0, 0].max():.2f})",
        f"principal pt   cx {np.median(K[:, 0, 2]):.2f}, cy {np.median(K[:, 1, 2]):.2f}",
        "distortion     "
        + (
            "none"
            if capture.distortion is None
            else "k1 k2 k3 k4 p1 p2 = "
            + " ".join(f"{v:.6g}" for v in capture.distortion[0])
            + " (modelled in ray generation)"
        ),
        f"masks          {'yes' if train.has_masks else 'no'}",
        "background     "
        + (f"known colour {train.background}" if train.background else "scenery (unbounded)"),
        f"normalisation  {norm.rule}: {norm.detail}",
        f"sphere         centre ({', '.join(f'{v:.4g}' for v in norm.center)}), "
        f"radius {norm.radius:.4g} (world units)",
    ]
    cam_dist = train.c2w[:, :3, 3].norm(dim=-1)
    lines.append(
        f"cameras        distance to centre {cam_dist.min():.3g}-{cam_dist.max():.3g} sphere radii"
    )
    lines += [f"note           {note}" for note in train.notes]
    lines += [f"warning        {w}" for s in scenes.values() for w in describe(s)]
    print("\n".join(lines))
    return 0
