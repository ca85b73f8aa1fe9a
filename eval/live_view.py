"""A live view of a session in the browser (``oneshot play --view``).

A small HTTP server of the standard library (``http.server.ThreadingHTTPServer``), bound to
127.0.0.1 only, on the port the user gives or a free one, serves three things:

- ``/``: one page that polls the two others four times a second and shows the picture and the
  numbers (nothing to install, no script from elsewhere);
- ``/frame.jpg``: the camera frame beside the robot's pose rendered (MuJoCo), JPEG;
- ``/state.json``: the mode (ACQUIRE or USE), the pairs stored and the capacity, the last whistle,
  the frame-to-command latency of the last answer, the camera's and the view's frame rates, the
  frame index and an update counter.

:class:`ViewAgent` is the blackboard agent that fills them, ``fps`` times a second: it reads the
camera frame, the robot state, the control agent's status and the whistles, renders the robot and
encodes the picture. The page only reads; nothing it does reaches the robot.
"""

from __future__ import annotations

import collections
import http.server
import json
import threading
import time

import numpy as np

from oneshot.agents.base import Agent, Wake
from oneshot.errors import InputError

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>oneshot: live view</title>
<style>body{font-family:sans-serif;margin:12px;background:#fafafa}td{padding:2px 10px}
#frame{border:1px solid #888;max-width:100%}</style></head>
<body><h3>oneshot: the session, live</h3>
<img id="frame" alt="camera | robot" src="frame.jpg?v=0">
<table>
<tr><td>mode</td><td id="mode">-</td></tr>
<tr><td>pairs stored</td><td id="pairs">-</td></tr>
<tr><td>last whistle</td><td id="whistle">-</td></tr>
<tr><td>latency, frame to command [ms]</td><td id="latency">-</td></tr>
<tr><td>camera [frames/s]</td><td id="camera_fps">-</td></tr>
<tr><td>view [updates/s]</td><td id="view_fps">-</td></tr>
<tr><td>frame</td><td id="frame_index">-</td></tr>
<tr><td>updates seen</td><td id="seen">0</td></tr>
</table>
<script>
let seen = 0, shown = -1;
async function tick() {
  try {
    const s = await (await fetch("state.json", {cache: "no-store"})).json();
    for (const k of ["mode", "pairs", "whistle", "latency", "camera_fps", "view_fps", "frame_index"]) {
      document.getElementById(k).textContent = s[k] === null ? "-" : s[k];
    }
    if (s.version !== shown) {
      shown = s.version; seen += 1;
      document.getElementById("frame").src = "frame.jpg?v=" + s.version;
      document.getElementById("seen").textContent = seen;
    }
  } catch (e) { document.getElementById("mode").textContent = "session ended"; }
}
setInterval(tick, 250); tick();
</script></body></html>
"""


class ViewState:
    """The latest picture (JPEG bytes) and numbers, shared by the agent and the server's threads."""

    def __init__(self):
        self._lock = threading.Lock()
        self.version = 0
        self.jpeg = _blank_jpeg()
        self.numbers: dict = {"mode": None, "pairs": None, "whistle": None, "latency": None,
                              "camera_fps": None, "view_fps": None, "frame_index": None}

    def update(self, jpeg: bytes, numbers: dict) -> None:
        with self._lock:
            self.jpeg, self.numbers, self.version = jpeg, dict(numbers), self.version + 1

    def read(self) -> tuple[bytes, dict]:
        with self._lock:
            return self.jpeg, {**self.numbers, "version": self.version}


def _blank_jpeg() -> bytes:
    import cv2

    return cv2.imencode(".jpg", np.full((240, 320, 3), 200, np.uint8))[1].tobytes()


class ViewServer:
    """The page's server on 127.0.0.1 (module docstring), in a thread of its own.

    Args:
      port: the TCP port (0: a free one, chosen by the system).

    Raises:
      InputError: the port is taken or cannot be bound (one line, before any work).
    """

    def __init__(self, port: int = 0):
        if not 0 <= int(port) <= 65535:
            raise InputError(f"--view-port {port}: expected 0 (a free port) or 1..65535")
        self.state = ViewState()
        state = self.state

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - the standard library's name
                path = self.path.split("?")[0]
                if path == "/":
                    body, kind = PAGE.encode(), "text/html; charset=utf-8"
                elif path == "/frame.jpg":
                    body, kind = state.read()[0], "image/jpeg"
                elif path == "/state.json":
                    body, kind = json.dumps(state.read()[1]).encode(), "application/json"
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Cache-Control", "no-store")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args):  # quiet: the session prints its own lines
                pass

        try:
            self._server = http.server.ThreadingHTTPServer(("127.0.0.1", int(port)), Handler)
        except OSError as e:
            raise InputError(f"--view-port {port}: cannot serve on 127.0.0.1:{port} ({e.strerror or e}); "
                             "expected a free port, or 0 for any") from None
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/"
        self._thread = threading.Thread(target=self._server.serve_forever, name="live-view", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5.0)


class ViewAgent(Agent):
    """Fills a :class:`ViewState` ``fps`` times a second from the blackboard (module docstring).

    Args:
      state: where the picture and numbers go.
      capacity: the memory's capacity (shown beside the pairs).
      pose_renderer: makes the robot's renderer (``robots.icub.model.PoseRenderer``) in the agent's
        thread, or None for the camera frame alone.
      fps: updates a second.
    """

    def __init__(self, state: ViewState, capacity: int, pose_renderer=None, fps: float = 5.0):
        super().__init__("view", events=("whistle",), period=1.0 / fps, drain=False)
        self.state, self.capacity = state, capacity
        self._make_renderer, self._renderer = pose_renderer, None
        self._drawn: tuple[np.ndarray, np.ndarray] | None = None  # (pose, its picture) last drawn
        self._whistle: tuple[str, float] | None = None  # (kind, blackboard time)
        self._frames: collections.deque = collections.deque(maxlen=30)  # (index, time) of frames seen
        self._updates: collections.deque = collections.deque(maxlen=30)

    def setup(self) -> None:
        if self._make_renderer is not None:
            self._renderer = self._make_renderer()

    def step(self, wake: Wake) -> None:
        for e in wake.events:
            kind = getattr(e.value, "kind", None)
            self._whistle = (str(getattr(kind, "name", kind)).lower(), e.time)
        if wake.timer:
            self._update()

    def _update(self) -> None:
        import cv2

        frame, robot, status, act = self.read("camera"), self.read("robot"), self.read("status"), self.read("act")
        if frame is None:
            return
        if not self._frames or self._frames[-1][0] != frame.index:
            self._frames.append((frame.index, frame.time))
        picture = frame.image
        if self._renderer is not None and robot is not None:
            pose = np.asarray(robot.pose)
            if self._drawn is None or not np.array_equal(self._drawn[0], pose):  # a still robot: drawn once
                self._drawn = (pose.copy(), self._renderer(pose))
            body = self._drawn[1]
            h = picture.shape[0]
            picture = np.concatenate([picture, cv2.resize(body, (round(body.shape[1] * h / body.shape[0]), h))], 1)
        self._updates.append(time.monotonic())
        latency = None if act is None or act.frame_time is None else round(1e3 * (act.time - act.frame_time), 1)
        numbers = {"mode": None if status is None else status.mode,
                   "pairs": None if status is None else f"{status.pairs} / {self.capacity}",
                   "whistle": None if self._whistle is None else
                   f"{self._whistle[0]}, {self.board.clock() - self._whistle[1]:.1f} s ago", "latency": latency, "camera_fps": _rate(self._frames),
                   "view_fps": _rate([(0, t) for t in self._updates]), "frame_index": int(frame.index)}
        self.state.update(cv2.imencode(".jpg", picture, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes(), numbers)

    def teardown(self) -> None:
        if self._renderer is not None:
            self._renderer.close()


def _rate(stamps) -> float | None:
    """Events a second over (any, time) pairs in time order, or None with fewer than two."""
    stamps = list(stamps)
    if len(stamps) < 2 or stamps[-1][1] <= stamps[0][1]:
        return None
    return round((len(stamps) - 1) / (stamps[-1][1] - stamps[0][1]), 1)
