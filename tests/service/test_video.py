"""Live video: ``GET /heads/{id}/stream.mjpeg`` and the snapshot, from one shared camera reader per head.

The real app under uvicorn, the simulator's camera over HTTP, plain HTTP clients (httpx) that parse
the multipart stream as any MJPEG viewer does and decode its frames with OpenCV.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import numpy as np
import pytest

from tests.harness import make_config

HEAD = "pelco1"
TOKENS = {"viewer-token-0123456789": "viewer", "admin-token-0123456789abc": "admin"}


class CountingCameras:
    """``create_app``'s camera_factory: the real camera, with its reads counted (what the feed saves)."""

    def __init__(self):
        self.reads = 0
        self.concurrent = 0
        self.most_concurrent = 0
        self.lock = threading.Lock()

    def __call__(self, source):
        from drivers.camera import open_camera
        cam, counter = open_camera(source), self

        class Counted:
            def snapshot(self):
                with counter.lock:
                    counter.reads += 1
                    counter.concurrent += 1
                    counter.most_concurrent = max(counter.most_concurrent, counter.concurrent)
                try:
                    return cam.snapshot()
                finally:
                    with counter.lock:
                        counter.concurrent -= 1

            def close(self):
                cam.close()
        return Counted()


@pytest.fixture
def video(sim_factory, serve_factory):
    sim = sim_factory("pelco-d")
    cams = CountingCameras()
    live = serve_factory(make_config([sim]), camera_factory=cams)
    live.sim, live.cams = sim, cams
    live.wait_connected(HEAD)
    return live


class MjpegReader:
    """The parts of a multipart/x-mixed-replace reply, split on its boundary (not on Content-Length)."""

    def __init__(self, resp: httpx.Response):
        ctype = resp.headers["content-type"]
        assert ctype.startswith("multipart/x-mixed-replace"), ctype
        self.sep = b"--" + ctype.split("boundary=", 1)[1].strip().strip('"').encode()
        self.chunks = resp.iter_bytes()
        self.buf = b""

    def frames(self, n: int, timeout: float = 20.0) -> list[np.ndarray]:
        """The next ``n`` frames, decoded with OpenCV."""
        frames, end = [], time.monotonic() + timeout
        while len(frames) < n and time.monotonic() < end:
            first = self.buf.find(self.sep)
            second = self.buf.find(self.sep, first + len(self.sep)) if first >= 0 else -1
            if second < 0:
                self.buf += next(self.chunks)
                continue
            part, self.buf = self.buf[first + len(self.sep):second], self.buf[second:]
            head, _, body = part.partition(b"\r\n\r\n")
            assert b"content-type: image/jpeg" in head.lower(), head
            img = cv2.imdecode(np.frombuffer(body.rstrip(b"\r\n"), np.uint8), cv2.IMREAD_UNCHANGED)
            assert img is not None, "a part that is not a JPEG"
            frames.append(img)
        return frames


def read_mjpeg(resp: httpx.Response, n: int) -> list[np.ndarray]:
    return MjpegReader(resp).frames(n)


def feed_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("camera-feed:")]


def test_the_stream_is_multipart_jpeg_at_the_cameras_rate(video):
    c = video.client
    with c.stream("GET", f"/heads/{HEAD}/stream.mjpeg") as r:
        assert r.status_code == 200
        assert r.headers["cache-control"] == "no-store"
        reads0, t0 = video.cams.reads, time.monotonic()
        frames = read_mjpeg(r, 8)
        reads, dt = video.cams.reads - reads0, time.monotonic() - t0
    assert len(frames) >= 8
    rig = video.sim.rig.camera
    assert all(f.shape[:2] == (rig.height, rig.width) for f in frames)
    # one connection carries every frame the camera gave meanwhile (however fast the machine lets the
    # simulator render them), and the camera was read for nothing else
    assert len(frames) - 1 <= reads <= len(frames) + 2, (len(frames), reads, f"{dt:.2f} s")


def test_snapshots_and_streams_share_one_camera_reader(video):
    c = video.client
    url = f"{video.url}/api/v1/heads/{HEAD}/snapshot"

    def poll(_):
        with httpx.Client(timeout=20) as own:
            r = own.get(url)
            return r.status_code, r.headers.get("content-type"), r.content[:2]

    reads0 = video.cams.reads
    with ThreadPoolExecutor(30) as pool:
        answers = list(pool.map(poll, range(60)))
    assert answers == [(200, "image/jpeg", b"\xff\xd8")] * 60
    snapshot_reads = video.cams.reads - reads0
    # 60 requests, 30 at a time: each camera read serves every request waiting for it
    assert snapshot_reads <= 20, snapshot_reads
    assert video.cams.most_concurrent == 1

    # with two streams open, snapshots take the streams' frames too
    with c.stream("GET", f"/heads/{HEAD}/stream.mjpeg") as ra, c.stream("GET", f"/heads/{HEAD}/stream.mjpeg") as rb:
        a, b = MjpegReader(ra), MjpegReader(rb)
        a.frames(1), b.frames(1)
        reads0, t0 = video.cams.reads, time.monotonic()
        with ThreadPoolExecutor(20) as pool:
            answers = list(pool.map(poll, range(40)))
        assert all(a[0] == 200 for a in answers)
        fa, fb = a.frames(2), b.frames(2)
        assert len(fa) == 2 and len(fb) == 2
        # one reader at the camera's rate, however many viewers
        assert video.cams.reads - reads0 <= 30 * (time.monotonic() - t0) + 3
    assert len(feed_threads()) == 1 and video.cams.most_concurrent == 1


def test_the_reader_stops_when_the_last_viewer_goes_away(video):
    from pantilt_service.camera_feed import IDLE_S
    feed = video.app.state.feeds.get(HEAD)
    c = video.client
    with c.stream("GET", f"/heads/{HEAD}/stream.mjpeg") as ra:
        a = MjpegReader(ra)
        with c.stream("GET", f"/heads/{HEAD}/stream.mjpeg") as rb:
            b = MjpegReader(rb)   # kept: a reader let go closes its connection
            assert len(a.frames(2)) == 2 and len(b.frames(2)) == 2
            assert feed.watchers == 2 and len(feed_threads()) == 1
        # one viewer left: its frames keep coming
        deadline = time.monotonic() + 5
        while feed.watchers != 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert feed.watchers == 1
        assert len(a.frames(3)) == 3
    deadline = time.monotonic() + 5
    while feed.watchers and time.monotonic() < deadline:
        time.sleep(0.05)
    assert feed.watchers == 0, "a closed connection still counts as a viewer"
    deadline = time.monotonic() + IDLE_S + 3
    while feed_threads() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert feed_threads() == [], "the camera reader outlived its viewers"
    reads = video.cams.reads
    time.sleep(0.5)
    assert video.cams.reads == reads, "the camera is still read with nobody watching"
    # and it comes back for the next viewer
    with c.stream("GET", f"/heads/{HEAD}/stream.mjpeg") as r:
        assert len(read_mjpeg(r, 2)) == 2


def test_a_viewer_that_stops_reading_and_goes_away_is_not_watched_any_more(video):
    feed = video.app.state.feeds.get(HEAD)
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # its window fills after a frame or two
    s.connect(("127.0.0.1", video.port))
    s.sendall(f"GET /api/v1/heads/{HEAD}/stream.mjpeg HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
    assert s.recv(64).startswith(b"HTTP/1.1 200")
    deadline = time.monotonic() + 10
    while feed.watchers != 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert feed.watchers == 1
    time.sleep(2.0)   # not reading: the service's writes to it block
    s.close()
    deadline = time.monotonic() + 3
    while feed.watchers and time.monotonic() < deadline:
        time.sleep(0.05)
    assert feed.watchers == 0


def test_stream_access_viewer_role_header_or_query_token(sim_factory, serve_factory):
    with_cam, without = sim_factory("pelco-d"), sim_factory("pelco-d", camera=False)
    live = serve_factory(make_config([with_cam, without], tokens=TOKENS, ids=["pelco1", "dark"]))
    live.wait_connected("pelco1")
    url = f"{live.url}/api/v1/heads/pelco1/stream.mjpeg"
    with httpx.Client(timeout=20) as c:
        assert c.get(url).status_code == 401
        assert c.get(url, headers={"Authorization": "Bearer nope-nope-nope"}).status_code == 401
        with c.stream("GET", url, headers={"Authorization": "Bearer viewer-token-0123456789"}) as r:
            assert r.status_code == 200 and len(read_mjpeg(r, 1)) == 1
        # an <img> or a plain MJPEG viewer can't send a header
        with c.stream("GET", url, params={"token": "viewer-token-0123456789"}) as r:
            assert r.status_code == 200 and len(read_mjpeg(r, 1)) == 1
        auth = {"Authorization": "Bearer viewer-token-0123456789"}
        r = c.get(f"{live.url}/api/v1/heads/dark/stream.mjpeg", headers=auth)
        assert r.status_code == 404 and "no camera" in r.json()["detail"]
        assert c.get(f"{live.url}/api/v1/heads/nope/stream.mjpeg", headers=auth).status_code == 404


def test_a_camera_that_is_down_is_a_503_naming_it(sim_factory, serve_factory):
    sim = sim_factory("pelco-d", camera=False)
    sim.camera_url = "http://127.0.0.1:9/snapshot.png"    # nothing listens there
    live = serve_factory(make_config([sim]))
    live.wait_connected(HEAD)
    for path in ("snapshot", "stream.mjpeg"):
        r = live.client.get(f"/heads/{HEAD}/{path}")
        assert r.status_code == 503, (path, r.text)
        assert "127.0.0.1:9" in r.json()["detail"] and r.json()["error"] == "unavailable"


def test_the_access_log_has_no_line_per_snapshot_or_frame(serve_factory, sim_factory):
    sim = sim_factory("pelco-d")
    live = serve_factory(make_config([sim]), log_level="info")
    live.wait_connected(HEAD)
    lines: list[str] = []

    class Capture(logging.Handler):
        def emit(self, record):
            lines.append(record.getMessage())
    handler = Capture()
    access = logging.getLogger("uvicorn.access")
    access.addHandler(handler)
    try:
        c = live.client
        for _ in range(5):
            assert c.get(f"/heads/{HEAD}/snapshot").status_code == 200
        assert c.get(f"/heads/{HEAD}").status_code == 200
        assert c.get("/heads/nope/snapshot").status_code == 404
        time.sleep(0.3)
        assert not [ln for ln in lines if f"/heads/{HEAD}/snapshot" in ln], lines
        assert any(f"/heads/{HEAD} " in ln for ln in lines), lines             # other requests still are
        assert any("/heads/nope/snapshot" in ln and "404" in ln for ln in lines), lines   # and failures
        with c.stream("GET", f"/heads/{HEAD}/stream.mjpeg") as r:
            assert len(read_mjpeg(r, 5)) == 5
        time.sleep(0.3)
    finally:
        access.removeHandler(handler)
    assert len([ln for ln in lines if "stream.mjpeg" in ln]) == 1, lines   # once, when it opened
