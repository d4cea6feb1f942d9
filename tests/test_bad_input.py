"""Bad input: one line on stderr that names the file, exit code 2, never a traceback.

Every case goes through ``neuralsurf info`` where info reads the offending file; problems found
only when the pixels are checked go through ``load_scene``. A property-based test feeds random
JSON to the transforms loader: it may only ever raise :class:`NeuralsurfError`.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from builders import make_rig, projection, transforms_frames, write_images, write_rgb
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from PIL import Image

from neuralsurf import NeuralsurfError, load_scene
from neuralsurf.cli import main

RIG = make_rig(n=4)
W, H = RIG.width, RIG.height
INTRINSICS = {"fl_x": 30.0, "fl_y": 32.0, "cx": 11.3, "cy": 9.1}


def frames(n: int = 4) -> list[dict]:
    return transforms_frames(RIG, range(n))


def transforms(root: Path, data=None, file: str = "transforms.json", sizes: bool = False) -> Path:
    """A 4-view transforms capture. Without ``sizes`` the JSON has no w/h, so every image is read
    when the capture is loaded (and ``info`` sees bad image files)."""
    write_images(root, RIG)
    if data is None:
        data = {**INTRINSICS, **({"w": W, "h": H} if sizes else {}), "frames": frames()}
    text = data if isinstance(data, str) else json.dumps(data)
    (root / file).write_text(text)
    return root


def with_frame(change: Callable[[dict], None], sizes: bool = False) -> Callable[[Path], Path]:
    def build(root: Path) -> Path:
        data = {**INTRINSICS, **({"w": W, "h": H} if sizes else {}), "frames": frames()}
        change(data["frames"][2])
        return transforms(root, data)

    return build


def matrix(change: Callable[[np.ndarray], None]) -> Callable[[dict], None]:
    def edit(frame: dict) -> None:
        m = np.asarray(frame["transform_matrix"])
        change(m)
        frame["transform_matrix"] = m.tolist()

    return edit


def neus(root: Path, n_masks: int | None = None, mats: dict | None = None, masks: bool = False):
    for i in range(len(RIG)):
        write_rgb(root / "image" / f"{i:06d}.png", W, H, seed=i)
    cams = {f"world_mat_{i}": projection(RIG.K[i], RIG.c2w[i]) for i in range(len(RIG))}
    cams["scale_mat_0"] = np.eye(4)
    cams.update(mats or {})
    np.savez(root / "cameras_sphere.npz", **cams)
    if masks or n_masks is not None:
        (root / "mask").mkdir()
        for i in range(len(RIG) if n_masks is None else n_masks):
            Image.new("L", (W, H), 255).save(root / "mask" / f"{i:03d}.png")
    return root


def write(path: Path, content: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)


def scale(m: np.ndarray) -> None:
    m[:3, :3] *= 1.5


def reflect(m: np.ndarray) -> None:
    m[:3, 0] *= -1


def nan(m: np.ndarray) -> None:
    m[1, 3] = np.nan


def zero_bottom_row(m: np.ndarray) -> None:
    m[3] = 0


def projective_bottom_row(m: np.ndarray) -> None:
    m[3, 0] = 0.5


def huge_translation(frame: dict) -> None:
    frame["transform_matrix"][0][3] = 10**400  # valid JSON, too large for a float


def empty_test_split(root: Path) -> Path:
    transforms(root, file="transforms_train.json")
    (root / "transforms_test.json").write_text(json.dumps({**INTRINSICS, "frames": []}))
    return root


def no_known_format(root: Path) -> Path:
    write(root / "notes.txt", b"just some notes")
    return root


def missing_image(root: Path) -> Path:
    transforms(root)
    (root / "images" / "002.png").unlink()
    return root


def empty_image(root: Path) -> Path:
    transforms(root)
    write(root / "images" / "002.png", b"")
    return root


def not_an_image(root: Path) -> Path:
    transforms(root)
    write(root / "images" / "002.png", b"this is not a PNG file\n" * 10)
    return root


def truncated_image(root: Path) -> Path:
    transforms(root)
    path = root / "images" / "002.png"
    path.write_bytes(path.read_bytes()[:60])
    return root


def not_utf8(root: Path) -> Path:
    transforms(root)
    write(root / "transforms.json", b'{"frames": ["\xff\xfe"]}')
    return root


def neus_bad(mats: dict, n_masks: int | None = None) -> Callable[[Path], Path]:
    return lambda root: neus(root, n_masks=n_masks, mats=mats)


def neus_corrupt_npz(root: Path) -> Path:
    neus(root)
    write(root / "cameras_sphere.npz", b"PK\x03\x04 not really a zip")
    return root


def neus_no_image_dir(root: Path) -> Path:
    np.savez(root / "cameras_sphere.npz", world_mat_0=np.eye(4))
    return root


def neus_missing_world_mat(root: Path) -> Path:
    neus(root)
    cams = dict(np.load(root / "cameras_sphere.npz"))
    del cams["world_mat_3"]
    np.savez(root / "cameras_sphere.npz", **cams)
    return root


def neus_bad_first_image(root: Path) -> Path:
    neus(root)
    write(root / "image" / "000000.png", b"")
    return root


ROOT = "<the capture folder>"

# (builder, a fragment the message must contain: the offending file, or ROOT for the folder)
CLI_CASES = {
    "missing path": (lambda root: root / "nope", "nope"),
    "no known format": (no_known_format, ROOT),
    "not JSON": (lambda root: transforms(root, '{"frames": [oops'), "transforms.json"),
    "not UTF-8": (not_utf8, "transforms.json"),
    "JSON list at top": (lambda root: transforms(root, [1, 2]), "transforms.json"),
    "no frames": (lambda root: transforms(root, {**INTRINSICS}), "transforms.json"),
    "frames not a list": (lambda root: transforms(root, {"frames": {"a": 1}}), "transforms.json"),
    "frames empty": (
        lambda root: transforms(root, {**INTRINSICS, "frames": []}),
        "transforms.json",
    ),
    "frame not an object": (
        lambda root: transforms(root, {**INTRINSICS, "frames": [1, 2]}),
        "transforms.json",
    ),
    "file_path missing": (with_frame(lambda f: f.pop("file_path")), "transforms.json"),
    "file_path not a string": (with_frame(lambda f: f.update(file_path=7)), "transforms.json"),
    "image missing": (missing_image, "002.png"),
    "image empty": (empty_image, "002.png"),
    "not an image": (not_an_image, "002.png"),
    "truncated image": (truncated_image, "002.png"),
    "no transform_matrix": (with_frame(lambda f: f.pop("transform_matrix")), "transforms.json"),
    "transform_matrix 2x2": (
        with_frame(lambda f: f.update(transform_matrix=[[1, 0], [0, 1]])),
        "transforms.json",
    ),
    "pose with NaN": (with_frame(matrix(nan)), "transforms.json"),
    "rotation not orthonormal": (with_frame(matrix(scale)), "transforms.json"),
    "rotation is a reflection": (with_frame(matrix(reflect)), "transforms.json"),
    "bottom row all zero": (with_frame(matrix(zero_bottom_row)), "transforms.json"),
    "bottom row not 0 0 0 1": (with_frame(matrix(projective_bottom_row)), "transforms.json"),
    "no focal length": (
        lambda root: transforms(root, {"w": W, "h": H, "frames": frames()}),
        "transforms.json",
    ),
    "negative focal length": (
        lambda root: transforms(root, {**INTRINSICS, "fl_x": -3.0, "frames": frames()}),
        "transforms.json",
    ),
    "focal length a string": (
        lambda root: transforms(root, {**INTRINSICS, "fl_x": "30", "frames": frames()}),
        "transforms.json",
    ),
    "images of different sizes": (
        with_frame(lambda f: f.update(w=W + 2, h=H), sizes=True),
        ROOT,
    ),
    "zero frames in the test split": (empty_test_split, "transforms_test.json"),
    # Crashes found by the property test below, kept as plain regressions.
    "camera_angle_x zero": (
        lambda root: transforms(root, {"camera_angle_x": 0, "frames": frames()}),
        "transforms.json",
    ),
    "integer too large for a float": (
        lambda root: transforms(root, {**INTRINSICS, "fl_x": 10**400, "frames": frames()}),
        "transforms.json",
    ),
    "file_path with a NUL byte": (
        with_frame(lambda f: f.update(file_path="images/a\x00b.png")),
        "transforms.json",
    ),
    "file_path too long": (
        with_frame(lambda f: f.update(file_path="a" * 300 + ".png")),
        "transforms.json",
    ),
    "transform_matrix with a huge integer": (
        with_frame(huge_translation),
        "transforms.json",
    ),
    "file_path is the root folder": (
        with_frame(lambda f: f.update(file_path="/")),
        "transforms.json",
    ),
    # NeuS / IDR
    "masks fewer than images": (neus_bad({}, n_masks=2), "mask"),
    "cameras npz corrupt": (neus_corrupt_npz, "cameras_sphere.npz"),
    "no image folder": (neus_no_image_dir, ROOT),
    "world_mat missing": (neus_missing_world_mat, "cameras_sphere.npz"),
    "world_mat with NaN": (
        neus_bad({"world_mat_1": np.full((4, 4), np.nan)}),
        "cameras_sphere.npz",
    ),
    "world_mat singular": (neus_bad({"world_mat_1": np.zeros((4, 4))}), "cameras_sphere.npz"),
    "neus first image empty": (neus_bad_first_image, "000000.png"),
    "world_mat 3x3": (neus_bad({"world_mat_1": np.eye(3)}), "cameras_sphere.npz"),
    "world_mat a scalar": (neus_bad({"world_mat_1": np.float64(3.0)}), "cameras_sphere.npz"),
    "world_mat of strings": (
        neus_bad({"world_mat_1": np.full((4, 4), "a")}),
        "cameras_sphere.npz",
    ),
    "scale_mat 3x3": (neus_bad({"scale_mat_0": np.eye(3)}), "cameras_sphere.npz"),
    "scale_mat singular": (neus_bad({"scale_mat_0": np.zeros((4, 4))}), "cameras_sphere.npz"),
    "scale_mat with NaN": (
        neus_bad({"scale_mat_0": np.diag([np.nan, 1.0, 1.0, 1.0])}),
        "cameras_sphere.npz",
    ),
    "scale_mat not a similarity": (
        neus_bad({"scale_mat_0": np.diag([1.0, 2.0, 3.0, 1.0])}),
        "cameras_sphere.npz",
    ),
}


def assert_one_line_error(capsys, rc: int, fragment: str) -> str:
    out, err = capsys.readouterr()
    assert rc == 2, f"exit code {rc}; stdout: {out!r}; stderr: {err!r}"
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {err!r}"
    assert lines[0].startswith("neuralsurf: "), lines[0]
    assert fragment in lines[0], f"{fragment!r} not named in {lines[0]!r}"
    assert out == ""
    return lines[0]


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_info_rejects_bad_input(tmp_path, capsys, case):
    build, fragment = CLI_CASES[case]
    root = tmp_path / "case"
    root.mkdir()
    path = build(root)
    fragment = f"'{root}'" if fragment == ROOT else fragment
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rc = main(["info", str(path)])
    assert_one_line_error(capsys, rc, fragment)


@pytest.mark.parametrize(
    "argv",
    [["--downscale", "0"], ["--holdout-every", "0"], ["--center", "0", "0", "0", "--radius", "-1"]],
)
def test_info_rejects_bad_options(tmp_path, capsys, argv):
    root = transforms(tmp_path / "case", sizes=True)
    assert_one_line_error(capsys, main(["info", str(root), *argv]), "")


def test_info_on_a_train_only_capture(tmp_path, capsys):
    """A NeRF-synthetic folder with only transforms_train.json is a valid capture to describe."""
    root = transforms(tmp_path / "case", file="transforms_train.json", sizes=True)
    rc = main(["info", str(root)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "4 train" in out


def test_info_survives_a_degenerate_sphere(tmp_path, capsys):
    """Principal point a hair from the border: the axes' meeting point is on the frustum edge
    (a sphere of radius ~1e-301 would overflow the normalised cameras), so no camera sees it
    and the sphere falls back to half the nearest camera's distance."""
    data = {"camera_angle_x": 0.9, "cx": 1e-300, "frames": frames(1)}
    root = transforms(tmp_path / "case", data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rc = main(["info", str(root)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "no camera sees the axes' meeting point" in out and "radius 2 (world units)" in out


# --- errors found only when the pixels are read (info loads with check_images=False) --------


def wrong_size(root: Path) -> Path:
    transforms(root, sizes=True)
    write_rgb(root / "images" / "002.png", W + 4, H, seed=2)
    return root


def missing_with_sizes(root: Path) -> Path:
    transforms(root, sizes=True)
    (root / "images" / "001.png").unlink()
    return root


def neus_mask_wrong_size(root: Path) -> Path:
    neus(root, masks=True)
    Image.new("L", (W, H + 2), 255).save(root / "mask" / "001.png")
    return root


def neus_image_wrong_size(root: Path) -> Path:
    neus(root)
    write_rgb(root / "image" / "000002.png", W, H - 2, seed=2)
    return root


def neus_mask_not_an_image(root: Path) -> Path:
    neus(root, masks=True)
    write(root / "mask" / "003.png", b"nope")
    return root


LOAD_CASES = {
    "image of a different size than w, h": (wrong_size, "002.png"),
    "image missing (w, h given)": (missing_with_sizes, "001.png"),
    "neus mask of a different size": (neus_mask_wrong_size, "001.png"),
    "neus image of a different size": (neus_image_wrong_size, "000002.png"),
    "neus mask not an image": (neus_mask_not_an_image, "003.png"),
}


@pytest.mark.parametrize("case", list(LOAD_CASES))
def test_load_scene_rejects_bad_pixels(tmp_path, case):
    build, fragment = LOAD_CASES[case]
    root = build(tmp_path / "case")
    with pytest.raises(NeuralsurfError) as info:
        load_scene(root, split="all")
    message = str(info.value)
    assert fragment in message and "\n" not in message


def test_streaming_scene_names_the_bad_image_when_read(tmp_path):
    root = wrong_size(tmp_path / "case")
    scene = load_scene(root, split="all", streaming=True)
    scene.image(0)
    with pytest.raises(NeuralsurfError, match="002.png"):
        scene.image(2)


# --- property-based: random JSON never escapes as anything but NeuralsurfError --------------

JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
EDGES = [0, -1, 0.5, 1e-300, 1e308, 10**400, -(10**30), float("nan"), float("inf"), "", "1"]
VALUE = st.sampled_from(EDGES) | st.integers() | st.floats() | JSON
FILE_PATH = (
    st.sampled_from(["images/000.png", "images/000", "images/nope.png", "images", ".", "/", ""])
    | st.text(max_size=12)
    | VALUE
)
VALID_FRAME = frames(1)[0]


def perturbed(matrix: list, index: int, value) -> list:
    out = [list(row) for row in matrix]
    out[index // 4][index % 4] = value
    return out


MATRIX = st.one_of(
    st.just(VALID_FRAME["transform_matrix"]),
    st.builds(perturbed, st.just(VALID_FRAME["transform_matrix"]), st.integers(0, 15), VALUE),
    st.lists(st.lists(st.floats(-10, 10) | VALUE, min_size=4, max_size=4), min_size=3, max_size=5),
    VALUE,
)
FRAME_VALUES = {
    "file_path": FILE_PATH,
    "transform_matrix": MATRIX,
    **{k: VALUE for k in ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "p2", "camera_angle_x")},
}
TOP_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "k1", "k4")
BASES = [
    {**INTRINSICS, "w": W, "h": H},
    {"camera_angle_x": 0.9},
    {"camera_angle_x": 0.9, "camera_angle_y": 0.8, "w": W, "h": H},
]


def changed(draw, base: dict, values: dict) -> dict:
    """``base`` with up to two keys replaced by random values or removed."""
    out = dict(base)
    for key in draw(st.lists(st.sampled_from(sorted(values)), max_size=2, unique=True)):
        if draw(st.booleans()):
            out[key] = draw(values[key])
        else:
            out.pop(key, None)
    return out


@st.composite
def transforms_json(draw):
    """Mostly near-valid input (a key or two changed), so examples get past the first checks."""
    kind = draw(st.sampled_from(["near"] * 8 + ["random frames", "random"]))
    if kind == "random":
        return draw(JSON)
    if kind == "random frames":
        return {**BASES[0], "frames": draw(JSON)}
    top = changed(draw, draw(st.sampled_from(BASES)), {k: VALUE for k in TOP_KEYS})
    top["frames"] = [
        changed(draw, VALID_FRAME, FRAME_VALUES)
        if draw(st.sampled_from([True] * 5 + [False]))
        else draw(JSON)
        for _ in range(draw(st.integers(1, 3)))
    ]
    return top


@settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    database=None,
)
@given(data=transforms_json())
# Crashes the fuzzer found (kept so they fail deterministically until fixed).
@example(data={"camera_angle_x": 0, "frames": [VALID_FRAME]})
@example(data={"camera_angle_x": 0.9, "camera_angle_y": 0.0, "frames": [VALID_FRAME]})
@example(data={**BASES[0], "k1": 10**400, "frames": [VALID_FRAME]})
@example(data={**BASES[0], "frames": [{**VALID_FRAME, "file_path": "images/\x00.png"}]})
@example(data={**BASES[0], "frames": [{**VALID_FRAME, "file_path": "/"}]})
@example(data={**BASES[0], "frames": [{**VALID_FRAME, "file_path": "x" * 300}]})
@example(
    data={
        **BASES[0],
        "frames": [
            {**VALID_FRAME, "transform_matrix": VALID_FRAME["transform_matrix"][:3] + [[0] * 4]}
        ],
    }
)
def test_random_transforms_json_only_raises_neuralsurf_error(tmp_path_factory, data):
    root = tmp_path_factory.mktemp("fuzz")
    write_rgb(root / "images" / "000.png", W, H)
    (root / "transforms.json").write_text(json.dumps(data))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            load_scene(root, split="all")
        except NeuralsurfError:
            pass
        assert main(["info", str(root)]) in (0, 2)
