"""COLMAP sparse models: ``cameras``, ``images`` and ``points3D`` as ``.bin`` or ``.txt``.

Layouts found by :func:`detect`: a project folder with ``sparse/0/`` (or ``sparse/``) and
``images/``, or a model folder itself, whose images are in ``images/`` inside it, ``../images``
beside it, or ``../../images`` for ``project/sparse/N``. Binary files are preferred over text
when both are present.

COLMAP poses are world-to-camera (``R`` from the unit quaternion ``qvec = (w, x, y, z)``, then
``t``) in OpenCV axes, so ``c2w = [[R^T, -R^T t], [0, 1]]``. COLMAP's pixel convention (the
centre of the top-left pixel is (0.5, 0.5)) is the one neuralsurf uses, so principal points
are taken as they are. Supported camera models and how their parameters map to ``K`` and the
``(k1, k2, k3, k4, p1, p2)`` distortion vector of :mod:`neuralsurf.data.cameras`:

==============  =========================  ===========================
model           params                     distortion
==============  =========================  ===========================
SIMPLE_PINHOLE  f cx cy                    none
PINHOLE         fx fy cx cy                none
SIMPLE_RADIAL   f cx cy k                  k1 = k
RADIAL          f cx cy k1 k2              k1, k2
OPENCV          fx fy cx cy k1 k2 p1 p2    k1, k2, p1, p2
==============  =========================  ===========================

The format is documented at https://colmap.github.io/format.html.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from neuralsurf.data.scene import Capture
from neuralsurf.errors import NeuralsurfError, where

# Every COLMAP model as (id, name, number of params): binary files need the count to read past
# a camera, and errors should name the model even when neuralsurf cannot use it.
MODELS: tuple[tuple[int, str, int], ...] = (
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
)
MODEL_NAMES = {i: name for i, name, _ in MODELS}
MODEL_IDS = {name: i for i, name, _ in MODELS}
NUM_PARAMS = {name: n for _, name, n in MODELS}
SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
FILES = ("cameras", "images", "points3D")

_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image_id", "<i4"), ("point2d_idx", "<i4")])


@dataclass
class ColmapCamera:
    """One entry of ``cameras.bin``/``.txt``."""

    id: int
    model: str  # COLMAP model name, e.g. "PINHOLE"
    width: int
    height: int
    params: np.ndarray  # (P,) float64 in COLMAP's order for the model


@dataclass
class ColmapImage:
    """One registered image of ``images.bin``/``.txt``: a world-to-camera pose and keypoints."""

    id: int
    qvec: np.ndarray  # (4,) w x y z, rotation world -> camera
    tvec: np.ndarray  # (3,) translation world -> camera
    camera_id: int
    name: str  # path relative to the images folder
    xys: np.ndarray  # (K, 2) float64 keypoint pixel coordinates
    point3d_ids: np.ndarray  # (K,) int64, -1 where the keypoint is not triangulated

    @staticmethod
    def from_c2w(image_id: int, c2w: np.ndarray, camera_id: int, name: str) -> ColmapImage:
        """An image without keypoints from a (4, 4) OpenCV camera-to-world matrix."""
        w2c = np.linalg.inv(np.asarray(c2w, np.float64))
        return ColmapImage(
            id=image_id,
            qvec=rotmat_to_qvec(w2c[:3, :3]),
            tvec=w2c[:3, 3].copy(),
            camera_id=camera_id,
            name=name,
            xys=np.zeros((0, 2)),
            point3d_ids=np.zeros(0, np.int64),
        )

    def c2w(self) -> np.ndarray:
        """(4, 4) camera-to-world, OpenCV axes."""
        r = qvec_to_rotmat(self.qvec)
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self.tvec
        return m


@dataclass
class ColmapPoints:
    """``points3D.bin``/``.txt`` as columns (M points)."""

    ids: np.ndarray  # (M,) int64
    xyz: np.ndarray  # (M, 3) float64
    rgb: np.ndarray  # (M, 3) uint8
    error: np.ndarray  # (M,) float64 reprojection error in pixels
    tracks: list[np.ndarray]  # M arrays (T, 2) int32 of (image_id, point2d_idx)

    @staticmethod
    def empty() -> ColmapPoints:
        return ColmapPoints(
            np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), []
        )


@dataclass
class ColmapModel:
    """A whole sparse model, keyed by COLMAP's ids."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: ColmapPoints


def qvec_to_rotmat(qvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z); the quaternion is normalised first."""
    w, x, y, z = np.asarray(qvec, np.float64) / np.linalg.norm(qvec)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (3, 3)."""
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


# --- finding the model ------------------------------------------------------------------------


def _model_ext(folder: Path) -> str | None:
    """The extension of the cameras and images files in ``folder`` (binary first), or None."""
    for ext in (".bin", ".txt"):
        if all((folder / f"{name}{ext}").is_file() for name in FILES[:2]):
            return ext
    return None


def find_model(path: Path) -> Path | None:
    """The model folder of a project (``sparse/0``, ``sparse``) or ``path`` itself, or None."""
    if not path.is_dir():
        return None
    for folder in (path / "sparse" / "0", path / "sparse", path):
        if _model_ext(folder) is not None:
            return folder
    return None


def detect(path: Path) -> bool:
    return find_model(path) is not None


def _images_dir(path: Path, model_dir: Path) -> Path:
    if model_dir != path:
        candidates = [path / "images"]
    else:
        candidates = [path / "images", path.parent / "images"]
        if path.parent.name == "sparse":
            candidates.append(path.parent.parent / "images")
    found = next((c for c in candidates if c.is_dir()), None)
    if found is None:
        tried = ", ".join(where(c) for c in candidates)
        raise NeuralsurfError(
            f"{where(model_dir)}: no images folder for the COLMAP model (tried {tried}); "
            "pass the folder explicitly"
        )
    return found


# --- reading ----------------------------------------------------------------------------------


class _Bytes:
    """Sequential reads from a binary model file that fail naming the file, not struct.error."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise NeuralsurfError(f"cannot read {where(path)}: {exc}") from None
        self.pos = 0

    def _need(self, size: int, what: str) -> None:
        if self.pos + size > len(self.data):
            raise NeuralsurfError(
                f"{where(self.path)} is truncated or corrupt: {what} needs {size} bytes at "
                f"offset {self.pos} but the file has {len(self.data)}"
            )

    def need_records(self, count: int, min_size: int, what: str) -> None:
        """Reject a record count the rest of the file cannot hold (a garbage count)."""
        self._need(count * min_size, f"{count} {what}")

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        self._need(size, what)
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        self._need(dtype.itemsize * count, what)
        out = np.frombuffer(self.data, dtype, count, self.pos).copy()
        self.pos += dtype.itemsize * count
        return out

    def string(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise NeuralsurfError(
                f"{where(self.path)} is truncated or corrupt: {what} has no terminating NUL"
            )
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise NeuralsurfError(
                f"{where(self.path)} is corrupt: {what} is not valid UTF-8 ({raw[:40]!r})"
            ) from None

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise NeuralsurfError(
                f"{where(self.path)} is corrupt: {len(self.data) - self.pos} unexpected bytes "
                f"after the last record (offset {self.pos})"
            )


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    f = _Bytes(path)
    (n,) = f.unpack("<Q", "the camera count")
    f.need_records(n, struct.calcsize("<iiQQ"), "cameras")
    cameras = {}
    for i in range(n):
        what = f"camera {i + 1} of {n}"
        cam_id, model_id, width, height = f.unpack("<iiQQ", what)
        if model_id not in MODEL_NAMES:
            raise NeuralsurfError(
                f"{where(path)}: camera {cam_id} has unknown model id {model_id} "
                "(corrupt file or a newer COLMAP)"
            )
        model = MODEL_NAMES[model_id]
        params = np.array(f.unpack(f"<{NUM_PARAMS[model]}d", what))
        cameras[cam_id] = ColmapCamera(cam_id, model, width, height, params)
    f.finish()
    return cameras


def _read_images_bin(path: Path) -> dict[int, ColmapImage]:
    f = _Bytes(path)
    (n,) = f.unpack("<Q", "the image count")
    f.need_records(n, struct.calcsize("<i7di") + 9, "images")
    images = {}
    for i in range(n):
        what = f"image {i + 1} of {n}"
        image_id, *pose, camera_id = f.unpack("<i7di", what)
        name = f.string(f"the name of {what}")
        (k,) = f.unpack("<Q", f"the keypoint count of image '{name}'")
        pts = f.array(_POINT2D, k, f"the keypoints of image '{name}'")
        images[image_id] = ColmapImage(
            id=image_id,
            qvec=np.array(pose[:4]),
            tvec=np.array(pose[4:]),
            camera_id=camera_id,
            name=name,
            xys=np.stack([pts["x"], pts["y"]], -1),
            point3d_ids=pts["id"].astype(np.int64),
        )
    f.finish()
    return images


def _read_points_bin(path: Path) -> ColmapPoints:
    f = _Bytes(path)
    (n,) = f.unpack("<Q", "the point count")
    f.need_records(n, struct.calcsize("<Q3d3BdQ"), "points")
    ids, xyz = np.empty(n, np.int64), np.empty((n, 3))
    rgb, err = np.empty((n, 3), np.uint8), np.empty(n)
    tracks = []
    for i in range(n):
        what = f"point {i + 1} of {n}"
        pid, x, y, z, r, g, b, e, t = f.unpack("<Q3d3BdQ", what)
        ids[i], xyz[i], rgb[i], err[i] = pid, (x, y, z), (r, g, b), e
        track = f.array(_TRACK, t, f"the track of {what}")
        tracks.append(np.stack([track["image_id"], track["point2d_idx"]], -1))
    f.finish()
    return ColmapPoints(ids, xyz, rgb, err, tracks)


def _text_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of every line, comments and blank lines included."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise NeuralsurfError(f"cannot read {where(path)}: {exc}") from None
    return list(enumerate(text.splitlines(), start=1))


def _is_record(line: str) -> bool:
    s = line.strip()
    return bool(s) and not s.startswith("#")


def _parse(kind: type, tokens: list[str], path: Path, lineno: int, what: str) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise NeuralsurfError(
            f"{where(path, f'line {lineno}')}: {what} must be numbers, got {' '.join(tokens)!r}"
        ) from None


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cameras = {}
    for lineno, line in _text_lines(path):
        if not _is_record(line):
            continue
        tokens = line.split()
        if len(tokens) < 4:
            raise NeuralsurfError(
                f"{where(path, f'line {lineno}')}: expected 'CAMERA_ID MODEL WIDTH HEIGHT "
                f"PARAMS...', got {line.strip()!r}"
            )
        cam_id, width, height = _parse(
            int, [tokens[0], *tokens[2:4]], path, lineno, "camera id, width and height"
        )
        model = tokens[1]
        params = np.array(_parse(float, tokens[4:], path, lineno, "camera parameters"))
        if model in NUM_PARAMS and len(params) != NUM_PARAMS[model]:
            raise NeuralsurfError(
                f"{where(path, f'line {lineno}')}: camera {cam_id} ({model}) needs "
                f"{NUM_PARAMS[model]} parameters, got {len(params)}"
            )
        cameras[cam_id] = ColmapCamera(cam_id, model, width, height, params)
    return cameras


def _read_images_txt(path: Path) -> dict[int, ColmapImage]:
    lines = _text_lines(path)
    images = {}
    i = 0
    while i < len(lines):
        lineno, line = lines[i]
        i += 1
        if not _is_record(line):
            continue
        tokens = line.split(maxsplit=9)
        if len(tokens) < 10:
            raise NeuralsurfError(
                f"{where(path, f'line {lineno}')}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ "
                f"CAMERA_ID NAME', got {line.strip()!r}"
            )
        image_id, camera_id = _parse(int, [tokens[0], tokens[8]], path, lineno, "ids")
        pose = _parse(float, tokens[1:8], path, lineno, "qvec and tvec")
        # The keypoint line always follows its image line, even when it is empty.
        points_line = lines[i][1] if i < len(lines) else ""
        i += 1
        values = points_line.split()
        if len(values) % 3:
            raise NeuralsurfError(
                f"{where(path, f'line {lineno + 1}')}: keypoints of image '{tokens[9]}' must "
                f"be 'X Y POINT3D_ID' triples, got {len(values)} numbers"
            )
        xy = np.array(_parse(float, values, path, lineno + 1, "keypoints")).reshape(-1, 3)
        ids = np.array(_parse(int, values[2::3], path, lineno + 1, "point ids"), np.int64)
        images[image_id] = ColmapImage(
            id=image_id,
            qvec=np.array(pose[:4]),
            tvec=np.array(pose[4:]),
            camera_id=camera_id,
            name=tokens[9].strip(),
            xys=xy[:, :2],
            point3d_ids=ids,
        )
    return images


def _read_points_txt(path: Path) -> ColmapPoints:
    ids, xyz, rgb, err, tracks = [], [], [], [], []
    for lineno, line in _text_lines(path):
        if not _is_record(line):
            continue
        tokens = line.split()
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise NeuralsurfError(
                f"{where(path, f'line {lineno}')}: expected 'POINT3D_ID X Y Z R G B ERROR "
                f"(IMAGE_ID POINT2D_IDX)...', got {len(tokens)} fields"
            )
        ids.append(_parse(int, tokens[:1], path, lineno, "point id")[0])
        xyz.append(_parse(float, tokens[1:4], path, lineno, "coordinates"))
        rgb.append(_parse(int, tokens[4:7], path, lineno, "colour"))
        err.append(_parse(float, tokens[7:8], path, lineno, "error")[0])
        track = _parse(int, tokens[8:], path, lineno, "track")
        tracks.append(np.array(track, np.int32).reshape(-1, 2))
    if not ids:
        return ColmapPoints.empty()
    return ColmapPoints(
        np.array(ids, np.int64),
        np.array(xyz, np.float64),
        np.array(rgb).clip(0, 255).astype(np.uint8),
        np.array(err, np.float64),
        tracks,
    )


def read_model(folder: Path) -> ColmapModel:
    """Read the model in ``folder`` (binary preferred); points3D may be missing (no points)."""
    ext = _model_ext(folder)
    if ext is None:
        raise NeuralsurfError(
            f"{where(folder)}: no COLMAP model (cameras.bin + images.bin or cameras.txt + "
            "images.txt)"
        )
    binary = ext == ".bin"
    cameras = (_read_cameras_bin if binary else _read_cameras_txt)(folder / f"cameras{ext}")
    images = (_read_images_bin if binary else _read_images_txt)(folder / f"images{ext}")
    points_file = folder / f"points3D{ext}"
    if points_file.is_file():
        points = (_read_points_bin if binary else _read_points_txt)(points_file)
    else:
        points = ColmapPoints.empty()
    return ColmapModel(cameras, images, points)


# --- converting -------------------------------------------------------------------------------


def camera_intrinsics(camera: ColmapCamera, source: str) -> tuple[np.ndarray, np.ndarray]:
    """K (3, 3) and distortion (6,) ``k1 k2 k3 k4 p1 p2`` of a camera (see the module table)."""
    p = [float(v) for v in camera.params]
    p1 = p2 = 0.0
    match camera.model:
        case "SIMPLE_PINHOLE" | "SIMPLE_RADIAL" | "RADIAL":
            fx = fy = p[0]
            cx, cy = p[1:3]
            k1, k2 = (p[3:] + [0.0, 0.0])[:2]
        case "PINHOLE" | "OPENCV":
            fx, fy, cx, cy = p[:4]
            k1, k2, p1, p2 = (p[4:] + [0.0] * 4)[:4]
        case _:
            raise NeuralsurfError(
                f"{where(source)}: camera {camera.id} uses the {camera.model} model, which "
                f"neuralsurf does not support (supported: {', '.join(SUPPORTED)}); "
                "'colmap image_undistorter' turns the images into PINHOLE ones"
            )
    if not np.all(np.isfinite(p)) or fx <= 0 or fy <= 0:
        raise NeuralsurfError(
            f"{where(source)}: camera {camera.id} ({camera.model}) needs finite parameters "
            f"and a positive focal length, got {p}"
        )
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, np.array([k1, k2, 0.0, 0.0, p1, p2])


def _relative(p: Path, root: Path) -> str:
    try:
        return str(p.relative_to(root))
    except ValueError:
        return str(p)


def load(path: Path, images_dir: Path | None = None) -> Capture:
    """Load a COLMAP project folder or model folder; images sorted by name."""
    path = Path(path)
    model_dir = find_model(path)
    if model_dir is None:
        raise NeuralsurfError(
            f"{where(path)}: no COLMAP model (sparse/0/, sparse/ or the folder itself with "
            "cameras.bin + images.bin, or the .txt files)"
        )
    image_root = Path(images_dir) if images_dir is not None else _images_dir(path, model_dir)
    if not image_root.is_dir():
        raise NeuralsurfError(f"{where(image_root)}: the images folder does not exist")
    ext = _model_ext(model_dir)
    cameras_file = _relative(model_dir / f"cameras{ext}", path)
    images_file = _relative(model_dir / f"images{ext}", path)
    model = read_model(model_dir)
    if not model.images:
        raise NeuralsurfError(f"{where(images_file)}: the model has no registered images")

    notes = []
    if model_dir.parent.name == "sparse":
        others = [d for d in model_dir.parent.iterdir() if d != model_dir and _model_ext(d)]
        if others:
            notes.append(
                f"{model_dir.parent.name}/ holds {len(others) + 1} models; using "
                f"{model_dir.name}/ (the others: {', '.join(sorted(d.name for d in others))})"
            )
    if len(model.points.ids) == 0:
        notes.append(f"{where(model_dir)}: the model has no 3D points")

    images = sorted(model.images.values(), key=lambda im: im.name)
    intrinsics: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    Ks, c2ws, dists, paths, labels = [], [], [], [], []
    sizes: dict[tuple[int, int], int] = {}
    for im in images:
        label = f"image '{im.name}' of {Path(images_file).name}"
        cam = model.cameras.get(im.camera_id)
        if cam is None:
            raise NeuralsurfError(
                f"{where(images_file)}: {label} uses camera {im.camera_id}, which "
                f"{cameras_file} does not have"
            )
        if cam.id not in intrinsics:
            intrinsics[cam.id] = camera_intrinsics(cam, cameras_file)
        sizes.setdefault((cam.width, cam.height), cam.id)
        if not np.all(np.isfinite(im.qvec)) or np.linalg.norm(im.qvec) < 1e-12:
            raise NeuralsurfError(
                f"{where(images_file)}: {label} has an invalid rotation qvec {im.qvec.tolist()}"
            )
        image_path = image_root / im.name
        if not image_path.is_file():
            raise NeuralsurfError(f"{label}: no such file {where(image_path)}")
        K, dist = intrinsics[cam.id]
        Ks.append(K)
        dists.append(dist)
        c2ws.append(im.c2w())
        paths.append(image_path)
        labels.append(label)
    if len(sizes) > 1:
        listed = ", ".join(f"{w}x{h} (camera {c})" for (w, h), c in sizes.items())
        raise NeuralsurfError(
            f"{where(cameras_file)}: cameras of different sizes ({listed}) are not supported"
        )
    ((width, height),) = sizes
    dist = np.stack(dists)
    points = model.points.xyz if len(model.points.ids) else None
    return Capture(
        format="colmap",
        root=path,
        source=images_file,
        names=[im.name for im in images],
        image_paths=paths,
        K=np.stack(Ks),
        c2w=np.stack(c2ws),
        width=width,
        height=height,
        distortion=dist if np.any(dist != 0) else None,
        points=points,
        frame_labels=labels,
        notes=notes,
    )


# --- writing ----------------------------------------------------------------------------------


def _floats(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


def write_text_model(folder: Path, model: ColmapModel) -> None:
    """Write ``cameras.txt``, ``images.txt`` and ``points3D.txt`` (exact float round trip)."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:"]
    lines.append("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]")
    for c in model.cameras.values():
        lines.append(f"{c.id} {c.model} {c.width} {c.height} {_floats(c.params)}")
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")

    lines = ["# Image list with two lines of data per image:"]
    lines.append("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME")
    lines.append("#   POINTS2D[] as (X, Y, POINT3D_ID)")
    for im in model.images.values():
        lines.append(f"{im.id} {_floats(im.qvec)} {_floats(im.tvec)} {im.camera_id} {im.name}")
        lines.append(
            " ".join(
                f"{float(x)!r} {float(y)!r} {int(p)}"
                for (x, y), p in zip(im.xys, im.point3d_ids, strict=True)
            )
        )
    (folder / "images.txt").write_text("\n".join(lines) + "\n")

    pts = model.points
    lines = ["# 3D point list with one line of data per point:"]
    lines.append("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)")
    for i in range(len(pts.ids)):
        fields = [str(int(pts.ids[i])), _floats(pts.xyz[i])]
        fields += [str(int(v)) for v in pts.rgb[i]] + [repr(float(pts.error[i]))]
        fields += [str(int(v)) for v in pts.tracks[i].reshape(-1)]
        lines.append(" ".join(fields))
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n")


def write_binary_model(folder: Path, model: ColmapModel) -> None:
    """Write ``cameras.bin``, ``images.bin`` and ``points3D.bin``."""
    folder.mkdir(parents=True, exist_ok=True)
    out = [struct.pack("<Q", len(model.cameras))]
    for c in model.cameras.values():
        if c.model not in MODEL_IDS or len(c.params) != NUM_PARAMS[c.model]:
            raise NeuralsurfError(
                f"camera {c.id}: {c.model} with {len(c.params)} parameters cannot be written"
            )
        out.append(struct.pack("<iiQQ", c.id, MODEL_IDS[c.model], c.width, c.height))
        out.append(np.asarray(c.params, "<f8").tobytes())
    (folder / "cameras.bin").write_bytes(b"".join(out))

    out = [struct.pack("<Q", len(model.images))]
    for im in model.images.values():
        out.append(struct.pack("<i7di", im.id, *im.qvec, *im.tvec, im.camera_id))
        out.append(im.name.encode("utf-8") + b"\0")
        pts = np.empty(len(im.point3d_ids), _POINT2D)
        pts["x"], pts["y"], pts["id"] = im.xys[:, 0], im.xys[:, 1], im.point3d_ids
        out.append(struct.pack("<Q", len(pts)) + pts.tobytes())
    (folder / "images.bin").write_bytes(b"".join(out))

    p = model.points
    out = [struct.pack("<Q", len(p.ids))]
    for i in range(len(p.ids)):
        track = np.asarray(p.tracks[i], "<i4").reshape(-1, 2)
        out.append(struct.pack("<Q3d3BdQ", p.ids[i], *p.xyz[i], *p.rgb[i], p.error[i], len(track)))
        out.append(track.tobytes())
    (folder / "points3D.bin").write_bytes(b"".join(out))
