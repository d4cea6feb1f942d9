"""What the web viewer costs training, and how soon a browser shows the first image.

    flock /tmp/neuralsurf-heavy.lock python bench/viewer.py --data ../shared/data/spot \
        --downscale 4 --steps 400 --view RUN [--screenshot docs/viewer.png] [--json out.json]

Training (``neuralsurf fit``, default preset, no validation renders or checkpoints so that
only the viewer differs) runs without a viewer; with ``--viewer`` and a browser
whose camera stays still; with the browser's camera orbiting the whole time (mouse drags).
Its it/s is the wall-clock rate of the steps after ``--measure-from`` (from ``log.jsonl``,
whose windows include the time the viewer takes between steps), compared with the runs
without a viewer just before and after (``--conditions none,remote-idle,none,...``: this
machine's speed drifts by several per cent from one run to the next). The browser is headless
chromium on the same machine, so its own CPU time (reported) competes with training too;
over an SSH tunnel it runs on the user's machine instead.

``-nice``: the same with every chromium process kept at nice 19 (chromium raises its GPU
process to -8 itself).

``remote-idle``, ``remote-moving``: a browser on another machine (the SSH-tunnel case), as the
training machine sees it: a websocket client in this bench process speaks viser's protocol,
receives every message the server sends (images, curves, status) and, for ``remote-moving``,
sends a camera orbiting the object 30 times a second, but draws nothing. What the viewer
costs the training process (its renders, viser's encoding and sending) is all counted; the
drawing, which a remote browser does on its own machine, is not. The client's own work (the
websocket, reading what it receives) is on the training machine's cores here, so it is kept
small: its camera messages are encoded before it connects and its threads run at
``--client-nice`` (19 by default; 0 as before 2026-12-20). Its CPU time is reported.

Then ``neuralsurf view RUN``: seconds from opening the page to the render on screen (the
centre of the view is no longer the empty background), and the server's own count from
the browser's connection to the first image sent.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

CHROMIUM = "/usr/bin/chromium"
ORBIT_STEPS = 314  # camera messages per turn of the remote client
# the viewer's share in the training status text (viewer/training.py)
GATE_TEXT = re.compile(rb"viewer ([\d.]+) s \(\d+ jobs\)")
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


class Proc:
    """A neuralsurf command whose output lines are read as they come."""

    def __init__(self, args: list[str]):
        self.p = subprocess.Popen(
            [sys.executable, "-m", "neuralsurf", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def wait_for(self, pattern: str, timeout: float = 300) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                break
            self.lines.append(line)
            if m := re.search(pattern, line):
                return m
        raise RuntimeError(f"no line matching {pattern!r}:\n" + "\n".join(self.lines))

    def finish(self) -> int:
        rc = self.p.wait()
        while (line := self.q.get()) is not None:
            self.lines.append(line)
        return rc


def proc_stat(path: Path) -> tuple[str, float, int]:
    """A /proc ``stat`` file's (name, CPU seconds (user + system), minor page faults)."""
    text = path.read_text()
    f = text.rsplit(")", 1)[1].split()  # the name may hold spaces and parentheses
    cpu = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    return text[text.index("(") + 1 : text.rindex(")")], cpu, int(f[7])


def chromium_pids() -> list[int]:
    """The running chromium processes: those whose program (the command line's first word)
    is chromium, not every process that names it in an argument."""
    pids = []
    for pid in os.listdir("/proc"):
        try:
            if (
                pid.isdigit()
                and b"chromium" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0]
            ):
                pids.append(int(pid))
        except OSError:
            continue
    return pids


def chromium_cpu_s() -> float:
    """CPU seconds (user + system) of the running chromium processes."""
    total = 0.0
    for pid in chromium_pids():
        try:
            total += proc_stat(Path(f"/proc/{pid}/stat"))[1]
        except OSError:  # it ended
            continue
    return total


def own_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class Renice(threading.Thread):
    """Keeps every chromium process at nice 19, so that the browser gets only the time
    training leaves, about as if it ran on another machine (the SSH-tunnel case). Chromium
    sets its GPU process to nice -8 itself, and starts new processes, so this goes on."""

    def __init__(self):
        super().__init__(daemon=True)
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            for pid in chromium_pids():
                try:
                    if os.getpriority(os.PRIO_PROCESS, pid) != 19:
                        os.setpriority(os.PRIO_PROCESS, pid, 19)
                except OSError:
                    continue
            self.stop.wait(0.5)


def unpack(message: bytes) -> bytes:
    """The msgpack part of a message viser sends: [8 bytes: its size, 8 bytes: its
    compressed size, the zstd-compressed msgpack, the binary buffers]."""
    import zstandard

    size, packed = (int.from_bytes(message[k : k + 8], "little") for k in (0, 8))
    try:
        return zstandard.ZstdDecompressor().decompress(
            message[16 : 16 + packed], max_output_size=size
        )
    except zstandard.ZstdError:  # not that layout: nothing to read, and the client reads on
        return b""


class RemoteClient(threading.Thread):
    """A viser client without a page: receives everything, sends camera poses.

    ``orbit``: (centre (3,), rotation (3, 3) OpenCV camera-to-world, position (3,), up (3,))
    of a camera that sees the object; the client sends it once, and with ``moving`` keeps
    turning it about ``up`` through the centre."""

    def __init__(self, url: str, orbit, moving: bool, nice: int = 19):
        super().__init__(daemon=True)
        import viser
        from websockets.sync.client import connect

        self.orbit, self.moving, self.nice = orbit, moving, nice
        # One turn in ORBIT_STEPS messages (0.02 rad each), encoded once.
        self.messages = [self._message(2 * math.pi * k / ORBIT_STEPS) for k in range(ORBIT_STEPS)]
        self.ws = connect(
            url.replace("http://", "ws://"),
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        )
        self.received = 0
        # (time, seconds the viewer's jobs have taken) from each training status text seen
        self.gate_seen: list[tuple[float, float]] = []
        self.stop = threading.Event()
        threading.Thread(target=self._receive, daemon=True).start()

    def gate_share(self) -> float | None:
        """The share of wall-clock time the viewer's jobs took between the first and the
        last training status this client received (sent every 2 s)."""
        if len(self.gate_seen) < 2 or self.gate_seen[-1][0] - self.gate_seen[0][0] < 1:
            return None
        (t0, used0), (t1, used1) = self.gate_seen[0], self.gate_seen[-1]
        return (used1 - used0) / (t1 - t0)

    def _lower_priority(self) -> None:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)

    def _receive(self) -> None:
        self._lower_priority()
        try:
            for message in self.ws:
                self.received += len(message)
                if isinstance(message, bytes) and (seen := GATE_TEXT.findall(unpack(message))):
                    self.gate_seen.append((time.perf_counter(), float(seen[-1])))
        except Exception:  # noqa: BLE001 - the server went away at the end of training
            pass

    def _message(self, angle: float) -> bytes:
        import msgspec
        import viser.transforms as tf

        centre, rotation, position, up = self.orbit
        turn = tf.SO3.exp(up * angle).as_matrix()
        r, p = turn @ rotation, centre + turn @ (position - centre)
        return msgspec.msgpack.encode(
            {
                "type": "ViewerCameraMessage",
                "wxyz": tuple(tf.SO3.from_matrix(r).wxyz.tolist()),
                "position": tuple(p.tolist()),
                "fov": math.radians(60),
                "near": 0.01,
                "far": 1000.0,
                "image_height": 700,
                "image_width": 1024,
                "look_at": tuple(centre.tolist()),
                "up_direction": tuple(up.tolist()),
            }
        )

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosed

        self._lower_priority()
        self.sent = 0
        try:
            self.ws.send(self.messages[0])
            while self.moving and not self.stop.is_set():
                self.sent += 1
                self.ws.send(self.messages[self.sent % ORBIT_STEPS])
                self.stop.wait(1 / 30)
        except ConnectionClosed:  # training ended, the server with it
            pass

    def close(self) -> None:
        self.stop.set()
        self.ws.close()


def orbit_of(data: str, downscale: int):
    """Training camera 0 in world coordinates, the sphere's centre and the capture's up."""
    from neuralsurf.data.load import load_scene
    from neuralsurf.viewer.geometry import Similarity, up_direction

    scene = load_scene(data, split="train", downscale=downscale)
    sim = Similarity.of(scene.to_world.numpy())
    poses = [sim.world_pose(m.numpy()) for m in scene.c2w]
    up = up_direction(np.stack([r for r, _ in poses]))
    rotation, position = poses[0]
    return sim.point(np.zeros(3)), rotation, position, up


def open_page(pw, url: str, size=(1280, 800)):
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    return browser, page


def close_notice(page) -> None:
    note = page.locator(".mantine-Notification-closeButton")
    for _ in range(50):
        if note.count():
            note.first.click()
            return
        time.sleep(0.1)


def it_per_s(run: Path, measure_from: int, upto: float = math.inf) -> float:
    """Wall-clock it/s over the logged windows ending after ``measure_from`` and at most at
    ``upto`` (equal windows of log_every steps, so the rate of all of them is the harmonic
    mean); nan when there are none."""
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    rates = [r["it_per_s"] for r in rows if "it_per_s" in r and measure_from < r["step"] <= upto]
    return len(rates) / sum(1 / r for r in rates) if rates else float("nan")


def fit_command(args, out: Path) -> list[str]:
    """``neuralsurf fit`` for the bench: no validation renders or checkpoints, logged every
    10 steps, no mesh."""
    cmd = ["fit", args.data, "--downscale", str(args.downscale), "-o", str(out)]
    cmd += ["--iterations", str(args.steps), "--quiet", "--no-mesh"]
    for s in ("log_every=10", "val_every=0", "checkpoint_every=0", *args.set):
        cmd += ["--set", s]
    return cmd


def fit(args, condition: str, out: Path) -> dict:
    cmd = fit_command(args, out)
    result: dict = {"condition": condition}
    if condition == "none":
        t0 = time.perf_counter()
        proc = Proc(cmd)
        assert proc.finish() == 0, "\n".join(proc.lines)
        result["wall_s"] = time.perf_counter() - t0
    elif condition == "server":  # the viewer running, no browser connected
        proc = Proc([*cmd, "--viewer", "--port", "0"])
        t0 = time.perf_counter()
        rc = proc.finish()
        result["wall_s"] = time.perf_counter() - t0
        assert rc == 0, "\n".join(proc.lines)
        result.update(viewer_counts(proc))
    elif condition.startswith("remote"):
        proc = Proc([*cmd, "--viewer", "--port", "0"])
        url = proc.wait_for(r"viewer: (http://\S+)").group(1)
        orbit = orbit_of(args.data, args.downscale)
        client = RemoteClient(
            url, orbit, moving=condition.endswith("moving"), nice=args.client_nice
        )
        client.start()
        first = proc.wait_for(r"first image sent to a browser ([\d.]+) s")
        result["first_image_s_while_training"] = float(first.group(1))
        t0, cpu0 = time.perf_counter(), own_cpu_s()
        time.sleep(2.0)
        result["from_step"] = max(args.measure_from, last_step(out) + 10)
        rc = proc.finish()
        result["wall_s"] = time.perf_counter() - t0
        # The client's own CPU (on a remote machine in the SSH-tunnel case), spent on these
        # two cores here: it slows the training measured beside it.
        result["client_cpu_s"] = own_cpu_s() - cpu0
        result["received_mb"] = client.received / 1e6
        result["camera_moves"] = client.sent
        client.close()
        assert rc == 0, "\n".join(proc.lines)
        result.update(viewer_counts(proc))
    else:
        from playwright.sync_api import sync_playwright

        proc = Proc([*cmd, "--viewer", "--port", "0"])
        url = proc.wait_for(r"viewer: (http://\S+)").group(1)
        with sync_playwright() as pw:
            renice = Renice() if condition.endswith("-nice") else None
            if renice is not None:
                renice.start()
            browser, page = open_page(pw, url, (1024, 700))
            close_notice(page)
            first = proc.wait_for(r"first image sent to a browser ([\d.]+) s")
            result["first_image_s_while_training"] = float(first.group(1))
            cpu0 = chromium_cpu_s()
            t0 = time.perf_counter()
            time.sleep(2.0)
            # Measure from the browser's first image on (and not before --measure-from).
            result["from_step"] = max(args.measure_from, last_step(out) + 10)
            if condition.startswith("moving"):
                box = page.locator("canvas").first.bounding_box()
                cx, cy = box["x"] + box["width"] * 0.35, box["y"] + box["height"] * 0.5
                page.mouse.move(cx + 100, cy)
                page.mouse.down()
                k = 0
                while proc.p.poll() is None:
                    a = k * 0.08
                    page.mouse.move(cx + 100 * math.cos(a), cy + 40 * math.sin(a))
                    k += 1
                    time.sleep(0.03)
                page.mouse.up()
                result["mouse_moves"] = k
            rc = proc.finish()
            result["browser_cpu_s"] = chromium_cpu_s() - cpu0
            result["wall_s"] = time.perf_counter() - t0
            browser.close()
            if renice is not None:
                renice.stop.set()
        assert rc == 0, "\n".join(proc.lines)
        result.update(viewer_counts(proc))
    result.setdefault("from_step", args.measure_from)
    result["it_per_s"] = it_per_s(out, result["from_step"])
    print(json.dumps(result), flush=True)
    return result


def thread_cpu(pid: int) -> dict[int, tuple[str, float, int]]:
    """Each thread of ``pid``: (name, CPU seconds, minor page faults) so far."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = proc_stat(Path(f"/proc/{pid}/task/{tid}/stat"))
        except OSError:
            continue
    return out


def cpu_by_thread(before: dict, after: dict, pid: int, busy_s: float) -> dict[str, float]:
    """CPU seconds between two :func:`thread_cpu` readings: the process's first thread
    (``main``), training's intra-op threads (``workers``: Python names no thread, so they are
    told apart by their CPU time, more than ``busy_s``), every other thread (``other``:
    viser's, the viewer's); and the minor page faults of all of them."""
    cpu: dict[str, float] = {}
    faults = 0
    for tid, (name, t, flt) in after.items():
        _, t0, flt0 = before.get(tid, (name, 0.0, 0))
        key = "main" if tid == pid else "workers" if t - t0 > busy_s else "other"
        cpu[key] = round(cpu.get(key, 0.0) + t - t0, 2)
        faults += flt - flt0
    return {k: v for k, v in cpu.items() if v > 0} | {"minor_faults": faults}


def alternate(args) -> dict:
    """One ``fit --viewer`` run whose remote client comes and goes: phases of
    ``--phase-s`` seconds in the order of ``--alternate`` (none = no client connected), that
    order ``--cycles`` times. Each client phase's it/s is compared with the client-less phases
    just before and after it, in the same process at nearly the same steps, so neither the
    drift between runs nor the change of speed along training enters the ratio."""
    order = args.alternate.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        proc = Proc([*fit_command(args, out), "--viewer", "--port", "0"])
        url = proc.wait_for(r"viewer: (http://\S+)").group(1)
        orbit = orbit_of(args.data, args.downscale)
        while last_step(out) < args.measure_from:
            time.sleep(0.5)
        phases = []
        for condition in order * args.cycles:
            client = None
            if condition != "none":
                client = RemoteClient(
                    url, orbit, moving=condition.endswith("moving"), nice=args.client_nice
                )
                client.start()
            start, cpu0, threads0 = last_step(out), own_cpu_s(), thread_cpu(proc.p.pid)
            time.sleep(args.phase_s)
            phase = {"condition": condition, "steps": (start, last_step(out))}
            phase["client_cpu_s"] = own_cpu_s() - cpu0
            threads1 = thread_cpu(proc.p.pid)
            phase["cpu_s"] = cpu_by_thread(threads0, threads1, proc.p.pid, args.phase_s / 2)
            if client is not None:
                phase["camera_moves"] = client.sent
                phase["gate_share"] = client.gate_share()
                client.close()
            phases.append(phase)
        assert proc.p.poll() is None, "training ended before the phases: raise --steps"
        proc.p.send_signal(2)
        proc.finish()
        counts = viewer_counts(proc)
        print(f"viewer: {counts}", flush=True)
        for ph in phases:
            a, b = ph["steps"]
            # Windows wholly inside the phase: the one spanning its start is left out.
            ph["it_per_s"] = it_per_s(out, a + 10, b)
    for k, ph in enumerate(phases):
        if ph["condition"] == "none":
            continue
        near = [
            phases[j]["it_per_s"]
            for j in (k - 1, k + 1)
            if 0 <= j < len(phases) and phases[j]["condition"] == "none"
        ]
        if near:
            ph["ratio"] = ph["it_per_s"] / float(np.mean(near))
    summary = {}
    for c in dict.fromkeys(order):
        ratios = [ph["ratio"] for ph in phases if ph["condition"] == c and "ratio" in ph]
        if ratios:
            summary[c] = {"ratios": ratios, "median": float(np.median(ratios))}
        # What the wall-clock ratios (this machine's speed drifts) cannot resolve, counted:
        # the viewer's jobs' share of the time, and the CPU of the process's other threads.
        of_c = [ph for ph in phases if ph["condition"] == c]
        summary.setdefault(c, {})["other_cpu_s"] = float(
            np.median([ph["cpu_s"].get("other", 0.0) for ph in of_c])
        )
        shares = [ph["gate_share"] for ph in of_c if ph.get("gate_share") is not None]
        if shares:
            summary[c]["gate_share"] = float(np.median(shares))
    for ph in phases:
        more = f" ({ph['ratio']:.1%})" if "ratio" in ph else ""
        if ph.get("gate_share") is not None:
            more += f", viewer jobs {ph['gate_share']:.1%} of the time"
        print(
            f"{ph['condition']:>13}: steps {ph['steps'][0]}-{ph['steps'][1]}, "
            f"{ph['it_per_s']:.2f} it/s{more}, client CPU {ph['client_cpu_s']:.2f} s, "
            f"training process {ph['cpu_s']}"
        )
    for c, v in summary.items():
        line = f"{c}: other threads {v['other_cpu_s']:.2f} CPU s per phase (median)"
        if "gate_share" in v:
            line += f", viewer jobs {v['gate_share']:.1%} of the time"
        if "median" in v:
            line += (
                f"; median {v['median']:.1%} of the neighbouring phases without a client "
                f"({', '.join(f'{r:.1%}' for r in v['ratios'])})"
            )
        print(line)
    return {"phases": phases, "summary": summary, "viewer": counts}


def viewer_counts(proc: Proc) -> dict:
    """The images, strips and seconds the viewer reports at the end of a training."""
    m = re.search(
        r"viewer: (\d+) images \((\d+) strips\) in ([\d.]+) s .*\((\d+) jobs",
        "\n".join(proc.lines),
    )
    return {"images": int(m[1]), "strips": int(m[2]), "viewer_s": float(m[3])}


def last_step(run: Path) -> int:
    lines = (run / "log.jsonl").read_text().splitlines()
    return json.loads(lines[-1])["step"] if lines else 0


def view(args) -> dict:
    """Page opened -> render on screen, for a finished run; and the docs screenshot."""
    from playwright.sync_api import sync_playwright

    t_start = time.perf_counter()
    proc = Proc(["view", args.view, "--port", "0"])
    url = proc.wait_for(r"viewer: (http://\S+)").group(1)
    result: dict = {"command_to_url_s": time.perf_counter() - t_start}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        t0 = time.perf_counter()
        page.goto(url)
        page.wait_for_selector("canvas", timeout=60_000)
        result["page_to_canvas_s"] = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as tmp:
            shot = Path(tmp) / "s.png"
            while time.perf_counter() - t0 < 120:
                page.screenshot(path=str(shot))
                img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
                # The middle of the 3D view (left of the panel), where the object is: before
                # the render it is the white page with at most a thin light-blue line of the
                # sphere; the render (even of white Spot, shaded) is darker over much of it.
                h, w = img.shape[:2]
                y, x = h // 2, int(w * 0.37)
                patch = img[y - 40 : y + 40, x - 40 : x + 40]
                if (patch.max(-1) < 235).mean() > 0.2:
                    break
                time.sleep(0.1)
            result["page_to_first_render_s"] = time.perf_counter() - t0
        result["server_connect_to_first_image_s"] = float(
            proc.wait_for(r"first image sent to a browser ([\d.]+) s").group(1)
        )
        if args.screenshot:
            close_notice(page)
            time.sleep(8)  # refined
            page.screenshot(path=args.screenshot)
        browser.close()
    proc.p.send_signal(2)
    proc.finish()
    print(json.dumps(result), flush=True)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default="../shared/data/spot")
    p.add_argument("--downscale", type=int, default=4)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--measure-from", type=int, default=100)
    p.add_argument("--set", action="append", default=[])
    p.add_argument(
        "--conditions",
        default="none,idle,moving,remote-idle,remote-moving",
        help="comma-separated: none, server (the viewer without a browser), idle, moving (a "
        "browser on this machine), idle-nice, moving-nice (that browser at nice 19), "
        "remote-idle, remote-moving (a client that receives everything and draws nothing: a "
        "browser on another machine)",
    )
    p.add_argument(
        "--alternate",
        help="instead of one run per condition: one run with the viewer, whose remote client "
        "comes and goes in this order of phases, e.g. none,remote-idle,none,remote-moving",
    )
    p.add_argument("--cycles", type=int, default=4, help="times --alternate's order is run")
    p.add_argument("--phase-s", type=float, default=30.0, help="seconds per --alternate phase")
    p.add_argument(
        "--client-nice",
        type=int,
        default=19,
        help="nice value of the remote client's threads (19: it takes little of the cores "
        "training uses, as a browser on another machine takes none; 0: as before)",
    )
    p.add_argument("--view", help="a finished run for the time to first image")
    p.add_argument("--screenshot", help="write a screenshot of the view there")
    p.add_argument("--json")
    args = p.parse_args()
    if args.alternate:
        results = alternate(args)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))
        return
    results: dict = {"fit": []}
    conditions = args.conditions.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        runs = [Path(tmp) / f"{k}-{c}" for k, c in enumerate(conditions)]
        for c, out in zip(conditions, runs, strict=True):
            results["fit"].append(fit(args, c, out))
        for k, r in enumerate(results["fit"]):
            # The rate changes along training: compare the same steps. This machine's speed
            # drifts by several per cent from run to run, so a condition is compared with the
            # runs without a viewer just before and after it (--conditions none,idle,none,...).
            nones = [
                runs[j]
                for j in (k - 1, k + 1)
                if 0 <= j < len(conditions) and conditions[j] == "none"
            ] or [runs[j] for j, c in enumerate(conditions) if c == "none"]
            if r["condition"] != "none" and nones:
                r["none_it_per_s"] = float(np.mean([it_per_s(n, r["from_step"]) for n in nones]))
                r["ratio"] = r["it_per_s"] / r["none_it_per_s"]
    for r in results["fit"]:
        more = ""
        if "ratio" in r:
            more = f" vs {r['none_it_per_s']:.2f} without a viewer: {r['ratio']:.1%}"
        print(f"{r['condition']:>7}: {r['it_per_s']:.2f} it/s, steps {r['from_step']}+{more}")
    if args.view:
        results["view"] = view(args)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
