"""A catalogue of bad inputs for every command: one line on stderr, exit code 2, nothing left.

Each case builds its bad input in a fresh folder, runs the command in-process and checks that
the one line ``neuralsurf: ...`` names the file and the problem, and that no file or folder
was created, changed or removed anywhere the command could write (the case's folder and the
shared trained run). ``tests/test_bad_input.py`` has the loader-level cases that go through
``info``; these go through the other commands, where the same mistakes surface elsewhere.
"""

from __future__ import annotations

import json
import shutil
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from builders import (
    TINY_SCENE,
    call,
    make_rig,
    projection,
    snapshot,
    sphere_mesh,
    train_tiny,
    write_rgb,
    write_transforms_capture,
)
from PIL import Image

from neuralsurf.cli import COMMANDS
from neuralsurf.mesh import save_mesh

RIG = make_rig(n=4)
W, H = RIG.width, RIG.height
INTRINSICS = {"fl_x": 30.0, "fl_y": 32.0, "cx": 11.3, "cy": 9.1, "w": W, "h": H}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    return train_tiny(tmp_path_factory.mktemp("trained"))


# -- builders of bad input: (case folder, trained run) -> argv ------------------------------


def capture(root: Path, file: str = "transforms.json", n: int = 4, **top) -> Path:
    """A valid 4-view transforms capture (w, h given, so only fit reads the pixels)."""
    return write_transforms_capture(root, RIG, intrinsics={**INTRINSICS, **top}, n=n, file=file)


def edit_json(path: Path, change: Callable[[dict], None]) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def edit_pose(change: Callable[[np.ndarray], None]) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        m = np.asarray(data["frames"][2]["transform_matrix"])
        change(m)
        data["frames"][2]["transform_matrix"] = m.tolist()

    return edit


def fit(tmp: Path, data: Path | str, *extra: str) -> list[str]:
    return ["fit", str(data), "-o", str(tmp / "run"), "--quiet", "--iterations", "2", *extra]


def fit_on(make: Callable[[Path], Path], *extra: str) -> Callable[[Path, Path], list[str]]:
    return lambda tmp, _run: fit(tmp, make(tmp / "capture"), *extra)


def truncated_json(root: Path) -> Path:
    capture(root)
    text = (root / "transforms.json").read_text()
    (root / "transforms.json").write_text(text[: len(text) // 2])
    return root


def corrupt_image(root: Path) -> Path:
    capture(root)
    (root / "images" / "002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    return root


def truncated_image(root: Path) -> Path:
    capture(root)
    path = root / "images" / "002.png"
    path.write_bytes(path.read_bytes()[:80])
    return root


def wrong_size_image(root: Path) -> Path:
    capture(root)
    write_rgb(root / "images" / "002.png", W + 4, H, seed=2)
    return root


def nan_pose(root: Path) -> Path:
    capture(root)
    edit_json(root / "transforms.json", edit_pose(lambda m: m.__setitem__((0, 3), np.nan)))
    return root


def sheared_pose(root: Path) -> Path:
    capture(root)
    edit_json(root / "transforms.json", edit_pose(lambda m: m.__setitem__((0, 1), 0.7)))
    return root


def empty_train_split(root: Path) -> Path:
    capture(root, file="transforms_test.json")
    (root / "transforms_train.json").write_text(json.dumps({**INTRINSICS, "frames": []}))
    return root


def neus(root: Path, n_masks: int, mask_size: tuple[int, int] = (W, H)) -> Path:
    for i in range(len(RIG)):
        write_rgb(root / "image" / f"{i:06d}.png", W, H, seed=i)
    cams = {f"world_mat_{i}": projection(RIG.K[i], RIG.c2w[i]) for i in range(len(RIG))}
    np.savez(root / "cameras_sphere.npz", scale_mat_0=np.eye(4), **cams)
    (root / "mask").mkdir()
    for i in range(n_masks):
        size = mask_size if i == 1 else (W, H)
        Image.new("L", size, 255).save(root / "mask" / f"{i:03d}.png")
    return root


def output_is_a_file(tmp: Path, _run: Path) -> list[str]:
    (tmp / "taken").write_text("not a folder")
    return ["fit", TINY_SCENE, "-o", str(tmp / "taken"), "--quiet"]


def copy_run(tmp: Path, run: Path) -> Path:
    return Path(shutil.copytree(run, tmp / "run"))


def edit_checkpoint(tmp: Path, run: Path, change: Callable[[dict], object]) -> Path:
    copy = copy_run(tmp, run)
    state = torch.load(copy / "checkpoint.pt", weights_only=False)
    change(state)
    torch.save(state, copy / "checkpoint.pt")
    return copy


def with_run(
    make: Callable[[Path, Path], Path], command: str, *extra: str
) -> Callable[[Path, Path], list[str]]:
    return lambda tmp, run: [command, str(make(tmp, run)), *extra]


def no_checkpoint(tmp: Path, run: Path) -> Path:
    copy = copy_run(tmp, run)
    (copy / "checkpoint.pt").unlink()
    return copy


def garbage_checkpoint(tmp: Path, run: Path) -> Path:
    copy = copy_run(tmp, run)
    (copy / "checkpoint.pt").write_bytes(b"\x00garbage" * 100)
    return copy


def truncated_checkpoint(tmp: Path, run: Path) -> Path:
    copy = copy_run(tmp, run)
    data = (copy / "checkpoint.pt").read_bytes()
    (copy / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    return copy


def more_levels(state: dict) -> None:
    state["config"]["model"]["sdf"]["grid"]["levels"] += 2


def unknown_setting(state: dict) -> None:
    state["config"]["model"]["sdf"]["grid"]["wavelets"] = True


def negative_fault_factor(state: dict) -> None:
    state["config"]["fault_lr_factor"] = -3.0


def moved_capture(state: dict) -> None:
    state["data"]["path"] = "/nonexistent/capture"


def not_a_checkpoint(tmp: Path, run: Path) -> list[str]:
    torch.save([1, 2, 3], tmp / "other.pt")
    return ["mesh", str(run), "--checkpoint", str(tmp / "other.pt"), "-o", str(tmp / "m.ply")]


def mesh(*extra: str) -> Callable[[Path, Path], list[str]]:
    return lambda tmp, run: ["mesh", str(run), "-o", str(tmp / "out.ply"), *extra]


def render(*extra: str) -> Callable[[Path, Path], list[str]]:
    return lambda tmp, run: ["render", str(run), "-o", str(tmp / "render"), *extra]


def train_only_capture(tmp: Path, run: Path) -> Path:
    folder = capture(tmp / "capture", file="transforms_train.json")
    return edit_checkpoint(tmp, run, lambda s: s["data"].update(path=str(folder)))


def render_into_a_file(tmp: Path, run: Path) -> list[str]:
    (tmp / "taken").write_text("not a folder")
    return ["render", str(run), "-o", str(tmp / "taken"), "--max-views", "1"]


def write_file(tmp: Path, name: str, content: bytes | str) -> Path:
    path = tmp / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def ascii_ply(vertices: str, faces: str, n_vertices: int, n_faces: int) -> str:
    return (
        "ply\nformat ascii 1.0\n"
        f"element vertex {n_vertices}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
        f"{vertices}{faces}"
    )


TRIANGLE = "0 0 0\n1 0 0\n0 1 0\n"


def evaluate(
    make_pred: Callable[[Path], Path] | None = None,
    make_gt: Callable[[Path], Path] | None = None,
    *extra: str,
) -> Callable[[Path, Path], list[str]]:
    def build(tmp: Path, run: Path) -> list[str]:
        pred = make_pred(tmp) if make_pred else run / "mesh.ply"
        gt = make_gt(tmp) if make_gt else run / "mesh.ply"
        return ["eval", str(pred), "--gt", str(gt), "--samples", "500", *extra]

    return build


def text_ply(tmp: Path) -> Path:
    return write_file(tmp, "notes.ply", "these are my notes, not a mesh\n")


def truncated_ply(tmp: Path) -> Path:
    save_mesh(sphere_mesh(), tmp / "cut.ply")
    data = (tmp / "cut.ply").read_bytes()
    return write_file(tmp, "cut.ply", data[: len(data) // 2])


def image_as_gt(tmp: Path) -> Path:
    write_rgb(tmp / "gt.png", 8, 8)
    return tmp / "gt.png"


def point_cloud(tmp: Path) -> Path:
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(50, 3))).export(tmp / "points.ply")
    return tmp / "points.ply"


def zero_faces(tmp: Path) -> Path:
    return write_file(tmp, "empty.ply", ascii_ply("", "", 0, 0))


def nan_vertex(tmp: Path) -> Path:
    return write_file(tmp, "nan.ply", ascii_ply("0 0 0\nnan 0 0\n0 1 0\n", "3 0 1 2\n", 3, 1))


def bad_face_index(tmp: Path) -> Path:
    return write_file(tmp, "badface.ply", ascii_ply(TRIANGLE, "3 0 1 7\n", 3, 1))


def run_without_mesh(tmp: Path, run: Path) -> list[str]:
    copy = copy_run(tmp, run)
    (copy / "mesh.ply").unlink()
    return ["eval", str(copy), "--gt", str(run / "mesh.ply")]


def two_photos(tmp: Path, _run: Path) -> list[str]:
    for i in range(2):
        write_rgb(tmp / "photos" / f"{i}.png", 40, 30, seed=i)
    return ["process", str(tmp / "photos"), "-o", str(tmp / "capture"), "--quiet"]


def process_into(tmp: Path, output: str) -> list[str]:
    """process with --overwrite into the photos, their parent, or a folder of the user's."""
    for i in range(3):
        write_rgb(tmp / "photos" / f"{i}.png", 40, 30, seed=i)
    (tmp / "mine").mkdir()
    (tmp / "mine" / "notes.txt").write_text("mine")
    return ["process", str(tmp / "photos"), "-o", str(tmp / output), "--overwrite", "--quiet"]


def broken_video(tmp: Path, _run: Path) -> list[str]:
    write_file(tmp, "clip.mp4", b"\x00\x00\x00\x18ftypmp42" + b"not a video" * 100)
    return ["process", str(tmp / "clip.mp4"), "-o", str(tmp / "capture"), "--quiet"]


@dataclass
class Case:
    build: Callable[[Path, Path], list[str]]
    expect: tuple[str, ...]
    """Fragments the error line must contain; ``{tmp}`` is the case folder, ``{run}`` the
    trained run."""


CASES: dict[str, Case] = {
    # -- info ---------------------------------------------------------------------------------
    "info: unknown synthetic scene": Case(
        lambda tmp, run: ["info", "synthetic:teapot"], ("'teapot'", "unknown synthetic scene")
    ),
    "info: truncated transforms.json": Case(
        lambda tmp, run: ["info", str(truncated_json(tmp / "capture"))],
        ("transforms.json", "is not valid JSON"),
    ),
    "info: absurd downscale": Case(
        lambda tmp, run: ["info", str(capture(tmp / "capture")), "--downscale", "1000"],
        ("--downscale 1000", "24x18"),
    ),
    # -- process ------------------------------------------------------------------------------
    "process: fewer than 3 photos": Case(two_photos, ("photos", "2 image(s)", "at least 3")),
    "process: a video that does not decode": Case(
        broken_video, ("clip.mp4", "cannot decode the video")
    ),
    "process: output is the photos": Case(
        lambda tmp, run: process_into(tmp, "photos"), ("photos", "is the input")
    ),
    "process: output is the photos' parent": Case(
        lambda tmp, run: process_into(tmp, "."), ("contains the input",)
    ),
    "process: --overwrite of a folder process did not write": Case(
        lambda tmp, run: process_into(tmp, "mine"), ("mine", ".neuralsurf-capture")
    ),
    "process: missing folder": Case(
        lambda tmp, run: ["process", str(tmp / "nope"), "-o", str(tmp / "capture")],
        ("nope", "does not exist"),
    ),
    # -- fit: the pixels and poses are read in full -------------------------------------------
    "fit: corrupt image": Case(fit_on(corrupt_image), ("002.png", "not a readable image")),
    "fit: truncated image": Case(fit_on(truncated_image), ("002.png", "not a readable image")),
    "fit: image of the wrong size": Case(fit_on(wrong_size_image), ("002.png", "28x18")),
    "fit: NaN in a pose": Case(fit_on(nan_pose), ("transforms.json", "NaN")),
    "fit: non-rigid pose": Case(fit_on(sheared_pose), ("transforms.json", "rotation")),
    "fit: empty train split": Case(
        fit_on(empty_train_split), ("transforms_train.json", "'frames' is empty")
    ),
    "fit: fewer masks than images": Case(
        fit_on(lambda root: neus(root, n_masks=2)), ("mask", "2 masks for 4 images")
    ),
    "fit: mask of the wrong size": Case(
        fit_on(lambda root: neus(root, n_masks=4, mask_size=(W, H + 2))), ("001.png", "24x20")
    ),
    "fit: unknown preset": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--preset", "neuralangelo-huge"),
        ("--preset", "invalid choice: 'neuralangelo-huge'"),
    ),
    "fit: zero downscale": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--downscale", "0"), ("downscale", "got 0")
    ),
    "fit: absurd downscale": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--downscale", "64"), ("--downscale 64", "16x16")
    ),
    "fit: missing capture": Case(
        lambda tmp, run: fit(tmp, tmp / "nowhere"), ("nowhere", "does not exist")
    ),
    "fit: resume without a checkpoint": Case(
        lambda tmp, run: ["fit", "--resume", "-o", str(tmp / "empty"), "--quiet"],
        ("empty", "no checkpoint"),
    ),
    "fit: output is a file": Case(output_is_a_file, ("taken", "is a file")),
    "fit: no samples per ray": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "sampling.coarse=0"),
        ("sampling.coarse", "in [1, 1024], got 0"),
    ),
    "fit: negative rays per step": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "rays_per_step=-4"),
        ("rays_per_step", "got -4"),
    ),
    "fit: NaN sphere centre": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--center", "nan", "0", "0"), ("--center", "finite")
    ),
    "fit: infinite radius": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--radius", "inf"), ("--radius", "inf")
    ),
    "fit: NaN minutes": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--minutes", "nan"), ("--minutes", "nan")
    ),
    "fit: zero iterations": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--iterations", "0"), ("--iterations", "got 0")
    ),
    "fit: image width 0 in transforms.json": Case(
        fit_on(lambda root: capture(root, w=0)), ("transforms.json", "'w'", "got 0")
    ),
    "fit: negative image height in transforms.json": Case(
        fit_on(lambda root: capture(root, h=-3)), ("transforms.json", "'h'", "got -3")
    ),
    "fit: two frames with one image": Case(
        fit_on(
            lambda root: (
                edit_json(
                    capture(root) / "transforms.json",
                    lambda d: d["frames"][2].update(file_path=d["frames"][1]["file_path"]),
                )
                or root
            )
        ),
        ("transforms.json", "frame 2", "frame 1", "both use image"),
    ),
    "fit: a fisheye transforms.json": Case(
        fit_on(lambda root: capture(root, camera_model="OPENCV_FISHEYE", k1=0.1, k2=0.01)),
        ("transforms.json", "OPENCV_FISHEYE", "undistort"),
    ),
    "fit: a 2^40 hash table": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "model.sdf.grid.log2_table=40"),
        ("model.sdf.grid.log2_table", "got 40"),
    ),
    "fit: a hash table larger than memory": Case(
        lambda tmp, run: fit(
            tmp,
            TINY_SCENE,
            *("--set", "model.sdf.grid.log2_table=24", "--set", "model.sdf.grid.features=16"),
            *("--set", "model.sdf.grid.levels=32"),
        ),
        ("model.sdf.grid", "GiB"),
    ),
    "fit: a colour hash table larger than memory": Case(
        lambda tmp, run: fit(
            tmp,
            TINY_SCENE,
            *("--set", "model.color.encoding=hashgrid", "--set", "model.color.grid.levels=32"),
            *("--set", "model.color.grid.log2_table=24", "--set", "model.color.grid.features=16"),
            *("--set", "model.color.grid_cap=0"),  # every level, whatever the scene's pixels
        ),
        ("model.color.grid", "GiB"),
    ),
    "fit: C++ grid with analytical gradients": Case(
        lambda tmp, run: fit(
            tmp,
            TINY_SCENE,
            *("--set", "model.sdf.grid.backend=cpp", "--set", "schedule.gradient=analytical"),
        ),
        ("model.sdf.grid.backend", "analytical"),
    ),
    "fit: validation downscale beyond the image": Case(
        lambda tmp, run: fit(
            tmp, TINY_SCENE, "--set", "val_every=1", "--set", "val_downscale=1000"
        ),
        ("val_downscale", "1000", "16x16"),
    ),
    "fit: a mask loss on a capture without masks": Case(
        fit_on(capture, "--set", "schedule.mask_weight=0.1"),
        ("schedule.mask_weight", "no masks", "capture"),
    ),
    "fit: absurd mesh resolution": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "mesh_resolution=100000"),
        ("mesh_resolution", "got 100000"),
    ),
    "fit: absurd mesh block": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "mesh_block=5000"),
        ("mesh_block", "got 5000"),
    ),
    "fit: negative fault learning-rate factor": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "fault_lr_factor=-3"),
        ("fault_lr_factor", "got -3"),
    ),
    "fit: negative eikonal weight": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "schedule.eikonal_weight=-1"),
        ("schedule.eikonal_weight", "got -1"),
    ),
    "fit: zero hash levels": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "model.sdf.grid.levels=0"),
        ("model.sdf.grid.levels", "got 0"),
    ),
    "fit: an error fade of one fraction": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "error_fade=[0.5]"),
        ("error_fade", "two epochs", "[0.5]"),
    ),
    "fit: an error fade that ends before it starts": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "error_fade=[0.8,0.3]"),
        ("error_fade", "start <= end", "[0.8, 0.3]"),
    ),
    "fit: NaN learning rate": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "schedule.lr=NaN"),
        ("schedule.lr", "finite", "nan"),
    ),
    "fit: explore fraction above one": Case(
        lambda tmp, run: fit(tmp, TINY_SCENE, "--set", "sampling.occupancy_explore=2"),
        ("sampling.occupancy_explore", "got 2"),
    ),
    "fit: --resume of a checkpoint with a setting out of its range": Case(
        lambda tmp, run: [
            "fit",
            "--resume",
            "-o",
            str(edit_checkpoint(tmp, run, negative_fault_factor)),
            "--quiet",
        ],
        ("checkpoint.pt", "fault_lr_factor", "got -3"),
    ),
    "fit: --resume with --preset": Case(
        lambda tmp, run: ["fit", "--resume", "-o", str(copy_run(tmp, run)), "--preset", "ng"],
        ("--resume", "--preset"),
    ),
    # -- demo ---------------------------------------------------------------------------------
    "demo: zero iterations": Case(
        lambda tmp, run: ["demo", "-o", str(tmp / "demo"), "--iterations", "0"],
        ("--iterations", "got 0"),
    ),
    "demo: negative minutes": Case(
        lambda tmp, run: ["demo", "-o", str(tmp / "demo"), "--minutes", "-1"],
        ("--minutes", "got -1"),
    ),
    "demo: output is a file": Case(
        lambda tmp, run: [
            "demo",
            "-o",
            str(write_file(tmp, "taken", "not a folder")),
            "--iterations",
            "2",
        ],
        ("taken", "is a file"),
    ),
    "demo: bad setting": Case(
        lambda tmp, run: ["demo", "-o", str(tmp / "demo"), "--set", "rays_per_step=0"],
        ("rays_per_step", "got 0"),
    ),
    # -- mesh ---------------------------------------------------------------------------------
    "mesh: missing run folder": Case(
        lambda tmp, run: ["mesh", str(tmp / "nope")], ("nope", "not a run folder")
    ),
    "mesh: run without a checkpoint": Case(
        with_run(no_checkpoint, "mesh"), ("checkpoint.pt", "no checkpoint")
    ),
    "mesh: corrupt checkpoint": Case(
        with_run(garbage_checkpoint, "mesh"), ("checkpoint.pt", "cannot read checkpoint")
    ),
    "mesh: truncated checkpoint": Case(
        with_run(truncated_checkpoint, "mesh"), ("checkpoint.pt", "cannot read checkpoint")
    ),
    "mesh: checkpoint from an incompatible config": Case(
        with_run(lambda tmp, run: edit_checkpoint(tmp, run, more_levels), "mesh"),
        ("checkpoint.pt", "does not match its config", "size mismatch"),
    ),
    "mesh: checkpoint with an unknown setting": Case(
        with_run(lambda tmp, run: edit_checkpoint(tmp, run, unknown_setting), "mesh"),
        ("checkpoint.pt", "cannot use", "model.sdf.grid.wavelets"),
    ),
    "mesh: checkpoint with a setting out of its range": Case(
        with_run(lambda tmp, run: edit_checkpoint(tmp, run, negative_fault_factor), "mesh"),
        ("checkpoint.pt", "fault_lr_factor", "got -3"),
    ),
    "mesh: --checkpoint that is not one": Case(
        not_a_checkpoint, ("other.pt", "not a neuralsurf checkpoint")
    ),
    "mesh: negative resolution": Case(mesh("--resolution", "-5"), ("--resolution", "got -5")),
    "mesh: zero resolution": Case(mesh("--resolution", "0"), ("--resolution", "got 0")),
    "mesh: absurd resolution": Case(mesh("--resolution", "100000"), ("--resolution", "got 100000")),
    "mesh: resolution not a number": Case(
        mesh("--resolution", "high"), ("--resolution", "invalid int value: 'high'")
    ),
    "mesh: zero block": Case(mesh("--block", "0"), ("--block", "got 0")),
    "mesh: unknown output format": Case(
        lambda tmp, run: ["mesh", str(run), "-o", str(tmp / "out.xyz")], ("out.xyz", "must end")
    ),
    # -- eval ---------------------------------------------------------------------------------
    "eval: a mesh file that is not a mesh": Case(
        evaluate(text_ply), ("notes.ply", "cannot read mesh")
    ),
    "eval: truncated mesh": Case(evaluate(truncated_ply), ("cut.ply", "cannot read mesh")),
    "eval: an image as GT": Case(evaluate(None, image_as_gt), ("gt.png", "unknown format")),
    "eval: point cloud as the predicted mesh": Case(
        evaluate(point_cloud), ("points.ply", "has no faces", "point cloud")
    ),
    "eval: zero-face mesh": Case(evaluate(zero_faces), ("empty.ply", "no geometry")),
    "eval: NaN vertex": Case(evaluate(nan_vertex), ("nan.ply", "NaN")),
    "eval: zero-area mesh": Case(
        evaluate(
            lambda tmp: write_file(
                tmp, "flat.ply", ascii_ply("0 0 0\n0 0 0\n0 0 0\n", "3 0 1 2\n", 3, 1)
            )
        ),
        ("flat.ply", "zero surface area"),
    ),
    "eval: NaN max-dist": Case(evaluate(None, None, "--max-dist", "nan"), ("--max-dist", "nan")),
    "eval: NaN tau": Case(evaluate(None, None, "--tau", "nan"), ("--tau", "nan")),
    "eval: face index out of range": Case(
        evaluate(bad_face_index), ("badface.ply", "face indices")
    ),
    "eval: missing GT": Case(
        evaluate(None, lambda tmp: tmp / "gt.ply"), ("gt.ply", "does not exist")
    ),
    "eval: run folder without mesh.ply": Case(run_without_mesh, ("mesh.ply", "does not exist")),
    "eval: negative tau": Case(evaluate(None, None, "--tau", "-1"), ("--tau", "got -1")),
    "eval: zero samples": Case(evaluate(None, None, "--samples", "0"), ("--samples", "got 0")),
    "eval: --images of a mesh file": Case(
        lambda tmp, run: ["eval", str(run / "mesh.ply"), "--images"],
        ("mesh.ply", "needs a run folder"),
    ),
    "eval: --cull with a missing capture": Case(
        evaluate(None, None, "--cull", "/nonexistent/capture"), ("capture", "does not exist")
    ),
    # -- render -------------------------------------------------------------------------------
    "render: missing run folder": Case(
        lambda tmp, run: ["render", str(tmp / "nope")], ("nope", "not a run folder")
    ),
    "render: unknown output": Case(render("--what", "rgb,albedo"), ("--what", "rgb,albedo")),
    "render: zero downscale": Case(render("--downscale", "0"), ("--downscale", "got 0")),
    "render: absurd downscale": Case(render("--downscale", "100"), ("--downscale 100", "16x16")),
    "render: zero orbit views": Case(render("--orbit", "0"), ("--orbit", "got 0")),
    "render: the run's capture moved": Case(
        with_run(lambda tmp, run: edit_checkpoint(tmp, run, moved_capture), "render"),
        ("/nonexistent/capture", "does not exist"),
    ),
    "render: empty test split": Case(
        with_run(train_only_capture, "render", "--split", "test"), ("capture", "'test'")
    ),
    "render: output is a file": Case(render_into_a_file, ("taken", "is a file")),
}


def test_every_command_of_the_cli_has_bad_input_cases():
    """A command added to ``neuralsurf`` gets its cases here (``view``'s are in test_viewer.py:
    they need a server)."""
    commands = {module.__name__.rpartition(".")[2] for module in COMMANDS} - {"view"}
    assert commands <= {name.split(":")[0] for name in CASES}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input(tmp_path, capsys, trained, case):
    spec = CASES[case]
    tmp = tmp_path / "case"
    tmp.mkdir()
    argv = spec.build(tmp, trained)
    before = snapshot(tmp_path, trained)
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rc = call(argv)
    out, err = capsys.readouterr()
    assert rc == 2, f"exit code {rc}; stdout: {out!r}; stderr: {err!r}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {err!r}"
    line = lines[0]
    assert line.startswith("neuralsurf: "), line
    for fragment in spec.expect:
        fragment = fragment.format(tmp=tmp, run=trained)
        assert fragment in line, f"{fragment!r} not in {line!r}"
    after = snapshot(tmp_path, trained)
    created = sorted(str(p) for p in after.keys() - before.keys())
    removed = sorted(str(p) for p in before.keys() - after.keys())
    changed = sorted(str(p) for p in before.keys() & after.keys() if before[p] != after[p])
    assert not (created or removed or changed), (created, removed, changed)
