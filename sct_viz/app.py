"""The browser app (viser): step through a sequence's frames and see scan, KITTI GT boxes and the camera image.

Design rules that keep the GUI responsive: GUI callbacks only record the requested state (frame, play, layers);
one update loop loads the requested frame on demand (never the whole sequence), builds its
:class:`~sct_viz.scene.FrameScene` and pushes it inside ``server.atomic()``.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from sct_core import kitti
from sct_viz.scene import FrameScene, frame_scene


class PortInUseError(OSError):
    """The requested host:port cannot be bound."""


def check_port(host: str, port: int) -> None:
    """Fail early, with the address in the message, when ``host:port`` is taken."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise PortInUseError(f"cannot listen on {host}:{port} ({exc.strerror}); pick another --port") from None


@dataclass
class ViewState:
    """What the GUI asked for; written by callbacks, read by the update loop."""

    frame: int = 0
    playing: bool = False
    fps: float = 5.0
    show_points: bool = True
    show_gt: bool = True
    dirty: bool = True


class App:
    """A running viewer of one sequence."""

    def __init__(self, seq: kitti.TrackingSequence, host: str = "127.0.0.1", port: int = 8080) -> None:
        import viser

        check_port(host, port)
        self.seq = seq
        self.frames = seq.frames("velodyne")
        if not self.frames:
            raise FileNotFoundError(f"sequence {seq.name} has no scans under {seq.split_dir / 'velodyne'}")
        self.state = ViewState(frame=self.frames[0])
        self.lock = threading.Lock()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        # Start behind and above the car, looking down the road (velo frame: x forward, z up).
        self.server.initial_camera.position = (-18.0, 0.0, 14.0)
        self.server.initial_camera.look_at = (12.0, 0.0, 0.0)
        self.shown: FrameScene | None = None
        self._build_gui()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.add_markdown(f"**sct** · sequence `{self.seq.name}` · {len(self.frames)} frames")
        self.slider = gui.add_slider(
            "Frame", min=self.frames[0], max=self.frames[-1], step=1, initial_value=self.frames[0]
        )
        prev_btn = gui.add_button("Previous")
        next_btn = gui.add_button("Next")
        self.play = gui.add_checkbox("Play", False)
        fps = gui.add_slider("Play speed (frames/s)", min=1, max=10, step=1, initial_value=5)
        points = gui.add_checkbox("LiDAR points", True)
        gt = gui.add_checkbox("KITTI GT boxes", True)
        self.status = gui.add_markdown("")
        self.image = gui.add_image(np.zeros((375, 1242, 3), np.uint8), label="Camera (image_02)", format="jpeg")

        @self.slider.on_update
        def _(_event: object) -> None:
            self._request(int(self.slider.value))

        @prev_btn.on_click
        def _(_event: object) -> None:
            self._request(max(self.frames[0], self.state.frame - 1), move_slider=True)

        @next_btn.on_click
        def _(_event: object) -> None:
            self._request(min(self.frames[-1], self.state.frame + 1), move_slider=True)

        @self.play.on_update
        def _(_event: object) -> None:
            self.state.playing = bool(self.play.value)

        @fps.on_update
        def _(_event: object) -> None:
            self.state.fps = float(fps.value)

        @points.on_update
        def _(_event: object) -> None:
            with self.lock:
                self.state.show_points, self.state.dirty = bool(points.value), True

        @gt.on_update
        def _(_event: object) -> None:
            with self.lock:
                self.state.show_gt, self.state.dirty = bool(gt.value), True

    def _request(self, frame: int, move_slider: bool = False) -> None:
        with self.lock:
            if frame != self.state.frame:
                self.state.frame, self.state.dirty = frame, True
        if move_slider and int(self.slider.value) != frame:
            self.slider.value = frame

    def update(self) -> float | None:
        """Apply the requested state if it changed; returns the seconds it took (None when nothing to do)."""
        with self.lock:
            if not self.state.dirty:
                return None
            self.state.dirty = False
            frame, show_points, show_gt = self.state.frame, self.state.show_points, self.state.show_gt
        t0 = time.perf_counter()
        if self.shown is None or self.shown.frame != frame:
            self.shown = frame_scene(self.seq, frame)
        fs = self.shown
        seg, col = fs.gt.segments()
        with self.server.atomic():
            self.server.scene.add_point_cloud(
                "/points", fs.points_velo, fs.point_colours, point_size=0.025, precision="float32", visible=show_points
            )
            self.server.scene.add_line_segments(
                "/gt",
                seg if len(seg) else np.zeros((1, 2, 3)),
                col if len(col) else np.zeros((1, 2, 3), np.uint8),
                thickness=2.0,
                thickness_units="screen",
                visible=show_gt and len(seg) > 0,
            )
            if fs.image is not None:
                self.image.image = fs.image
            self.image.visible = fs.image is not None
            notes = "  \n".join(fs.notes)
            self.status.content = (
                f"frame **{frame}** · {len(fs.points_velo):,} points · {len(fs.gt.texts)} GT boxes"
                + (f"  \n{notes}" if notes else "")
            )
        return time.perf_counter() - t0

    def run(self, stop: threading.Event | None = None) -> None:
        """The update loop: applies requests and advances the frame while playing."""
        last_step = time.perf_counter()
        while stop is None or not stop.is_set():
            self.update()
            now = time.perf_counter()
            if self.state.playing and now - last_step >= 1.0 / max(self.state.fps, 0.1):
                last_step = now
                nxt = self.state.frame + 1 if self.state.frame < self.frames[-1] else self.frames[0]
                self._request(nxt, move_slider=True)
            time.sleep(0.01)

    def stop(self) -> None:
        self.server.stop()
