"""The web viewer: its camera geometry, the training gate, strip rendering, and the two
commands end to end in a real headless browser (Debian's chromium driven by playwright).

The browser tests skip, saying so, only where no chromium is installed (.ci/run installs it).
"""

from __future__ import annotations

import json
import math
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from tiny import tiny_args

from neuralsurf.checkpoint import load_checkpoint
from neuralsurf.cli import main
from neuralsurf.render.image import render_view
from neuralsurf.run import open_run
from neuralsurf.viewer.gate import GateClosed, StepGate
from neuralsurf.viewer.geometry import (
    Similarity,
    up_direction,
    view_intrinsics,
    z_depth,
)
from neuralsurf.viewer.render import render_strips
from neuralsurf.viewer.source import RunSource

SCENE = "synthetic:torus?views=8&size=32"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FRUSTUM = np.array([230, 120, 40])  # the frustums' colour (viewer/app.py)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)


# -- geometry ---------------------------------------------------------------------------------


def test_world_and_normalised_camera_poses_round_trip():
    rng = np.random.default_rng(1)
    rot = random_rotation(rng)
    to_world = np.eye(4)
    to_world[:3, :3] = 2.5 * rot
    to_world[:3, 3] = [1.0, -2.0, 0.5]
    sim = Similarity.of(to_world)
    assert sim is not None and abs(sim.scale - 2.5) < 1e-12
    c2w = np.eye(4)
    c2w[:3, :3] = random_rotation(rng)
    c2w[:3, 3] = [0.3, -1.2, 2.0]
    r_w, p_w = sim.world_pose(c2w)
    np.testing.assert_allclose(p_w, to_world[:3, :3] @ c2w[:3, 3] + to_world[:3, 3])
    np.testing.assert_allclose(r_w @ r_w.T, np.eye(3), atol=1e-12)
    back = sim.normalised_pose(r_w, p_w).double().numpy()
    np.testing.assert_allclose(back, c2w, atol=1e-6)
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    assert Similarity.of(mirror) is None  # shown in the normalised frame instead


def test_up_direction_is_the_cameras_mean_minus_y():
    """Upright cameras on a ring at one elevation, looking at the centre, under a random
    world rotation: their mean up is the ring's axis."""
    world = random_rotation(np.random.default_rng(2))
    up = world @ [0.0, 0.0, 1.0]
    rots = []
    for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        eye = world @ [np.cos(a), np.sin(a), 0.6]
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        rots.append(np.stack([x, np.cross(z, x), z], 1))
    np.testing.assert_allclose(up_direction(np.stack(rots)), up, atol=1e-9)


def test_view_intrinsics_keep_the_field_of_view_and_aspect():
    K, w, h = view_intrinsics(math.radians(60), 16 / 9, 256)
    assert (w, h) == (256, 144)
    assert abs(2 * math.atan(h / 2 / float(K[1, 1])) - math.radians(60)) < 1e-6
    assert K.dtype == torch.float32 and float(K[0, 2]) == w / 2
    K, w, h = view_intrinsics(math.radians(60), 0.5, 256)
    assert (w, h) == (128, 256)


def test_z_depth_of_a_fronto_parallel_plane_is_constant():
    """A plane at z = 2 in front of the camera: the ray depth grows off-axis, the z depth
    viser composites with does not; uncovered pixels are far."""
    K, w, h = view_intrinsics(math.radians(70), 1.5, 48)
    u = (torch.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    v = (torch.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    ray = 2.0 * torch.sqrt(1 + u[None] ** 2 + v[:, None] ** 2)
    opacity = torch.ones(h, w)
    opacity[:, :5] = 0
    z = z_depth(ray * opacity, opacity, K, scale=3.0)
    np.testing.assert_allclose(z[:, 5:], 6.0, rtol=1e-5)
    assert (z[:, :5] > 100).all()


# -- the gate between training steps ------------------------------------------------------------


def test_gate_runs_the_viewers_jobs_on_the_training_thread_between_steps_within_its_share():
    gate = StepGate(share=0.2, max_credit_s=0.05)
    stepping = threading.Event()
    seen = []  # (thread, during a step) of each job
    stop = threading.Event()
    trainer = threading.get_ident()

    def job() -> int:
        seen.append((threading.get_ident(), stepping.is_set()))
        time.sleep(0.004)
        return len(seen)

    def viewer() -> None:
        try:
            while not stop.is_set():
                assert gate.run(job) >= 1
        except GateClosed:
            pass

    t = threading.Thread(target=viewer)
    t.start()
    t0 = time.perf_counter()
    for _ in range(60):
        stepping.set()
        time.sleep(0.01)  # a training step
        stepping.clear()
        gate.between_steps()
    wall = time.perf_counter() - t0
    stop.set()
    gate.close()
    t.join(timeout=5)
    assert not t.is_alive()
    assert seen and all(thread == trainer for thread, _ in seen), "a job ran off the trainer"
    assert not any(during for _, during in seen), "a job ran during a step"
    # At most the share, plus one job of overshoot (and sleep's slack); and not nothing.
    assert 0.05 * wall < gate.used_s <= 0.2 * wall + 0.02, (gate.used_s, wall)
    assert gate.jobs == len(seen)


def test_a_closed_gate_refuses_jobs_and_serves_freely_while_paused():
    gate = StepGate(share=0.01)
    done = []

    def viewer() -> None:
        for _ in range(5):
            gate.run(lambda: time.sleep(0.01))
            done.append(1)
        try:
            gate.run(lambda: 1 / 0)
        except ZeroDivisionError:
            done.append("raised")  # a job's exception reaches the viewer, not the trainer

    t = threading.Thread(target=viewer)
    t.start()
    gate.between_steps()  # no credit yet: nothing runs
    time.sleep(0.05)
    assert not done
    t_end = time.perf_counter() + 5
    while len(done) < 6 and time.perf_counter() < t_end:
        gate.serve_for(0.05)  # paused: no budget
    t.join(timeout=5)
    assert done == [1] * 5 + ["raised"]
    gate.close()
    with pytest.raises(GateClosed):
        gate.run(lambda: None)


def test_closing_the_gate_releases_a_waiting_job():
    gate = StepGate(share=0.5)
    got = []

    def viewer() -> None:
        try:
            gate.run(lambda: got.append("ran"))
        except GateClosed:
            got.append("closed")

    t = threading.Thread(target=viewer)
    t.start()
    time.sleep(0.05)  # the job waits: no step has earned credit
    gate.close()
    t.join(timeout=5)
    assert got == ["closed"]


# -- rendering in strips ----------------------------------------------------------------------


def train_tiny(run_dir: Path, iterations: int = 30, extra: tuple[str, ...] = ()) -> list[str]:
    args = [SCENE, "-o", str(run_dir), "--iterations", str(iterations), "--quiet", "--no-mesh"]
    return args + tiny_args("val_every=0", *extra)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("viewer") / "run"
    assert main(["fit", *train_tiny(run_dir)]) == 0
    return run_dir


def test_strips_make_the_same_image_as_one_render(tiny_run):
    r = open_run(tiny_run, "cpu")
    src = RunSource(r)
    v = src.view()
    K, w, h = view_intrinsics(0.9, 1.4, 40)
    c2w = torch.tensor(
        [[1.0, 0, 0, 0], [0, 0, 1, -3.0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=torch.float32
    )  # at y = -3 looking along +y, z up
    ref = render_view(
        v.model, K, c2w, w, h, v.state, v.sampling, v.background, occupancy=v.occupancy
    )
    got = np.zeros((h, w, 3), np.uint8)
    strips = []

    def keep(s):
        got[s.row0 : s.row1] = s.image
        strips.append((s.row0, s.row1))

    sim = Similarity.identity()
    assert render_strips(src.view, K, c2w, w, h, "rgb", sim, 3 * w, keep)
    assert strips[0] == (0, 3) and strips[-1][1] == h and len(strips) == math.ceil(h / 3)
    want = (ref.rgb.numpy() * 255).round()
    assert np.abs(got.astype(float) - want).max() <= 1
    assert got.std() > 3, "the tiny run renders something besides its background"
    abandoned = render_strips(src.view, K, c2w, w, h, "depth", sim, w, keep, lambda: True)
    assert abandoned is False


# -- the commands end to end ------------------------------------------------------------------


class Proc:
    """A neuralsurf command in a subprocess whose output lines are read as they come."""

    def __init__(self, args: list[str]):
        self.p = subprocess.Popen(
            [sys.executable, "-m", "neuralsurf", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self._done = False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self._q.put(line.rstrip("\n"))
        self._q.put(None)

    def wait_for(self, pattern: str, timeout: float = 90) -> re.Match:
        for line in self.lines:
            if m := re.search(pattern, line):
                return m
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                self._done = True
                break
            self.lines.append(line)
            if m := re.search(pattern, line):
                return m
        raise AssertionError(f"no line matching {pattern!r}; output:\n" + "\n".join(self.lines))

    def finish(self, timeout: float = 120) -> int:
        rc = self.p.wait(timeout=timeout)
        self._drain()
        return rc

    def _drain(self) -> None:
        while not self._done and (line := self._q.get(timeout=5)) is not None:
            self.lines.append(line)
        self._done = True

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._drain()


@pytest.fixture
def browser():
    """A headless chromium page (playwright driving Debian's chromium)."""
    if not Path(CHROMIUM).exists():
        pytest.skip(
            f"no chromium at {CHROMIUM}: the viewer's browser tests need Debian's chromium "
            "package (apt-get install chromium; .ci/run installs it)"
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=CHROMIUM,
            # root in a container: no sandbox; WebGL on the CPU through SwiftShader.
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        page = b.new_page(viewport={"width": 900, "height": 600})
        yield page
        b.close()


def open_page(page, url: str) -> None:
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    note = page.locator(".mantine-Notification-closeButton")  # "software WebGL" notice
    deadline = time.monotonic() + 10
    while note.count() == 0 and time.monotonic() < deadline:
        time.sleep(0.2)
    if note.count():
        note.first.click()


def shot(page, path: Path) -> np.ndarray:
    page.screenshot(path=str(path))
    return np.asarray(Image.open(path).convert("RGB")).astype(np.int16)


def settled(page, path: Path, timeout: float = 60) -> np.ndarray:
    """A screenshot once two in a row, 1 s apart, are the same (the render is refined)."""
    last = shot(page, path)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        time.sleep(1.0)
        now = shot(page, path)
        if np.abs(now - last).max() == 0:
            return now
        last = now
    raise AssertionError("the page never stopped changing")


def scene_area(img: np.ndarray) -> np.ndarray:
    """The 3D view left of the control panel (which starts at 64 % of a 900 px page)."""
    return img[:, : int(img.shape[1] * 0.6)]


def check_render_and_frustums(page, tmp: Path, timeout: float = 60) -> None:
    """The render covers part of the view (gone without "Show render", back with it), and,
    seen from further out, the ring of 8 cameras is drawn."""
    page.get_by_label("Show render").click()
    without = scene_area(settled(page, tmp / "without_render.png"))
    page.get_by_label("Show render").click()
    # The image is painted strip by strip and sent as it goes: a still page is not yet a
    # finished render when a strip takes longer than a screenshot's second (a loaded machine).
    deadline, covered = time.monotonic() + timeout, 0.0
    while covered <= 0.01 and time.monotonic() < deadline:
        with_render = scene_area(settled(page, tmp / "with_render.png"))
        covered = float((np.abs(with_render - without).max(-1) > 40).mean())
    # The tiny model's blob covers well over 1 % of the view (about 10 % at this camera).
    assert covered > 0.01, f"the render covers only {covered:.2%} of the view"
    page.get_by_label("Show render").click()  # the frustums alone, as before
    box = page.locator("canvas").first.bounding_box()
    page.mouse.move(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.5)
    for _ in range(6):
        page.mouse.wheel(0, 400)  # zoom out
        time.sleep(0.2)
    far = scene_area(settled(page, tmp / "from_further_out.png"))
    orange = np.abs(far - FRUSTUM).max(-1) < 60
    assert orange.sum() > 300, f"frustum lines: {orange.sum()} pixels"


def test_view_shows_the_render_and_the_cameras_in_a_browser(tiny_run, browser, tmp_path):
    proc = Proc(["view", str(tiny_run), "--port", "0", "--resolution", "128"])
    try:
        url = proc.wait_for(r"viewer: (http://127\.0\.0\.1:\d+)").group(1)
        open_page(browser, url)
        proc.wait_for(r"first image sent to a browser ([\d.]+) s")
        check_render_and_frustums(browser, tmp_path)
    finally:
        proc.stop()
    assert proc.p.returncode == 0, "\n".join(proc.lines)
    assert proc.lines[-1] == "viewer: stopped"


def test_fit_with_a_browser_watching_trains_the_same_run(tmp_path, browser):
    """Paused after step 1, a checkpoint saved from the browser, resumed: the run ends exactly
    as one trained without the viewer (one thread: bit-reproducible on CPU)."""
    steps = 40
    extra = ("threads=1",)
    watched = tmp_path / "watched"
    proc = Proc(
        [
            "fit",
            *train_tiny(watched, steps, extra),
            "--viewer",
            "--paused",
            "--port",
            "0",
        ]
    )
    try:
        url = proc.wait_for(r"viewer: (http://127\.0\.0\.1:\d+)").group(1)
        proc.wait_for(r"training paused at step 1")
        open_page(browser, url)
        proc.wait_for(r"first image sent to a browser")
        browser.get_by_role("button", name="Save checkpoint now").click()
        proc.wait_for(r"saved checkpoint at step 1")
        assert load_checkpoint(watched / "checkpoint.pt")["step"] == 1
        browser.get_by_role("button", name="Resume").click()
        proc.wait_for(r"training resumed at step 1")
        rc = proc.finish()
    finally:
        proc.stop()
    out = "\n".join(proc.lines)
    assert rc == 0, out
    assert f"completed at step {steps}" in out
    m = re.search(r"viewer: (\d+) images .* \((\d+) jobs, (\d+) while training\)", out)
    assert m and int(m.group(1)) >= 1 and int(m.group(3)) >= 1, out

    plain = tmp_path / "plain"
    ref = subprocess.run(
        [sys.executable, "-m", "neuralsurf", "fit", *train_tiny(plain, steps, extra)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ref.returncode == 0, ref.stdout + ref.stderr
    a = load_checkpoint(watched / "checkpoint.pt")
    b = load_checkpoint(plain / "checkpoint.pt")
    assert a["step"] == b["step"] == steps
    for name, tensor in b["model"].items():
        assert torch.equal(a["model"][name], tensor), name

    def losses(run: Path) -> list[float]:
        rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
        return [r["loss"] for r in rows if "loss" in r]

    assert losses(watched) == losses(plain)


def test_ctrl_c_while_paused_keeps_the_training_state(tmp_path):
    run_dir = tmp_path / "run"
    proc = Proc(["fit", *train_tiny(run_dir, 40), "--viewer", "--paused", "--port", "0"])
    try:
        proc.wait_for(r"training paused at step 1")
        proc.p.send_signal(signal.SIGINT)
        rc = proc.finish(timeout=60)
    finally:
        proc.stop()
    out = "\n".join(proc.lines)
    assert rc == 130, out
    assert "stopped by SIGINT at step 1" in out and "checkpoint saved" in out
    assert load_checkpoint(run_dir / "checkpoint.pt")["step"] == 1


def test_view_picks_up_a_new_checkpoint(tiny_run, tmp_path):
    """A running training replaces RUN/checkpoint.pt: the viewer loads it and says so."""
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    later = tmp_path / "later"
    assert main(["fit", *train_tiny(later, 35)]) == 0
    proc = Proc(["view", str(run_dir), "--port", "0"])
    try:
        proc.wait_for(r"viewer: http://")
        tmp = run_dir / ".checkpoint.pt.tmp"
        shutil.copyfile(later / "checkpoint.pt", tmp)
        tmp.replace(run_dir / "checkpoint.pt")  # as fit writes it: renamed into place
        proc.wait_for(r"viewer: new checkpoint, step 35", timeout=60)
    finally:
        proc.stop()
    assert proc.p.returncode == 0, "\n".join(proc.lines)


def test_a_busy_port_is_named_and_the_next_one_used(tiny_run):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        proc = Proc(["view", str(tiny_run), "--port", str(busy)])
        try:
            m = proc.wait_for(rf"port {busy} is busy; using (\d+) instead")
            assert int(m.group(1)) > busy
            proc.wait_for(rf"viewer: http://127\.0\.0\.1:{m.group(1)}$")
        finally:
            proc.stop()


def test_the_command_line_does_not_import_viser():
    """viser is an optional extra: only a viewer that starts imports it."""
    code = "import sys, neuralsurf.cli; assert 'viser' not in sys.modules, 'viser imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.parametrize(
    "args, message",
    [
        (["fit", SCENE, "-o", "{tmp}/r", "--paused"], "--paused holds training for the viewer"),
        (["fit", SCENE, "-o", "{tmp}/r", "--viewer", "--nproc", "2"], "one training process"),
        (["fit", SCENE, "-o", "{tmp}/r", "--viewer", "--port", "70000"], "--port must be"),
        (["view", "{tmp}/nothing"], "is not a run folder"),
        (["view", "{tmp}", "--resolution", "8"], "--resolution must be between 64 and 1024"),
    ],
)
def test_viewer_options_fail_with_one_line(args, message, tmp_path, capsys):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
