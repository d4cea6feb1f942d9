"""instant-NGP / NeRF-synthetic / nerfstudio ``transforms*.json`` captures.

Cameras are OpenGL camera-to-world (x right, y up, looking along -z); they are converted to
OpenCV axes here. Intrinsics come from ``fl_x fl_y cx cy w h`` (top level or per frame), or
from ``camera_angle_x`` (and ``camera_angle_y``) alone with the principal point at the centre.
Distortion ``k1 k2 (k3 k4) p1 p2`` is kept and modelled in ray generation.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from neuralsurf.data.cameras import opengl_to_opencv
from neuralsurf.data.capture import Capture, Normalization
from neuralsurf.data.images import read_image
from neuralsurf.data.normalize import CAMERA_CLEARANCE
from neuralsurf.errors import NeuralsurfError, where

SPLIT_FILES = {
    "train": "transforms_train.json",
    "val": "transforms_val.json",
    "test": "transforms_test.json",
}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG", ".exr")


def detect(path: Path) -> bool:
    if path.is_file():
        return path.suffix == ".json"
    return (path / "transforms.json").is_file() or (path / SPLIT_FILES["train"]).is_file()


def _read_json(path: Path) -> dict:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise NeuralsurfError(f"cannot read {where(path)}: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise NeuralsurfError(f"{where(path)} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise NeuralsurfError(f"{where(path)}: expected a JSON object at the top level")
    frames = data.get("frames")
    if not isinstance(frames, list):
        raise NeuralsurfError(f"{where(path)} has no 'frames' list")
    if not frames:
        raise NeuralsurfError(f"{where(path)}: 'frames' is empty")
    return data


def _number(obj: dict, key: str, label: str) -> float | None:
    value = obj.get(key)
    if value is None:
        return None
    try:
        number = float(value) if isinstance(value, int | float) else math.nan
    except OverflowError:  # a JSON integer too large for a float
        number = math.inf
    if isinstance(value, bool) or not math.isfinite(number):
        raise NeuralsurfError(f"{label}: '{key}' must be a finite number, got {value!r}")
    return number


def _resolve_image(root: Path, file_path: object, label: str) -> Path:
    if not isinstance(file_path, str) or not file_path:
        raise NeuralsurfError(f"{label}: 'file_path' must be a non-empty string")
    try:
        p = (root / file_path).resolve()
        if p.suffix and p.is_file():
            return p
        for suffix in IMAGE_SUFFIXES if p.name else ():
            candidate = p.with_name(p.name + suffix)
            if candidate.is_file():
                return candidate
    except (OSError, ValueError) as exc:  # NUL bytes, names too long, unencodable names
        raise NeuralsurfError(
            f"{label}: 'file_path' {file_path!r} is not a usable path ({exc})"
        ) from None
    return p


def _intrinsics(
    top: dict, frame: dict, label: str, image_path: Path
) -> tuple[np.ndarray, int, int, np.ndarray]:
    def get(key: str, default: float | None = None) -> float | None:
        v = _number(frame, key, label)
        v = _number(top, key, label) if v is None else v
        return default if v is None else v

    w, h = get("w"), get("h")
    for key, v in (("w", w), ("h", h)):
        if v is not None and not 1 <= v < 1e6:
            raise NeuralsurfError(f"{label}: '{key}' must be a positive image size, got {v:g}")
    if w is None or h is None:
        h, w = read_image(image_path, label).shape[:2]
    fx, fy = get("fl_x"), get("fl_y")
    angle_x, angle_y = get("camera_angle_x"), get("camera_angle_y")
    for key, angle in (("camera_angle_x", angle_x), ("camera_angle_y", angle_y)):
        if angle is not None and not 0 < angle < math.pi:
            raise NeuralsurfError(f"{label}: '{key}' must be in (0, pi) radians, got {angle}")
    if fx is None and angle_x is not None:
        fx = 0.5 * w / math.tan(0.5 * angle_x)
    if fy is None and angle_y is not None:
        fy = 0.5 * h / math.tan(0.5 * angle_y)
    if fx is None and fy is None:
        raise NeuralsurfError(f"{label}: no focal length ('fl_x' or 'camera_angle_x')")
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    if fx <= 0 or fy <= 0:
        raise NeuralsurfError(f"{label}: focal length must be positive, got {fx}, {fy}")
    cx, cy = get("cx", w / 2), get("cy", h / 2)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    dist = np.array([get(k, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")])
    return K, int(round(w)), int(round(h)), dist


def load(path: Path) -> Capture:
    """Load a transforms capture from a folder (or a single ``.json`` file)."""
    if path.is_file():
        files = {"all": path}
        root = path.parent
    elif (path / SPLIT_FILES["train"]).is_file():
        root = path
        files = {s: path / f for s, f in SPLIT_FILES.items() if (path / f).is_file()}
        if "val" in files:  # the test split, when there is no test file
            files.setdefault("test", files.pop("val"))
    else:
        root = path
        files = {"all": path / "transforms.json"}

    names, paths, Ks, c2ws, dists, labels = [], [], [], [], [], []
    splits: dict[str, list[int]] = {}
    sizes: set[tuple[int, int]] = set()
    notes: list[str] = []
    region: Normalization | None = None
    ngp_file: tuple[dict, Path] | None = None
    used: dict[Path, str] = {}  # image -> the frame that uses it
    for split, file in files.items():
        data = _read_json(file)
        region = region or _sphere(data, file)
        start = len(names)
        for i, frame in enumerate(data["frames"]):
            label = f"frame {i} of {file.name}"
            if not isinstance(frame, dict):
                raise NeuralsurfError(f"{where(file)}: {label} is not an object")
            image_path = _resolve_image(root, frame.get("file_path"), f"{file}: {label}")
            if image_path in used:
                raise NeuralsurfError(
                    f"{where(file)}: {label} and {used[image_path]} both use image "
                    f"'{frame.get('file_path')}': every frame needs an image of its own"
                )
            used[image_path] = label
            try:
                m = np.asarray(frame.get("transform_matrix"), dtype=np.float64)
            except (TypeError, ValueError, OverflowError):
                m = np.zeros(0)
            if m.shape == (3, 4):
                m = np.vstack([m, [0, 0, 0, 1]])
            if m.shape != (4, 4):
                raise NeuralsurfError(
                    f"{where(file)}: {label} needs a 4x4 'transform_matrix', got shape {m.shape}"
                )
            _camera_model(frame.get("camera_model", data.get("camera_model")), file, label)
            K, w, h, dist = _intrinsics(data, frame, f"{where(file)}: {label}", image_path)
            sizes.add((w, h))
            name = Path(frame["file_path"]).name  # a non-empty string: _resolve_image checked
            names.append(name if split == "all" else f"{split}/{name}")
            paths.append(image_path)
            Ks.append(K)
            c2ws.append(opengl_to_opencv(m))
            dists.append(dist)
            labels.append(label)
        if split != "all":
            splits[split] = list(range(start, len(names)))
        if "aabb_scale" in data:
            ngp_file = ngp_file or (data, file)
            notes.append(
                f"aabb_scale {data['aabb_scale']}: the scene extends past the region of "
                "interest (unbounded background)"
            )
    if len(sizes) > 1:
        raise NeuralsurfError(
            f"{where(root)}: images of different sizes ({sorted(sizes)}) are not supported"
        )
    ((w, h),) = sizes
    dist = np.stack(dists)
    c2w = np.stack(c2ws)
    if region is None and ngp_file is not None:
        region = _ngp_region(*ngp_file, c2w)
    return Capture(
        format="transforms",
        root=root,
        source=", ".join(f.name for f in files.values()),
        names=names,
        image_paths=paths,
        K=np.stack(Ks),
        c2w=c2w,
        width=w,
        height=h,
        distortion=dist if np.any(dist != 0) else None,
        splits=splits or None,
        frame_labels=labels,
        notes=sorted(set(notes)),
        region=region,
    )


# nerfstudio's camera_model values whose k1..k4, p1, p2 are the radial-tangential (OpenCV)
# distortion that ray generation models; a fisheye's k1..k4 mean something else entirely.
PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "RADIAL", "SIMPLE_RADIAL")


def _camera_model(model, file: Path, label: str) -> None:
    if model is None or model in PINHOLE_MODELS:
        return
    raise NeuralsurfError(
        f"{where(file)}: {label} has camera_model {model!r}, which neuralsurf cannot trace rays "
        f"for (it models {', '.join(PINHOLE_MODELS)}): undistort the images to a pinhole "
        "camera first (e.g. with 'neuralsurf process' on the photos)"
    )


def _sphere(data: dict, file: Path) -> Normalization | None:
    """The bounding sphere in ``sphere_center``/``sphere_radius`` (Neuralangelo's keys, world
    units, as ``neuralsurf process`` writes them), if the file has one."""
    if "sphere_center" not in data and "sphere_radius" not in data:
        return None
    try:
        center = np.asarray(data["sphere_center"], dtype=np.float64)
        radius = float(data["sphere_radius"])
    except KeyError as exc:
        raise NeuralsurfError(
            f"{where(file)}: 'sphere_center' and 'sphere_radius' go together; {exc} is missing"
        ) from None
    except (TypeError, ValueError, OverflowError):
        center, radius = np.zeros(0), float("nan")
    if center.shape != (3,) or not np.all(np.isfinite(center)):
        raise NeuralsurfError(f"{where(file)}: 'sphere_center' must be 3 finite numbers")
    if not np.isfinite(radius) or radius <= 0:
        raise NeuralsurfError(f"{where(file)}: 'sphere_radius' must be a positive number")
    return Normalization.sphere(center, radius, "format", f"sphere_center/radius of {file.name}")


NGP_SCALE, NGP_OFFSET = 0.33, (0.5, 0.5, 0.5)  # instant-NGP's defaults (nerf_loader.h)
NGP_GROWTH = 1.5  # an unbounded instant-NGP scene's sphere grows up to this factor (see below)


def _aabb_scale(data: dict) -> float:
    try:
        return float(data.get("aabb_scale", 1))
    except (TypeError, ValueError):
        return 1.0


def _ngp_region(data: dict, file: Path, c2w: np.ndarray) -> Normalization:
    """instant-NGP's region of interest, for its captures (they carry ``aabb_scale``): the
    unit cube of NGP's frame, ``ngp = scale * world + offset`` with the axes cycled
    (NGP x, y, z = world y, z, x). Its circumscribed sphere, kept clear of the cameras, is the
    normalised frame; beyond it lies the background.

    colmap2nerf.py centres a capture on the point its optical axes meet and scales it so the
    cameras are 4 units away on average, so that this cube holds what the cameras look at.
    The cameras alone (the sphere every view sees whole) give a far smaller sphere: for
    instant-NGP's fox it lay inside the head. Where the scene extends past the cube
    (``aabb_scale`` > 1) what the cameras look at pokes out of it towards them, the way an
    object on a wall does: the meeting point of the axes is on the wall. So the sphere grows
    about the same centre, up to :data:`NGP_GROWTH` times its radius and as far as the
    cameras' clearance allows: the fox's snout lies 1.08 radii out (SfM points of its photos);
    with a sphere of 1.26 radii the validation PSNR at step 4000 of a 15-minute run rose from
    23.5 to 26.2 dB.
    """
    try:
        scale = float(data.get("scale", NGP_SCALE))
        offset = np.asarray(data.get("offset", NGP_OFFSET), dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        scale, offset = float("nan"), np.zeros(0)
    if not (np.isfinite(scale) and scale > 0):
        raise NeuralsurfError(f"{where(file)}: 'scale' must be a positive number")
    if offset.shape != (3,) or not np.all(np.isfinite(offset)):
        raise NeuralsurfError(f"{where(file)}: 'offset' must be 3 finite numbers")
    ngp_center = (0.5 - offset) / scale  # the cube's centre on NGP's axes, in world units
    center = np.array([ngp_center[2], ngp_center[0], ngp_center[1]])
    radius = 0.5 / scale * 3**0.5
    nearest = float(np.linalg.norm(c2w[:, :3, 3] - center, axis=1).min())
    detail = f"instant-NGP unit cube of {file.name} (scale {scale:g}): its circumscribed sphere"
    if _aabb_scale(data) > 1:
        grown = min(NGP_GROWTH * radius, CAMERA_CLEARANCE * nearest)
        if grown > radius:
            detail += f", grown {grown / radius:.2f}x (the scene extends past it)"
            radius = grown
    if radius > CAMERA_CLEARANCE * nearest:
        radius = CAMERA_CLEARANCE * nearest
        detail += f", cut to {CAMERA_CLEARANCE:g} x the nearest camera's distance"
    return Normalization.sphere(center, radius, "format", detail)
