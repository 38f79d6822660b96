"""The simulated camera over HTTP, as an IP camera serves snapshots.

``GET /snapshot.png`` and ``GET /snapshot.jpg`` give the newest frame a camera with the rig's
``camera.latency_s`` has to give: the one whose exposure's middle was that long before the request,
rendered at the head's true pose then (the head remembers its recent motion; the settle and motion
model of :meth:`drivers.sim.camera.Renderer.render_head`), so it is handed out at least the latency
after its exposure (the render's own time comes on top, as a real camera's transfer does). Unless the
rig's ``camera.stamps`` is false, the reply says when the frame was exposed: ``X-Exposure-Time``, Unix
seconds of its exposure's middle. ``GET /`` is a short text page. One render at a time: the renderer's
buffers and the 2 cores are shared, and a real camera gives one frame at a time too.

A server started by a :class:`~drivers.sim.simulator.Simulator` also lets a
test change the head's truth over HTTP (JSON in, JSON out, loopback only like
every simulator listener):

- ``GET /sim/truth``: the truth now (``Simulator.truth``);
- ``POST /sim/disturb`` with a JSON object of ``Simulator.disturb``'s keyword
  arguments (``{"pan_scale_rel": 0.003}``, ``{"camera_rotvec_deg": [0, 0.2, 0]}``,
  ``{"tilt_lost_steps": 10}``): applies it, answers the truth; an unknown key or
  a bad value is a 400 naming it;
- ``POST /sim/restore``: undoes every disturbance;
- ``POST /sim/targets`` with a JSON list of ``[[scene.targets]]`` tables: the scene's moving targets
  from now on (their clock starts now), answers the truth; a bad table is a 400 naming its key.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

import cv2
import numpy as np

from calibration.errors import ConfigError

JPEG_QUALITY = 92


class CameraServer(ThreadingHTTPServer):
    """A ThreadingHTTPServer that owns its serving thread; :meth:`shutdown` also closes the socket."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address, renderer, head, control=None):
        self.renderer, self.head, self.control = renderer, head, control
        self.render_lock = threading.Lock()
        self.frames = 0
        self._thread: threading.Thread | None = None
        super().__init__(address, _Handler)

    def start(self) -> "CameraServer":
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.1},
                                        name=f"sim-camera:{self.server_address[1]}", daemon=True)
        self._thread.start()
        return self

    def snapshot(self) -> np.ndarray:
        """The grey image the camera hands out now (exposed ``latency_s`` ago)."""
        return self.exposed_snapshot()[0]

    def exposed_snapshot(self) -> tuple[np.ndarray, float]:
        """(the image the camera hands out now, the Unix time of its exposure's middle)."""
        with self.render_lock:
            cam = self.renderer.rig.camera
            t_exposed = self.head.clock() - float(cam.latency_s)
            wall_exposed = time.time() - (self.head.clock() - t_exposed)
            # the renderer's own (seeded) noise generator; renders are serialised, so one user at a time
            img = self.renderer.render_head(self.head, t_exposed)
            self.frames += 1
            return img, wall_exposed

    def shutdown(self) -> None:
        if self._thread is not None:
            super().shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self.server_close()

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/snapshot.png"


class _Handler(BaseHTTPRequestHandler):
    server: CameraServer
    protocol_version = "HTTP/1.1"
    server_version = "pantilt-sim-camera/1"
    # headers and body leave in two writes: with Nagle the body's last segment waits for the client's
    # delayed ACK of the headers, 40 ms added to every snapshot on loopback
    disable_nagle_algorithm = True

    def do_GET(self):  # noqa: N802 (http.server's name)
        path = urlsplit(self.path).path
        if path in ("/snapshot.png", "/snapshot.jpg", "/snapshot.jpeg"):
            t0 = time.perf_counter()
            img, exposed = self.server.exposed_snapshot()
            if path.endswith(".png"):
                ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                ctype = "image/png"
            else:
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                ctype = "image/jpeg"
            if not ok:
                return self._send(500, b"could not encode the image\n", "text/plain")
            headers = {"Cache-Control": "no-store", "X-Render-Seconds": f"{time.perf_counter() - t0:.3f}"}
            if self.server.renderer.rig.camera.stamps:
                headers["X-Exposure-Time"] = f"{exposed:.6f}"
            self._send(200, buf.tobytes(), ctype, headers)
        elif path == "/sim/truth" and self.server.control is not None:
            self._json(200, self.server.control.truth())
        elif path in ("/", "/index.html"):
            r = self.server.renderer
            pan, tilt = self.server.head.angles()
            body = (f"pantilt simulated camera\n"
                    f"image {r.width}x{r.height}, board {r.spec.type} {r.spec.squares[0]}x{r.spec.squares[1]}\n"
                    f"head at pan {np.degrees(pan):.3f} deg, tilt {np.degrees(tilt):.3f} deg, "
                    f"moving {self.server.head.moving()}\n"
                    f"GET /snapshot.png or /snapshot.jpg\n"
                    f"frames served: {self.server.frames}\n").encode()
            self._send(200, body, "text/plain; charset=utf-8")
        else:
            self._send(404, f"no such path {path!r}; try /snapshot.png or /snapshot.jpg\n".encode(), "text/plain")

    def do_POST(self):  # noqa: N802
        path = urlsplit(self.path).path
        control = self.server.control
        if control is None or path not in ("/sim/disturb", "/sim/restore", "/sim/targets"):
            length = int(self.headers.get("Content-Length") or 0)
            self.rfile.read(length)
            return self._send(404, f"no such path {path!r} to POST to\n".encode(), "text/plain")
        try:
            length = int(self.headers.get("Content-Length") or 0)
            body = json.loads(self.rfile.read(length) or b"{}") if length else {}
        except (ValueError, UnicodeDecodeError) as e:
            return self._json(400, {"error": f"the body must be a JSON object: {e}"})
        if path == "/sim/restore":
            return self._json(200, control.restore())
        if path == "/sim/targets":
            try:
                return self._json(200, control.set_targets(body))
            except ConfigError as e:
                return self._json(400, {"error": str(e), "key": e.key})
        if not isinstance(body, dict):
            return self._json(400, {"error": "the body must be a JSON object of disturbances"})
        unknown = sorted(set(body) - set(control.DISTURBANCES))
        if unknown:
            return self._json(400, {"error": f"unknown disturbance '{unknown[0]}' (known: "
                                             f"{', '.join(control.DISTURBANCES)})", "key": unknown[0]})
        try:
            return self._json(200, control.disturb(**body))
        except ConfigError as e:
            return self._json(400, {"error": str(e), "key": e.key})

    def _json(self, code: int, obj) -> None:
        self._send(code, (json.dumps(obj) + "\n").encode(), "application/json")

    def do_HEAD(self):  # noqa: N802
        self._send(405, b"", "text/plain")

    def _send(self, code: int, body: bytes, ctype: str, headers: dict | None = None):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def log_message(self, format, *args):  # quiet: a camera polled by a service would flood the log
        pass


def serve_camera(renderer, head, host: str = "127.0.0.1", port: int = 0, control=None) -> CameraServer:
    """Serve ``renderer``'s view of ``head`` (a :class:`~drivers.sim.motion.SimHead`) over HTTP.

    ``control``: the :class:`~drivers.sim.simulator.Simulator` whose truth ``/sim/*`` changes (None:
    no such endpoints). Returns the running server (``.server_address``, ``.url``, ``.shutdown()``);
    port 0 picks a free port.
    """
    return CameraServer((host, int(port)), renderer, head, control).start()
