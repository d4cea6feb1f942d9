"""``neuralsurf process``: frames from photos and videos, SfM on real photos, spheres, failures.

The end-to-end test runs structure from motion on 10 neighbouring DTU views at 200 px (seconds)
and checks the recovered cameras against DTU's ground truth; the full 49-view DTU and the fox
checks are marked ``slow`` (``bench/process.py`` prints the same figures as a table).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from align import (
    Similarity,
    align_centres,
    capture_centres,
    centre_errors,
    model_centres,
    umeyama,
)
from builders import look_at
from PIL import Image
from tiny import tiny_args

from neuralsurf.cli import main
from neuralsurf.data import neus
from neuralsurf.data.capture import Normalization
from neuralsurf.data.load import load_scene
from neuralsurf.errors import NeuralsurfError
from neuralsurf.process import ProcessOptions, process
from neuralsurf.process.frames import frame_selector, read_folder, read_video
from neuralsurf.process.pipeline import MARKER, check_output, match_masks
from neuralsurf.process.preview import outline_points, write_preview
from neuralsurf.process.sphere import Views, choose_sphere

# The 10 views nearest view 22 (two rows of the DTU arc, neighbours about 10 degrees apart).
DTU_SUBSET = (15, 16, 17, 21, 22, 23, 33, 34, 35, 36)


def dtu_truth(shared_data: Path) -> tuple[dict[str, np.ndarray], float]:
    """Ground-truth camera centres by image stem, and the scene radius (of scale_mat)."""
    cap = neus.load(shared_data / "dtu_scan24")
    return capture_centres(cap), cap.region.radius


def alignment_pct(data: Path, truth: dict[str, np.ndarray], radius: float) -> np.ndarray:
    """Per registered view, the aligned camera-centre error as % of the scene radius."""
    errors, _ = align_centres(model_centres(data / "sparse" / "0"), truth)
    return 100 * errors / radius


def link_images(folder: Path, sources: list[Path]) -> Path:
    folder.mkdir(parents=True)
    for s in sources:
        (folder / s.name).symlink_to(s)
    return folder


def leftovers(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if ".partial-" in p.name or ".old-" in p.name]


# --- end to end -------------------------------------------------------------------------------


def test_dtu_subset_end_to_end(shared_data, tmp_path, capsys):
    images = shared_data / "dtu_scan24" / "image"
    src = link_images(tmp_path / "photos", [images / f"{i:06d}.png" for i in DTU_SUBSET])
    data = tmp_path / "data"
    rc = main(["process", str(src), "-o", str(data), "--max-size", "200", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    for stage in ("[1/6] frames", "[2/6] features", "[3/6] matching: exhaustive", "[6/6] output"):
        assert stage in out
    assert "scene          object: auto chose object" in out
    assert leftovers(tmp_path) == []

    meta = json.loads((data / "transforms.json").read_text())
    registered = len(meta["frames"])
    assert registered >= 8, out
    assert f"registered     {registered} of 10 images" in out
    assert max(meta["w"], meta["h"]) < 240  # 200 px frames, a little wider after undistortion

    truth, radius = dtu_truth(shared_data)
    pct = alignment_pct(data, truth, radius)
    assert np.median(pct) <= 3.0, pct

    # fit reads the output (as transforms.json, and the COLMAP model gives the same cameras).
    center, r = meta["sphere_center"], meta["sphere_radius"]
    scene = load_scene(data, split="all", center=tuple(center), radius=r)
    assert scene.format == "transforms" and len(scene) == registered
    assert scene.normalization.rule == "user" and scene.distortion is None
    same = load_scene(data, split="all", format="colmap", center=tuple(center), radius=r)
    np.testing.assert_allclose(same.c2w.numpy(), scene.c2w.numpy(), atol=1e-5)
    np.testing.assert_allclose(same.K.numpy(), scene.K.numpy(), atol=1e-6)
    with Image.open(data / "preview.png") as im:
        assert im.width == 960 and im.height > 300

    run = tmp_path / "run"
    args = ["fit", str(data), "-o", str(run), "--iterations", "2", "--quiet", "--no-mesh"]
    args += ["--center", *map(str, center), "--radius", str(r)]
    args += tiny_args()
    assert main(args) == 0
    assert (run / "checkpoint.pt").is_file()


def test_masks_become_alpha_and_pick_the_object(shared_data, tmp_path):
    root = shared_data / "dtu_scan24"
    picked = [f"{i:06d}.png" for i in DTU_SUBSET]
    src = link_images(tmp_path / "photos", [root / "image" / n for n in picked])
    # NeuS names its masks 000.png for image/000000.png: paired in sorted order.
    masks = link_images(tmp_path / "masks", [root / "mask" / f"{i:03d}.png" for i in DTU_SUBSET])
    data = tmp_path / "data"
    options = ProcessOptions(max_size=200, masks=masks, progress=False)
    result = process(src, data, options, log=lambda line: None)
    assert "observed inside the masks" in result.sphere.detail
    name = result.registered[0]
    with Image.open(data / "images" / name) as im:
        assert im.mode == "RGBA"
        alpha = np.asarray(im)[..., 3] > 127
    assert 0.1 < alpha.mean() < 0.99  # the house is masked in, the black backdrop out
    scene = load_scene(data, split="all", center=tuple(result.sphere.center), radius=1.0)
    assert scene.has_masks and scene.background is not None


def test_too_few_images(shared_data, tmp_path, capsys):
    images = shared_data / "dtu_scan24" / "image"
    src = link_images(tmp_path / "two", [images / "000000.png", images / "000001.png"])
    rc = main(["process", str(src), "-o", str(tmp_path / "data"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "gives 2 image(s)" in err and "at least 3" in err
    assert not (tmp_path / "data").exists() and leftovers(tmp_path) == []


def test_too_few_registered_names_the_counts(shared_data, tmp_path, capsys):
    images = shared_data / "dtu_scan24" / "image"
    src = link_images(tmp_path / "mixed", [images / f"{i:06d}.png" for i in (21, 22, 23)])
    rng = np.random.default_rng(0)
    for k in range(5):  # noise: plenty of SIFT features, no geometrically consistent match
        noise = rng.integers(0, 256, (150, 200, 3), dtype=np.uint8)
        Image.fromarray(noise).save(src / f"noise_{k}.png")
    rc = main(
        ["process", str(src), "-o", str(tmp_path / "data"), "--max-size", "200"]
        + ["--matcher", "sequential", "--quiet"]
    )
    err = capsys.readouterr().err
    assert rc == 2
    assert "structure from motion registered only" in err and "of 8 images" in err
    assert "--matcher exhaustive" in err and "more overlap" in err
    assert err.count("\n") == 1
    assert not (tmp_path / "data").exists() and leftovers(tmp_path) == []


def test_undecodable_video(tmp_path, capsys):
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    rc = main(["process", str(bad), "-o", str(tmp_path / "data"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("neuralsurf: cannot decode the video") and "clip.mp4" in err
    assert not (tmp_path / "data").exists() and leftovers(tmp_path) == []


def test_existing_output_needs_overwrite(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    check_output(data, overwrite=False)  # an empty folder is fine
    (data / "keep.txt").write_text("mine")
    with pytest.raises(NeuralsurfError, match="not empty.*--overwrite"):
        process(tmp_path / "nothing", data)
    assert (data / "keep.txt").read_text() == "mine"
    with pytest.raises(NeuralsurfError, match="not one"):  # not a capture process wrote
        check_output(data, overwrite=True)
    (data / MARKER).write_text("")
    check_output(data, overwrite=True)
    (tmp_path / "file").write_text("")
    with pytest.raises(NeuralsurfError, match="not a folder"):
        check_output(tmp_path / "file", overwrite=True)


# --- frames -----------------------------------------------------------------------------------


def write_video(path: Path, n: int, fps: float, size=(64, 48)) -> None:
    """A clip whose frame k is a flat grey of level 8k (survives lossy coding)."""
    import imageio_ffmpeg

    w, h = size
    writer = imageio_ffmpeg.write_frames(str(path), size, fps=fps, macro_block_size=16)
    writer.send(None)
    for k in range(n):
        writer.send(np.full((h, w, 3), 8 * k, np.uint8).tobytes())
    writer.close()


def test_video_frames_every_and_fps(tmp_path):
    clip = tmp_path / "clip.mp4"
    write_video(clip, n=30, fps=10)
    frames = read_video(clip, tmp_path / "every", every=7)
    assert frames.names == [f"frame_{k:06d}.png" for k in (0, 7, 14, 21, 28)]
    assert frames.from_video and (frames.width, frames.height) == (64, 48)
    assert "5 of 30 frames" in frames.notes[0]
    for name, k in zip(frames.names, (0, 7, 14, 21, 28), strict=True):
        level = np.asarray(Image.open(frames.folder / name)).mean()
        assert abs(level - 8 * k) < 4, (name, level)

    frames = read_video(clip, tmp_path / "fps", video_fps=2.5, max_size=32)
    assert frames.names == [f"frame_{k:06d}.png" for k in (0, 4, 8, 12, 16, 20, 24, 28)]
    assert (frames.width, frames.height) == (32, 24)
    assert frames.sources[1] == "frame 4 of clip.mp4"


def test_frame_selector():
    kept = [k for k in range(90) if frame_selector(30.0, 2.0, None)(k)]
    assert kept == [0, 15, 30, 45, 60, 75]
    kept = [k for k in range(50) if frame_selector(25.0, 10.0, None)(k)]
    assert len(kept) == 20 and kept[:5] == [0, 3, 5, 8, 10]  # 10 per second, evenly spread
    assert all(frame_selector(24.0, 60.0, None)(k) for k in range(10))
    assert [k for k in range(10) if frame_selector(30.0, None, 4)(k)] == [0, 4, 8]


def test_photos_upright_resized_and_every(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    for k in range(5):
        im = Image.new("RGB", (400, 200), (k * 40, 0, 0))
        exif = Image.Exif()
        exif[0x0112] = 6  # EXIF orientation: rotate 90 degrees to show upright
        im.save(src / f"p{k}.jpg", exif=exif)
    (src / "notes.txt").write_text("not an image")
    frames = read_folder(src, tmp_path / "out", every=2, max_size=100)
    assert frames.names == ["p0.png", "p2.png", "p4.png"]
    assert (frames.width, frames.height) == (50, 100)  # portrait after the EXIF rotation
    with Image.open(frames.folder / "p2.png") as im:
        assert im.size == (50, 100) and abs(im.getpixel((25, 50))[0] - 80) < 6


def test_photos_of_different_sizes_are_refused(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    for k, size in enumerate([(64, 48), (64, 48), (48, 64)]):
        Image.new("RGB", size).save(src / f"{k}.png")
    with pytest.raises(NeuralsurfError, match="different sizes.*48x64 \\(1, e.g. '2.png'\\)"):
        read_folder(src, tmp_path / "out")


def test_masks_by_name_or_in_order(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    for k in range(3):
        Image.new("RGB", (8, 6)).save(src / f"v{k}.png")
    frames = read_folder(src, tmp_path / "frames")
    named = tmp_path / "named"
    named.mkdir()
    for k in range(3):
        Image.new("L", (8, 6)).save(named / f"v{k}.jpg")
    assert [p.name for p in match_masks(named, frames)] == ["v0.jpg", "v1.jpg", "v2.jpg"]
    ordered = tmp_path / "ordered"
    ordered.mkdir()
    for k in range(3):
        Image.new("L", (8, 6)).save(ordered / f"{k:03d}.png")
    assert [p.name for p in match_masks(ordered, frames)] == ["000.png", "001.png", "002.png"]
    (named / "v2.jpg").unlink()
    with pytest.raises(NeuralsurfError, match="no mask for 'v2.png'"):
        match_masks(named, frames)


# --- spheres, preview, alignment --------------------------------------------------------------


def ring_views(points: np.ndarray, n: int = 12, distance: float = 4.0, inward=True) -> Views:
    c2w = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = np.array([np.cos(a), np.sin(a), 0.3])
        if inward:
            c2w.append(look_at(distance * eye, (0.0, 0.0, 0.0)))
        else:  # inside a room: cameras near the centre, looking out
            c2w.append(look_at(0.3 * eye, 5 * eye))
    K = np.array([[60.0, 0.0, 50.0], [0.0, 60.0, 40.0], [0.0, 0.0, 1.0]])
    return Views(np.stack(c2w), np.repeat(K[None], n, 0), 100, 80, points)


def ball(n: int, radius: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * radius * rng.random((n, 1)) ** (1 / 3)


def test_object_sphere_covers_the_object_points():
    pts = ball(2000, 1.0) + [0.2, -0.1, 0.0]
    s = choose_sphere(ring_views(pts), "auto")
    assert s.rule == "object" and s.detail.startswith("auto chose object")
    np.testing.assert_allclose(s.center, [0.2, -0.1, 0.0], atol=0.08)
    assert 1.0 < s.radius < 1.15  # 95th percentile of a uniform ball (0.983) x 1.1

    # Points spread past the cameras (a wall behind the subject): the cameras stay outside.
    views = ring_views(ball(2000, 6.0))
    s = choose_sphere(views, "object")
    nearest = np.linalg.norm(views.c2w[:, :3, 3] - s.center, axis=1).min()
    assert s.radius == pytest.approx(0.9 * nearest) and "nearest camera" in s.detail


def test_scenery_makes_auto_outdoor_and_the_sphere_stays_off_the_cameras():
    scenery = ball(3000, 1.0, seed=1)
    scenery = 30 * scenery / np.linalg.norm(scenery, axis=1, keepdims=True)
    pts = np.concatenate([ball(2000, 1.0), scenery])
    views = ring_views(pts)
    s = choose_sphere(views, "auto")
    assert s.rule == "outdoor" and "scenery" in s.detail
    nearest = np.linalg.norm(views.c2w[:, :3, 3] - s.center, axis=1).min()
    assert s.radius <= 0.9 * nearest + 1e-9
    assert choose_sphere(views, "object").rule == "object"  # asked for: no auto choice


def test_inward_cameras_are_indoor_and_inside_the_sphere():
    walls = ball(3000, 1.0, seed=2)
    walls = 5 * walls / np.linalg.norm(walls, axis=1, keepdims=True)
    views = ring_views(walls, inward=False)
    s = choose_sphere(views, "auto")
    assert s.rule == "indoor" and "do not converge" in s.detail
    assert np.linalg.norm(views.c2w[:, :3, 3] - s.center, axis=1).max() < s.radius
    assert s.radius >= 4.5


def test_masks_choose_the_object_points():
    pts = np.concatenate([ball(500, 0.3), ball(1500, 1.5, seed=3)])
    views = ring_views(pts)
    views.in_mask = np.arange(len(pts)) < 500
    s = choose_sphere(views, "object")
    assert 0.29 < s.radius < 0.34 and "masks" in s.detail


def test_too_few_points_for_a_sphere():
    with pytest.raises(NeuralsurfError, match="only 4 points"):
        choose_sphere(ring_views(ball(4, 1.0)), "auto")


def test_sphere_outline_is_tangent():
    center, radius, eye = np.array([0.5, -0.2, 1.0]), 0.7, np.array([3.0, 2.0, -1.0])
    ring = outline_points(center, radius, eye)
    np.testing.assert_allclose(np.linalg.norm(ring - center, axis=1), radius, rtol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ring - eye, ring - center), 0, atol=1e-12)
    assert outline_points(center, radius, center + 0.1) is None  # from inside: no outline


def test_preview_draws_the_outline_where_the_sphere_projects(tmp_path):
    # A camera d from a sphere of radius 1, looking at its centre: the outline is a circle of
    # radius f tan(asin(1/d)) around the principal point (50, 40).
    views = ring_views(ball(100, 1.0), n=1)
    d = np.linalg.norm(views.c2w[0, :3, 3])
    image = tmp_path / "view.png"
    Image.new("RGB", (100, 80), (0, 0, 0)).save(image)
    sphere = Normalization.sphere([0.0, 0.0, 0.0], 1.0, "object")
    out = tmp_path / "preview.png"
    write_preview(out, [image], views.K, views.c2w, sphere, np.zeros((0, 3)))
    px = np.asarray(Image.open(out).convert("RGB")).astype(int)
    scale = 480 / 100
    yellow = (px[..., 0] > 200) & (px[..., 1] > 180) & (px[..., 2] < 80)
    ys, xs = np.nonzero(yellow)
    r = np.hypot(xs / scale - 50, ys / scale - 40)
    on_ring = r > 5  # leave out the centre cross
    assert on_ring.sum() > 100
    np.testing.assert_allclose(np.median(r[on_ring]), 60 * np.tan(np.arcsin(1 / d)), atol=0.6)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    truth = Similarity(2.5, q, np.array([1.0, -2.0, 0.5]))
    sim = umeyama(x, truth.apply(x))
    assert sim.scale == pytest.approx(2.5)
    np.testing.assert_allclose(sim.rotation, q, atol=1e-12)
    moved = truth.apply(x)
    moved[7] += [0.5, 0.0, 0.0]
    errors, _ = centre_errors(x, moved)
    assert np.argmax(errors) == 7 and np.median(errors) < 0.05


# --- the full checks (minutes): bench/process.py prints the same numbers ------------------------


@pytest.mark.slow
def test_dtu_full_registration_and_accuracy(shared_data, tmp_path):
    result = process(
        shared_data / "dtu_scan24" / "image",
        tmp_path / "dtu",
        ProcessOptions(max_size=400, progress=False),
    )
    assert result.images == 49 and len(result.registered) >= 45
    truth, radius = dtu_truth(shared_data)
    pct = alignment_pct(tmp_path / "dtu", truth, radius)
    assert np.median(pct) <= 2.0, pct


@pytest.mark.slow
def test_fox_registration(shared_data, tmp_path):
    result = process(
        shared_data / "fox" / "images",
        tmp_path / "fox",
        ProcessOptions(max_size=640, progress=False),
    )
    assert result.images == 67 and len(result.registered) >= 60
