"""``process``: photos or a video -> posed, undistorted images that ``neuralsurf fit`` reads.

Stages: frames (decode, upright, resize), SIFT features, matching, incremental mapping,
undistortion to a pinhole camera, then the output folder::

    DATA/images/          undistorted images (RGBA with the mask as alpha when masks are given)
    DATA/sparse/0/        the undistorted COLMAP model (PINHOLE camera, poses, SfM points)
    DATA/transforms.json  the same cameras for instant-NGP-style loaders, OpenGL axes, plus
                          ``sphere_center``/``sphere_radius`` (Neuralangelo's keys) and
                          ``scene_type``
    DATA/preview.png      the bounding sphere drawn over a few views

Everything is built in a hidden ``.DATA.partial-*`` folder beside ``DATA`` and renamed into place
at the end, so a failed or interrupted run leaves no half-written ``DATA``.
"""

from __future__ import annotations

import math
import os
import secrets
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pycolmap
from PIL import Image
from tqdm import tqdm

from neuralsurf.atomic import alive, atomic_write_json, atomic_write_text
from neuralsurf.data import colmap
from neuralsurf.data.cameras import opengl_to_opencv
from neuralsurf.data.capture import Normalization
from neuralsurf.data.images import read_mask
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.lock import folder_lock
from neuralsurf.process import frames as frames_io
from neuralsurf.process import sfm
from neuralsurf.process.preview import write_preview
from neuralsurf.process.sphere import SceneType, Views, choose_sphere

MIN_IMAGES = 3
# Fewer registered images than this share of the input means SfM failed, not a few bad frames.
MIN_REGISTERED_SHARE = 0.5
MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")
STAGES = ("frames", "features", "matching", "mapping", "undistortion", "output")


@dataclass
class ProcessOptions:
    """How ``process`` turns photos or a video into a capture."""

    video_fps: float | None = None
    """Frames kept per second of video (default 2); videos only."""
    every: int | None = None
    """Keep every N-th video frame or photo instead."""
    max_size: int | None = 1600
    """Shrink images so their longer side is at most this many pixels (None: keep the size)."""
    matcher: sfm.Matcher = "auto"
    """Image pairs to match: all of them, neighbours in name order, or chosen by input."""
    masks: Path | None = None
    """Folder of object masks (white = object), one per input image or frame, matched by name
    or, when no name matches, in sorted order. They choose the object's SfM points and become
    the alpha channel of the output images; features are still taken from the whole image."""
    scene: SceneType | Literal["auto"] = "auto"
    """The bounding-sphere rule (see :mod:`neuralsurf.process.sphere`)."""
    overwrite: bool = False
    """Replace an existing, non-empty output folder."""
    verbose: bool = False
    """Show COLMAP's own log."""
    progress: bool = True
    """Progress bars for the long stages."""


@dataclass
class ProcessResult:
    """What ``process`` wrote and found."""

    output: Path
    images: int  # input images or kept video frames
    registered: list[str]  # names of the images SfM registered (the ones in the output)
    matcher: str
    sphere: Normalization
    scene: SceneType
    seconds: dict[str, float]  # wall time per stage
    notes: list[str] = field(default_factory=list)


class _Stages:
    """Prints ``[k/6] stage: what`` lines and records each stage's wall time."""

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.seconds: dict[str, float] = {}
        self._name: str | None = None
        self._start = 0.0

    def start(self, name: str, what: str) -> None:
        self.finish()
        self._name, self._start = name, time.perf_counter()
        self.log(f"[{STAGES.index(name) + 1}/{len(STAGES)}] {name}: {what}")

    def finish(self, summary: str | None = None) -> None:
        if self._name is None:
            return
        t = time.perf_counter() - self._start
        self.seconds[self._name] = t
        self.log(f"      {summary + ', ' if summary else ''}{t:.1f} s")
        self._name = None


def _bar(total: int, desc: str, enabled: bool) -> tqdm:
    return tqdm(total=total, desc=f"      {desc}", unit="image", disable=not enabled, leave=False)


MARKER = ".neuralsurf-capture"
"""File ``process`` writes into every capture folder it makes: ``--overwrite`` replaces only a
folder that has it, never one of the user's own."""


def _inside(a: Path, b: Path) -> bool:
    """Whether ``a`` is ``b`` or lies inside it (both resolved)."""
    return a == b or b in a.parents


def check_output(
    output: Path, overwrite: bool, source: Path | None = None, masks: Path | None = None
) -> None:
    """Fail before any work when ``output`` cannot become the capture folder: it must never be,
    contain or lie inside the input (photos, video or masks), and ``--overwrite`` replaces
    only a capture folder that ``process`` wrote itself."""
    out = output.resolve()
    for flag, given in (("the input", source), ("--masks", masks)):
        if given is None:
            continue
        inp = given.resolve()
        if _inside(out, inp) or _inside(inp, out):
            relation = "is" if out == inp else "lies inside" if _inside(out, inp) else "contains"
            raise NeuralsurfError(
                f"--output {where(output)} {relation} {flag} {where(given)}: the capture "
                "must be written to a folder of its own, apart from the photos"
            )
    if output.exists() and not output.is_dir():
        raise NeuralsurfError(f"--output {where(output)} exists and is not a folder")
    if output.is_dir() and any(output.iterdir()):
        if not overwrite:
            raise NeuralsurfError(
                f"--output {where(output)} exists and is not empty; choose another folder or "
                "pass --overwrite to replace it"
            )
        if not (output / MARKER).is_file():
            raise NeuralsurfError(
                f"--overwrite replaces only a capture folder written by 'neuralsurf process', "
                f"and {where(output)} is not one (it has no {MARKER} file): remove it yourself "
                "or choose another folder"
            )


def clean_leftovers(output: Path) -> None:
    """Remove what an earlier run into ``output`` left when it was killed: its hidden
    ``.DATA.partial-*`` folder (its process is gone), and a ``.DATA.old-*`` folder of a replaced
    capture (put back if the kill came before the new one took its place)."""
    for partial in output.parent.glob(f".{output.name}.partial-*"):
        pid = partial.name.removeprefix(f".{output.name}.partial-").split("-")[0]
        if pid.isdigit() and not alive(int(pid)):
            shutil.rmtree(partial, ignore_errors=True)
    for trash in output.parent.glob(f".{output.name}.old-*"):
        kept = trash / output.name
        if not output.exists() and kept.is_dir():
            os.replace(kept, output)
        shutil.rmtree(trash, ignore_errors=True)


def _replace_dir(partial: Path, output: Path) -> None:
    """Move the finished ``partial`` folder to ``output``, replacing what was there."""
    if output.exists():
        trash = Path(tempfile.mkdtemp(dir=output.parent, prefix=f".{output.name}.old-"))
        os.replace(output, trash / output.name)
        os.replace(partial, output)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(partial, output)


def read_input(source: Path, out: Path, options: ProcessOptions) -> frames_io.Frames:
    """Frames of a photo folder or a video (see :mod:`neuralsurf.process.frames`)."""
    if options.every is not None and options.every < 1:
        raise NeuralsurfError(f"--every must be a positive integer, got {options.every}")
    if options.video_fps is not None and not options.video_fps > 0:
        raise NeuralsurfError(f"--video-fps must be positive, got {options.video_fps}")
    if options.max_size is not None and options.max_size < 16:
        raise NeuralsurfError(f"--max-size must be at least 16 pixels, got {options.max_size}")
    if source.is_dir():
        if options.video_fps is not None:
            raise NeuralsurfError(
                f"--video-fps applies to a video, but {where(source)} is a folder of photos "
                "(use --every N to keep every N-th photo)"
            )
        return frames_io.read_folder(source, out, options.every, options.max_size)
    if frames_io.is_video(source):
        return frames_io.read_video(source, out, options.video_fps, options.every, options.max_size)
    if not source.exists():
        raise NeuralsurfError(f"{where(source)} does not exist")
    raise NeuralsurfError(
        f"{where(source)} is neither a folder of photos nor a video "
        f"({', '.join(frames_io.VIDEO_SUFFIXES)})"
    )


def match_masks(mask_dir: Path, frames: frames_io.Frames) -> list[Path]:
    """The mask of each frame: same stem as the frame or its source, else in sorted order."""
    if not mask_dir.is_dir():
        raise NeuralsurfError(f"--masks {where(mask_dir)} is not a folder")
    files = frames_io.list_images(mask_dir)
    by_stem = {p.stem: p for p in files}
    found = [
        by_stem.get(Path(name).stem) or by_stem.get(Path(source).stem)
        for name, source in zip(frames.names, frames.sources, strict=True)
    ]
    if all(found):
        return found
    if not any(found) and not frames.from_video and 0 < len(frames.names) <= len(files):
        # Like NeuS data (image/000000.png with mask/000.png): pair the sorted lists.
        return files[: len(frames.names)]
    missing = next(n for n, p in zip(frames.sources, found, strict=True) if p is None)
    raise NeuralsurfError(
        f"--masks {where(mask_dir)}: no mask for '{missing}' ({len(files)} masks for "
        f"{len(frames.names)} images); name each mask like its image"
    )


def write_masks(masks: list[Path], frames: frames_io.Frames, out: Path) -> None:
    """Masks resized to the frames, as 8-bit grey PNGs named like the frames."""
    out.mkdir(parents=True, exist_ok=True)
    for mask, name in zip(masks, frames.names, strict=True):
        m = read_mask(mask, f"mask of '{name}'")
        image = Image.fromarray((m * 255).astype(np.uint8))
        if image.size != (frames.width, frames.height):
            image = image.resize((frames.width, frames.height), Image.Resampling.BILINEAR)
        image.save(out / name)


def views_of(model: pycolmap.Reconstruction, masks: dict[str, np.ndarray] | None) -> Views:
    """Cameras and points of an undistorted model; ``in_mask`` from the masks by name."""
    images = colmap.registered(model)
    camera = model.cameras[images[0].camera_id]
    K, _ = colmap.camera_intrinsics(camera, "sparse/0/cameras.bin")
    in_mask = None
    if masks is not None:
        in_mask = np.zeros(model.num_points3D(), bool)
        for k, point in enumerate(model.points3D.values()):
            hits = []
            for e in point.track.elements:
                im = model.images[e.image_id]
                m = masks[im.name]
                x, y = (int(v) for v in np.floor(im.points2D[e.point2D_idx].xy))
                hits.append(0 <= y < m.shape[0] and 0 <= x < m.shape[1] and m[y, x])
            in_mask[k] = bool(hits) and np.mean(hits) > 0.5
    return Views(
        c2w=np.stack([colmap.c2w(im) for im in images]),
        K=np.repeat(K[None], len(images), 0),
        width=camera.width,
        height=camera.height,
        points=colmap.points_xyz(model),
        in_mask=in_mask,
    )


def transforms_json(
    views: Views, names: list[str], sphere: Normalization, scene: SceneType, image_dir: str
) -> dict:
    """The views (of the images ``names``) as an instant-NGP ``transforms.json`` (OpenGL
    camera-to-world)."""
    K = views.K[0]
    return {
        "camera_model": "PINHOLE",
        "fl_x": K[0, 0],
        "fl_y": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "w": views.width,
        "h": views.height,
        "scene_type": scene,
        "sphere_center": sphere.center.tolist(),
        "sphere_radius": sphere.radius,
        "sphere_rule": sphere.detail,
        "frames": [
            {"file_path": f"{image_dir}/{name}", "transform_matrix": opengl_to_opencv(m).tolist()}
            for name, m in zip(names, views.c2w, strict=True)
        ],
    }


def _map(
    database: Path, image_dir: Path, out: Path, n: int, progress: bool, relaxed: bool = False
) -> sfm.Model | None:
    with _bar(n, "registering", progress) as bar:
        return sfm.map_images(database, image_dir, out, lambda: bar.update(1), relaxed)


def _too_few(registered: int, total: int, models: int, matcher: str) -> NeuralsurfError:
    split = f" (the largest of {models} separate models)" if models > 1 else ""
    hint = (
        "capture with more overlap between neighbouring views, or a larger --max-size"
        if matcher == "exhaustive"
        else "try --matcher exhaustive, or capture with more overlap between neighbouring views"
    )
    return NeuralsurfError(
        f"structure from motion registered only {registered} of {total} images{split}; {hint}"
    )


def process(
    source: Path | str,
    output: Path | str,
    options: ProcessOptions | None = None,
    log: Callable[[str], None] = print,
) -> ProcessResult:
    """Run the whole pipeline (module docstring) from ``source`` into the folder ``output``."""
    options = options or ProcessOptions()
    source, output = Path(source), Path(output).absolute()
    check_output(output, options.overwrite, source, options.masks)
    output.parent.mkdir(parents=True, exist_ok=True)
    # The lock lives beside DATA (DATA itself is replaced at the end).
    with folder_lock(output.parent / f".{output.name}.lock", "process", scratch=True):
        clean_leftovers(output)
        check_output(output, options.overwrite, source, options.masks)
        # mkdir, not mkdtemp: the folder becomes DATA and should get the usual permissions.
        partial = output.parent / f".{output.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"
        partial.mkdir()
        try:
            with sfm.colmap_log(options.verbose):
                result = _run(source, output, partial, options, log)
            atomic_write_text(partial / MARKER, "written by 'neuralsurf process'\n")
            _replace_dir(partial, output)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
    return result


def _run(
    source: Path, output: Path, partial: Path, options: ProcessOptions, log: Callable[[str], None]
) -> ProcessResult:
    work = partial / ".work"
    stages = _Stages(log)
    stages.start("frames", f"reading {where(source)}")
    frames = read_input(source, work / "frames", options)
    if len(frames.names) < MIN_IMAGES:
        raise NeuralsurfError(
            f"{where(source)} gives {len(frames.names)} image(s); structure from motion needs "
            f"at least {MIN_IMAGES} overlapping views (a few dozen for a good reconstruction)"
        )
    masks = match_masks(options.masks, frames) if options.masks is not None else None
    if masks is not None:
        write_masks(masks, frames, work / "masks")
    notes = list(frames.notes)
    n = len(frames.names)
    stages.finish(f"{n} images, {frames.width}x{frames.height}")

    database = work / "database.db"
    stages.start("features", f"SIFT on {n} images")
    with _bar(n, "features", options.progress) as bar:
        sfm.extract_features(database, frames.folder, frames.names, bar.update, chunk=8)
    stages.finish()

    matcher, why = sfm.choose_matcher(options.matcher, n, frames.from_video)
    pairs = n * (n - 1) // 2 if matcher == "exhaustive" else None
    stages.start("matching", f"{matcher} ({why})" + (f", {pairs} pairs" if pairs else ""))
    sfm.match_features(database, matcher)
    stages.finish()

    stages.start("mapping", "incremental")
    enough = max(MIN_IMAGES, math.ceil(MIN_REGISTERED_SHARE * n))
    model = _map(database, frames.folder, work / "sparse", n, options.progress)
    registered = len(model.registered) if model else 0
    if registered < enough:
        log(f"      {registered} of {n} registered; again with relaxed inlier thresholds")
        retry = _map(database, frames.folder, work / "sparse_relaxed", n, options.progress, True)
        if retry is not None and len(retry.registered) > registered:
            model, registered = retry, len(retry.registered)
    if registered < enough:
        raise _too_few(registered, n, model.models if model else 0, matcher)
    left_out = sorted(set(frames.names) - set(model.registered))
    if left_out:
        shown = ", ".join(left_out[:5]) + (", …" if len(left_out) > 5 else "")
        notes.append(f"{len(left_out)} image(s) not registered and left out: {shown}")
    if model.models > 1:
        notes.append(f"mapping found {model.models} separate models; kept the largest")
    stages.finish(f"{registered} of {n} images registered, {model.points} points")

    stages.start("undistortion", "to a pinhole camera")
    sfm.undistort(model.folder, frames.folder, work / "undistorted")
    if masks is not None:
        sfm.undistort(model.folder, work / "masks", work / "undistorted_masks")
    stages.finish()

    stages.start("output", where(output))
    names, sphere = _write_output(partial, work, options)
    shutil.rmtree(work)
    stages.finish()
    return ProcessResult(
        output=output,
        images=n,
        registered=names,
        matcher=matcher,
        sphere=sphere,
        scene=sphere.rule,  # type: ignore[arg-type]  # choose_sphere's rules are SceneTypes
        seconds=stages.seconds,
        notes=notes,
    )


def _write_output(
    partial: Path, work: Path, options: ProcessOptions
) -> tuple[list[str], Normalization]:
    """Write the capture into ``partial``; the registered image names and the sphere."""
    undistorted = work / "undistorted"
    model = colmap.read_model(undistorted / "sparse")
    names = [im.name for im in colmap.registered(model)]
    masks = None
    if options.masks is not None:
        masks = {
            name: read_mask(work / "undistorted_masks" / "images" / name, f"mask of '{name}'")
            for name in names
        }
    views = views_of(model, masks)
    sphere = choose_sphere(views, options.scene)

    images = partial / "images"
    images.mkdir()
    for name in names:
        src = undistorted / "images" / name
        if masks is None:
            os.replace(src, images / name)
        else:
            alpha = Image.open(work / "undistorted_masks" / "images" / name).convert("L")
            rgba = Image.open(src).convert("RGB")
            rgba.putalpha(alpha)
            rgba.save(images / name)
    sparse = partial / "sparse" / "0"
    sparse.mkdir(parents=True)
    for file in MODEL_FILES:
        if (undistorted / "sparse" / file).is_file():
            os.replace(undistorted / "sparse" / file, sparse / file)
    data = transforms_json(views, names, sphere, sphere.rule, "images")  # type: ignore[arg-type]
    atomic_write_json(partial / "transforms.json", data, indent=1)
    write_preview(
        partial / "preview.png",
        [images / name for name in names],
        views.K,
        views.c2w,
        sphere,
        views.points,
    )
    return names, sphere
