"""Camera sources: the simulator's HTTP snapshot URL, MJPEG, streams through VideoCapture, clear errors."""

import socket
import threading
import time
import tomllib
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np
import pytest

from calibration.board import detect
from drivers.camera import CaptureCamera, HttpSnapshotCamera, open_camera, redact
from drivers.errors import ConfigError, UnavailableError
from drivers.sim.camera import Renderer
from drivers.sim.camera_server import serve_camera
from drivers.sim.motion import SimHead
from drivers.sim.rig import rig_from_mapping
from tests.conftest import RIGS


@pytest.fixture(scope="module")
def sim_camera():
    data = tomllib.loads((RIGS / "ptu-d46.toml").read_text())
    rig = rig_from_mapping(data)
    renderer = Renderer(rig, seed=0)
    head = SimHead(rig.head)
    server = serve_camera(renderer, head, "127.0.0.1", 0)
    host, port = server.server_address[:2]
    yield rig, f"http://{host}:{port}", server
    server.shutdown()


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class _Server:
    """A loopback HTTP server with one handler function, stopped by the test."""

    def __init__(self, handler):
        class H(BaseHTTPRequestHandler):
            def do_GET(self):
                handler(self)

            def log_message(self, *a):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5)


@pytest.fixture
def http_server():
    servers = []

    def start(handler):
        s = _Server(handler)
        servers.append(s)
        return s

    yield start
    for s in servers:
        s.close()


def test_sim_snapshot_url_png_and_jpg(sim_camera):
    rig, base, _ = sim_camera
    for path in ("/snapshot.png", "/snapshot.jpg"):
        cam = open_camera(base + path)
        assert isinstance(cam, HttpSnapshotCamera) and cam.source == base + path
        with cam:
            img = cam.snapshot()
            assert img.shape == (rig.camera.height, rig.camera.width) and img.dtype == np.uint8
            assert len(detect(img, rig.board)) > 50
            # a new image each time (noise differs), not a cached one
            assert not np.array_equal(img, cam.snapshot())
        with pytest.raises(UnavailableError, match="closed"):
            cam.snapshot()


def test_unreachable_url_names_it():
    url = f"http://127.0.0.1:{free_port()}/snapshot.png"
    with open_camera(url, timeout=2) as cam:
        with pytest.raises(UnavailableError) as e:
            cam.snapshot()
    assert url in str(e.value) and "can't be reached" in str(e.value)


def test_http_error_and_non_image_name_the_url(sim_camera):
    _, base, _ = sim_camera
    with open_camera(base + "/missing.png") as cam, pytest.raises(UnavailableError) as e:
        cam.snapshot()
    assert base + "/missing.png" in str(e.value) and "404" in str(e.value)
    with open_camera(base + "/") as cam, pytest.raises(UnavailableError) as e:
        cam.snapshot()
    assert "not an image" in str(e.value) and base in str(e.value)


def test_slow_camera_times_out_with_the_url(http_server):
    release = threading.Event()

    def never_answers(h):
        release.wait(5)

    srv = http_server(never_answers)
    url = srv.url + "/snap.jpg"
    t0 = time.monotonic()
    with open_camera(url, timeout=0.5) as cam, pytest.raises(UnavailableError) as e:
        cam.snapshot()
    release.set()
    assert time.monotonic() - t0 < 3
    assert url in str(e.value) and "0.5 s" in str(e.value)


def test_password_in_url_is_masked(http_server):
    def forbidden(h):
        h.send_response(401)
        h.send_header("Content-Length", "0")
        h.end_headers()

    srv = http_server(forbidden)
    url = srv.url.replace("http://", "http://admin:s3cret@") + "/cgi-bin/snapshot.cgi"
    assert "s3cret" not in redact(url) and "admin:***@" in redact(url)
    with open_camera(url) as cam, pytest.raises(UnavailableError) as e:
        cam.snapshot()
    assert "401" in str(e.value) and "s3cret" not in str(e.value) and "admin:***@127.0.0.1" in str(e.value)


def mjpeg_handler(frames: int = 1000):
    def handler(h):
        h.send_response(200)
        h.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        h.end_headers()
        try:
            for k in range(frames):
                img = np.full((90, 120, 3), (10 * k) % 250, np.uint8)
                b = cv2.imencode(".jpg", img)[1].tobytes()
                h.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(b)
                              + b + b"\r\n")
                time.sleep(0.02)
        except OSError:
            pass
    return handler


def test_mjpeg_over_http_gives_a_frame(http_server):
    srv = http_server(mjpeg_handler())
    with open_camera(srv.url + "/video.mjpg") as cam:
        img = cam.snapshot()
    assert img.shape == (90, 120, 3)


def test_stream_through_videocapture_keeps_the_newest_frame(http_server):
    srv = http_server(mjpeg_handler())
    with CaptureCamera(srv.url + "/video.mjpg", api=cv2.CAP_FFMPEG, live=True, timeout=5) as cam:
        first = int(cam.snapshot()[0, 0, 0])
        time.sleep(0.4)
        later = int(cam.snapshot()[0, 0, 0])
    # ~20 frames later (10 grey levels each), not the next buffered one
    assert later - first >= 100 or later < first


def test_video_file_source(tmp_path):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    assert w.isOpened()
    for k in range(3):
        w.write(np.full((120, 160, 3), 60 * (k + 1), np.uint8))
    w.release()
    with open_camera(str(path)) as cam:
        levels = [int(cam.snapshot()[60, 80].mean()) for _ in range(3)]
        with pytest.raises(UnavailableError, match="no more frames"):
            cam.snapshot()
    assert levels == sorted(levels) and abs(levels[0] - 60) < 8


def test_rtsp_that_is_not_there_names_the_url():
    url = f"rtsp://127.0.0.1:{free_port()}/stream1"
    t0 = time.monotonic()
    with pytest.raises(UnavailableError) as e:
        open_camera(url, timeout=1)
    assert url in str(e.value) and time.monotonic() - t0 < 10


def test_v4l2_device_that_is_not_there():
    with pytest.raises(UnavailableError, match="/dev/video97"):
        open_camera("/dev/video97")
    with pytest.raises(UnavailableError, match="V4L2 device 97"):
        open_camera(97)
    with pytest.raises(UnavailableError, match="V4L2 device 98"):
        open_camera("98")


@pytest.mark.parametrize("bad", [None, "", True, 1.5, "ftp://example/x.png", "no-such-file.avi"])
def test_bad_sources_are_config_errors(bad):
    with pytest.raises(ConfigError) as e:
        open_camera(bad)
    assert e.value.key == "camera"
