"""The viser server: the scene (cameras, bounding sphere, mesh), the controls, and a worker
thread that renders each browser's view progressively.

Progressive rendering: when a browser's camera moves, the worker renders a small image
(a quarter of ``max_side``) and shows it; once the camera has been still for a moment it
renders at twice the size, then at full size, each new image painted strip by strip over
the previous one. A refinement whose camera has moved on is dropped (the small image is
always finished, so a camera that keeps moving keeps getting images). When the model changes
(a new checkpoint, training steps), the current size is rendered again over the old image.
"""

from __future__ import annotations

import contextlib
import io
import math
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import viser
import viser.transforms as tf

from neuralsurf.data.cameras import look_at
from neuralsurf.data.scene import Scene
from neuralsurf.viewer.gate import GateClosed, call
from neuralsurf.viewer.geometry import (
    FAR,
    Similarity,
    sphere_circles,
    thumbnail,
    up_direction,
    view_intrinsics,
)
from neuralsurf.viewer.render import ModelView, Run, Strip, coarse_mesh, render_strips

STILL_S = 0.25  # the camera counts as still after this long without a move
PUSH_EVERY_S = 0.3  # a partly refined image is sent at most this often
MODE_LABELS = {"RGB": "rgb", "Normals": "normals", "Depth": "depth"}


def loopback(host: str) -> bool:
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


def urls(host: str, port: int) -> list[str]:
    """What to print: the URL, and for a loopback server the SSH tunnel that reaches it."""
    lines = [f"viewer: http://{host}:{port}"]
    if loopback(host):
        lines.append(
            f"viewer: from another machine: ssh -L {port}:localhost:{port} THIS_HOST, then "
            f"open http://localhost:{port}"
        )
    else:
        lines.append(
            f"viewer: listening on {host}:{port} without authentication: anyone who can reach "
            "this port can see the run (and pause a training)"
        )
    return lines


@dataclass
class CameraState:
    """A browser camera in world coordinates: rotation (3, 3) OpenCV, position (3,)."""

    rotation: np.ndarray
    position: np.ndarray
    fov_y: float
    aspect: float

    def key(self) -> tuple:
        return (
            *np.round(self.rotation, 5).ravel().tolist(),
            *np.round(self.position, 5).tolist(),
            round(self.fov_y, 4),
            round(self.aspect, 3),
        )


def home_camera(
    centres: np.ndarray, target: np.ndarray, up: np.ndarray, fov_y: float
) -> CameraState:
    """Where a browser starts: on camera 0's side, 20 degrees higher, 0.7 of its distance
    from the target, looking at the target with at least 60 degrees of view. Just inside the
    ring or dome of cameras nothing stands between the viewer and the object, and the
    cameras of the far side are in view around it; from further out, the near cameras'
    frustums would cover it."""
    d = centres[0] - target
    flat = d - (d @ up) * up
    flat = flat / max(np.linalg.norm(flat), 1e-9)
    elev = np.arcsin(np.clip(d @ up / max(np.linalg.norm(d), 1e-9), -1, 1))
    elev = min(elev + np.radians(20), np.radians(75))
    pos = target + 0.7 * np.linalg.norm(d) * (np.cos(elev) * flat + np.sin(elev) * up)
    return CameraState(look_at(pos, target, up), pos, max(fov_y, np.radians(60)), 1.0)


@dataclass
class ClientView:
    """What the worker knows of one browser."""

    client: viser.ClientHandle
    connected_at: float
    key: tuple | None = None  # camera and settings of the image on screen
    model_version: int = -1
    level: int = -1  # the largest size fully shown for ``key``
    moved_at: float = 0.0
    last_key: tuple | None = None
    image: np.ndarray | None = None
    depth: np.ndarray | None = None
    first_image_s: float | None = None
    shown_blank: bool = False


@dataclass
class ViewerStats:
    renders: int = 0  # completed images
    strips: int = 0


class Viewer:
    """A viser server showing one model.

    ``view()`` returns the model to draw; it is only called in a job given to ``run`` (the
    training gate's :meth:`~neuralsurf.viewer.gate.StepGate.run`, or at once for a finished
    run), and so is every other use of the model and the encoding of each image. ``scene``:
    the training cameras in the normalised frame (None when the data cannot be read: the model
    alone is shown).
    """

    def __init__(
        self,
        view: Callable[[], ModelView],
        to_world: np.ndarray,
        scene: Scene | None,
        host: str = "127.0.0.1",
        port: int = 8080,
        max_side: int = 256,
        mesh_resolution: int = 96,
        rays_per_strip: int = 4096,
        run: Run = call,
        device: torch.device | str = "cpu",
        title: str = "neuralsurf",
    ):
        self.view = view
        self.run = run
        self.device = device
        self.to_world = np.asarray(to_world, np.float64)
        sim = Similarity.of(self.to_world)
        self.world = sim is not None
        self.sim = sim or Similarity.identity()
        if not self.world:
            print(
                "viewer: the run's frame mirrors or shears the capture's world coordinates: "
                "showing the normalised frame"
            )
        self.rays_per_strip = rays_per_strip
        self.stats = ViewerStats()
        self.model_version = 0
        self._mesh_request = threading.Event()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._clients: dict[int, ClientView] = {}

        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print our own
            self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.host, self.requested_port, self.port = host, port, self.server.get_port()
        self.server.gui.configure_theme(control_layout="collapsible", show_share_button=False)
        self._scene_cameras(scene)
        self._controls(max_side, mesh_resolution)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._worker = threading.Thread(target=self._work, name="viewer-render", daemon=True)
        self._worker.start()
        if scene is not None:
            threading.Thread(
                target=self._thumbnails, args=(scene,), name="viewer-thumbs", daemon=True
            ).start()

    # -- scene ----------------------------------------------------------------------------------
    def _scene_cameras(self, scene: Scene | None) -> None:
        s = self.server.scene
        self.frustums = []
        self.home: CameraState | None = None
        c2w = [] if scene is None else [self.sim.world_pose(m.numpy()) for m in scene.c2w]
        self.up = up_direction(np.stack([r for r, _ in c2w])) if c2w else self.sim.rotation[:, 2]
        s.set_up_direction(tuple(self.up.tolist()))
        s.world_axes.visible = False
        s.add_line_segments(
            "/bounding_sphere",
            sphere_circles(self.sim),
            colors=(120, 160, 220),
            thickness=1.5,
            thickness_units="screen",
        )
        if scene is None:
            return
        fov = 2 * math.atan(scene.height / 2 / float(scene.K[0, 1, 1]))
        centres = np.stack([p for _, p in c2w])
        size = 0.08 * float(np.median(np.linalg.norm(centres - self.sim.translation, axis=1)))
        for i, (rot, pos) in enumerate(c2w):
            f = s.add_camera_frustum(
                f"/cameras/{i:04d}",
                fov=fov,
                aspect=scene.width / scene.height,
                scale=size,
                thickness=1.5,
                thickness_units="screen",
                color=(230, 120, 40),
                wxyz=tf.SO3.from_matrix(rot).wxyz,
                position=pos,
            )
            cam = CameraState(rot, pos, fov, scene.width / scene.height)
            f.on_click(lambda event, cam=cam: self._place(event.client, cam))
            self.frustums.append(f)
        self.home = home_camera(centres, self.sim.translation, self.up, fov)

    def _thumbnails(self, scene: Scene) -> None:
        for i, f in enumerate(self.frustums):
            if self._stop.is_set():
                return
            try:
                f.image = thumbnail(scene.image(i))
            except Exception as exc:  # a missing image file must not stop the viewer
                print(f"viewer: no thumbnail for camera {i}: {exc}")
                return

    def _place(self, client: viser.ClientHandle, cam: CameraState) -> None:
        forward = cam.rotation[:, 2]
        # Orbit about the point of the view axis nearest the sphere's centre.
        ahead = max(float((self.sim.translation - cam.position) @ forward), 0.1 * self.sim.scale)
        with client.atomic():
            client.camera.up_direction = tuple(self.up.tolist())
            client.camera.fov = float(cam.fov_y)
            client.camera.position = tuple(cam.position.tolist())
            client.camera.look_at = tuple((cam.position + ahead * forward).tolist())
            client.camera.wxyz = tuple(tf.SO3.from_matrix(cam.rotation).wxyz.tolist())

    # -- controls -------------------------------------------------------------------------------
    def _controls(self, max_side: int, mesh_resolution: int) -> None:
        gui = self.server.gui
        self.status = gui.add_markdown("")
        with gui.add_folder("Render"):
            self.show_render = gui.add_checkbox("Show render", True)
            self.mode = gui.add_dropdown("Show", tuple(MODE_LABELS), initial_value="RGB")
            self.max_side = gui.add_slider(
                "Resolution", min=64, max=1024, step=32, initial_value=max_side
            )
        with gui.add_folder("Mesh"):
            self.show_mesh = gui.add_checkbox("Show mesh", False)
            self.mesh_res = gui.add_dropdown(
                "Resolution", ("64", "96", "128", "192", "256"), initial_value=str(mesh_resolution)
            )
            self.mesh_button = gui.add_button("Extract mesh now")
            self.mesh_text = gui.add_markdown("not extracted yet")
        for h in (self.show_render, self.mode, self.max_side):
            h.on_update(lambda _: self._wake.set())
        self.mesh_button.on_click(self._mesh_now)
        self.show_mesh.on_update(self._mesh_visibility)
        self.mesh_handle = None

    def _mesh_now(self, _event) -> None:
        self.show_mesh.value = True
        self.request_mesh()

    def _mesh_visibility(self, _event) -> None:
        if self.mesh_handle is not None:
            self.mesh_handle.visible = self.show_mesh.value
        elif self.show_mesh.value:
            self.request_mesh()

    def set_status(self, text: str) -> None:
        self.status.content = text

    def request_mesh(self) -> None:
        self._mesh_request.set()
        self._wake.set()

    def model_changed(self) -> None:
        """The model has new weights: every view is rendered again."""
        self.model_version += 1
        self._wake.set()

    # -- clients --------------------------------------------------------------------------------
    def _connect(self, client: viser.ClientHandle) -> None:
        if self.home is not None:
            self._place(client, self.home)
        with self._lock:
            self._clients[client.client_id] = ClientView(client, time.perf_counter())
        client.camera.on_update(self._camera_moved)
        self._wake.set()

    async def _camera_moved(self, _camera) -> None:
        # A coroutine: viser awaits it on its event loop, where a plain function would be
        # handed to a pool thread for each of the browser's camera messages (30-60 a second
        # while it moves).
        self._wake.set()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)

    def camera_of(self, client: viser.ClientHandle) -> CameraState:
        cam = client.camera
        return CameraState(
            tf.SO3(np.asarray(cam.wxyz, np.float64)).as_matrix(),
            np.asarray(cam.position, np.float64),
            float(cam.fov),
            float(cam.aspect),
        )

    def _key(self, client: viser.ClientHandle) -> tuple:
        mode = MODE_LABELS[self.mode.value]
        return (*self.camera_of(client).key(), mode, int(self.max_side.value))

    def sizes(self) -> list[int]:
        """The image sizes (longer side) of the progressive steps: 1/4, 1/2 and all of the
        resolution setting, none below 32."""
        top = int(self.max_side.value)
        return sorted({max(32, top // 4), max(32, top // 2), top})

    # -- the worker -----------------------------------------------------------------------------
    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                busy = self._work_once()
            except GateClosed:
                return
            except Exception:  # the viewer must never take training down with it
                print("viewer: render failed; retrying in 1 s", file=sys.stderr)
                traceback.print_exc()
                busy = False
                self._stop.wait(1.0)
            if not busy:
                self._wake.wait(0.1)
                self._wake.clear()

    def _work_once(self) -> bool:
        if self._mesh_request.is_set():
            self._mesh_request.clear()
            self._extract_mesh()
            return True
        with self._lock:
            views = list(self._clients.values())
        now = time.perf_counter()
        for cv in views:
            if not self.show_render.value:
                if not cv.shown_blank:
                    cv.client.scene.set_background_image(None)
                    cv.shown_blank, cv.key = True, None
                continue
            key = self._key(cv.client)
            if key != cv.last_key:
                cv.last_key, cv.moved_at = key, now
            if key != cv.key:
                return self._render(cv, key, 0)
            if cv.model_version != self.model_version:
                return self._render(cv, key, max(cv.level, 0), partial=False)
            if cv.level < len(self.sizes()) - 1 and now - cv.moved_at >= STILL_S:
                return self._render(cv, key, cv.level + 1)
        return False

    def _render(self, cv: ClientView, key: tuple, level: int, partial: bool = True) -> bool:
        """Render ``level`` for a browser; ``partial``: send the image while it is painted
        (not for new weights seen from the same place: every image sent redraws the page,
        which costs the browser, and the old image is still right there)."""
        cam = self.camera_of(cv.client)
        side = self.sizes()[level]
        K, w, h = view_intrinsics(cam.fov_y, cam.aspect, side)
        c2w = self.sim.normalised_pose(cam.rotation, cam.position)
        mode = MODE_LABELS[self.mode.value]
        version = self.model_version
        image = np.full((h, w, 3), 255, np.uint8)
        depth = np.full((h, w), FAR, np.float32)
        if cv.image is not None and cv.key is not None and cv.key[:-2] == key[:-2]:
            # Paint over the last image of this camera, enlarged, rather than over a blank.
            rows = (np.arange(h) * cv.image.shape[0] // h)[:, None]
            cols = (np.arange(w) * cv.image.shape[1] // w)[None]
            image, depth = cv.image[rows, cols].copy(), cv.depth[rows, cols].copy()
        pushed = [time.perf_counter()]

        def on_strip(s: Strip) -> None:
            image[s.row0 : s.row1], depth[s.row0 : s.row1] = s.image, s.depth
            self.stats.strips += 1
            if partial and time.perf_counter() - pushed[0] >= PUSH_EVERY_S:
                self._push(cv, image, depth)
                pushed[0] = time.perf_counter()

        def abandon() -> bool:
            # The smallest image is always finished: a camera that keeps moving still gets
            # one image after another.
            return (
                self._stop.is_set()
                or cv.client.client_id not in self._clients
                or not self.show_render.value
                or (level > 0 and self._key(cv.client) != key)
            )

        done = render_strips(
            self.view,
            K,
            c2w,
            w,
            h,
            mode,
            self.sim,
            self.rays_per_strip,
            on_strip,
            abandon,
            self.run,
        )
        if not done:
            return True
        self._push(cv, image, depth)
        cv.image, cv.depth, cv.key, cv.level = image, depth, key, level
        cv.model_version = version
        self.stats.renders += 1
        if cv.first_image_s is None:
            cv.first_image_s = time.perf_counter() - cv.connected_at
            print(
                f"viewer: first image sent to a browser {cv.first_image_s:.2f} s after it "
                "connected",
                flush=True,
            )
        return True

    def _push(self, cv: ClientView, image: np.ndarray, depth: np.ndarray) -> None:
        # Encoding the image and its depth is the viewer's work too: a job, within the share.
        self.run(
            lambda: cv.client.scene.set_background_image(
                image, format="jpeg", jpeg_quality=90, depth=depth
            )
        )
        cv.shown_blank = False

    def _extract_mesh(self) -> None:
        res = int(self.mesh_res.value)
        self.mesh_text.content = f"extracting at {res}^3 ..."
        t0 = time.perf_counter()
        step = [0]

        def view() -> ModelView:
            v = self.view()
            step[0] = v.step
            return v

        mesh = coarse_mesh(
            view, res, self.to_world if self.world else np.eye(4), self.run, self.device
        )
        dt = time.perf_counter() - t0
        if len(mesh.faces) == 0:
            self.mesh_text.content = f"step {step[0]}: no surface inside the sphere yet"
            return
        self.mesh_handle = self.server.scene.add_mesh_simple(
            "/mesh",
            mesh.vertices.astype(np.float32),
            mesh.faces.astype(np.uint32),
            color=(170, 190, 210),
            visible=self.show_mesh.value,
        )
        self.mesh_text.content = f"step {step[0]}: {len(mesh.faces)} faces at {res}^3 in {dt:.1f} s"

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._worker.join(timeout=5)
        self.server.stop()
