"""The RTSP door read by clients nobody here wrote: Debian's ffprobe and PyAV (FFmpeg's RTSP client).

One simulated FLIR head with a small (320 x 240) rendered camera, the real app under uvicorn and the
RTSP door, shared by the module. Credentials: an ONVIF account and a plain token, by HTTP Digest.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from tests.rtsp.conftest import STAMP_ROWS, StampedCamera, read_stamp, small_sim
from tests.service.conftest import Live, make_config

USER, PASSWORD = "nvr", "nvr-viewer-pw"
TOKEN = "rtsp-test-token-0123456789"

assert shutil.which("ffprobe"), "these tests need Debian's ffmpeg: make test installs it (make ffmpeg)"


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    from pantilt_service.app import create_app
    from pantilt_service.config import OnvifConfig, OnvifUserConfig, RtspConfig
    from pantilt_service.rtsp.door import RtspDoor
    sim = small_sim()
    config = make_config([sim], tokens={TOKEN: "operator"})
    config.onvif = OnvifConfig(port=0, discovery=False, users=[OnvifUserConfig(USER, PASSWORD, "viewer")])
    config.rtsp = RtspConfig(port=0, keyframe_s=0.5)
    # each image carries the time its exposure began (a stamp along the top), to be read back after decoding
    live = Live(create_app(config, store_path=tmp_path_factory.mktemp("rtsp") / "pantilt.db",
                           camera_factory=StampedCamera), token=TOKEN)
    head = config.heads[0].id
    live.wait_connected(head)
    door = RtspDoor(live.app.state.control, live.app.state.feeds, config).start()
    try:
        yield door, live, sim, head
    finally:
        door.stop()
        live.stop()
        sim.sim.close()


def url(door, head, user=USER, password=PASSWORD):
    return door.url(head).replace("rtsp://", f"rtsp://{user}:{password}@")


def ffprobe(u: str, transport: str, frames: int = 3) -> subprocess.CompletedProcess:
    return subprocess.run(["ffprobe", "-v", "error", "-rtsp_transport", transport, "-analyzeduration", "0",
                           "-probesize", "32768", "-select_streams", "v", "-count_frames", "-read_intervals",
                           f"%+#{frames}", "-show_streams", "-show_entries",
                           "stream=codec_name,profile,width,height,nb_read_frames", "-of", "json", u],
                          capture_output=True, text=True, timeout=40)


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_ffprobe_reads_h264_with_digest(rig, transport):
    door, _live, _sim, head = rig
    r = ffprobe(url(door, head), transport)
    assert r.returncode == 0, r.stderr
    (stream,) = json.loads(r.stdout)["streams"]
    assert stream["codec_name"] == "h264"
    assert (stream["width"], stream["height"]) == (320, 240)
    assert int(stream["nb_read_frames"]) >= 3


def test_a_token_is_a_password_too(rig):
    door, _live, _sim, head = rig
    r = ffprobe(url(door, head, user="anyone", password=TOKEN), "tcp", frames=1)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("user,password", [(USER, "not-the-password"), ("stranger", PASSWORD), (None, None)])
def test_wrong_or_missing_credentials_are_refused(rig, user, password):
    door, _live, _sim, head = rig
    u = door.url(head) if user is None else url(door, head, user, password)
    r = ffprobe(u, "tcp", frames=1)
    assert r.returncode != 0
    assert "401" in r.stderr


def test_four_clients_share_one_encoder(rig):
    door, _live, _sim, head = rig
    encoder_frames = door.health()["encoders"].get(head, {}).get("frames", 0)
    t0 = time.monotonic()
    with ThreadPoolExecutor(4) as pool:
        runs = list(pool.map(lambda t: ffprobe(url(door, head), t, frames=10), ["udp", "tcp", "udp", "tcp"]))
    elapsed = time.monotonic() - t0
    for r in runs:
        assert r.returncode == 0, r.stderr
        assert int(json.loads(r.stdout)["streams"][0]["nb_read_frames"]) >= 10
    encoded = door.health()["encoders"][head]["frames"] - encoder_frames
    # four clients, 40 frames decoded in all; one encoder: it encoded each frame once, not per client
    fps_bound = 25 * elapsed + 10
    assert encoded < fps_bound, (encoded, elapsed)
    assert encoded < 40 + 25 * 2, encoded


def decoded_frames(u: str, transport: str, count: int, after: float = 0.0):
    """``count`` frames PyAV decodes from ``u`` that arrive after ``after`` (monotonic), as BGR arrays."""
    import av
    out = []
    with av.open(u, options={"rtsp_transport": transport, "fflags": "nobuffer", "flags": "low_delay",
                             "analyzeduration": "0", "probesize": "32768"}, timeout=20) as c:
        for frame in c.decode(video=0):
            if time.monotonic() < after:
                continue
            out.append(frame.to_ndarray(format="bgr24"))
            if len(out) >= count:
                break
    return out


def snapshot(live, head) -> np.ndarray:
    import cv2
    r = live.client.get(f"/heads/{head}/snapshot")
    assert r.status_code == 200, r.text
    return cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)[STAMP_ROWS:].astype(np.float32)


@pytest.mark.parametrize("transport", ["tcp", "udp"])
def test_the_decoded_frame_shows_the_head_where_it_is(rig, transport):
    door, live, _sim, head = rig
    positions = (("-15", "0"), ("15", "-5")) if transport == "tcp" else (("10", "5"), ("-10", "-5"))
    seen = []
    for pan, tilt in positions:
        r = live.client.post(f"/heads/{head}/move", json={"pan_deg": float(pan), "tilt_deg": float(tilt)})
        assert r.status_code in (200, 202), r.text
        live.wait_idle(head)
        still = time.monotonic()
        ref = snapshot(live, head)
        (frame,) = decoded_frames(url(door, head), transport, 1, after=still)
        seen.append((ref, frame[STAMP_ROWS:].astype(np.float32)))
    (ref_a, got_a), (ref_b, got_b) = seen
    same = np.abs(got_a - ref_a).mean(), np.abs(got_b - ref_b).mean()
    crossed = np.abs(got_a - ref_b).mean(), np.abs(got_b - ref_a).mean()
    # the decoded picture is the snapshot at the same place up to compression and sensor noise, and
    # clearly not the picture of the other place
    assert max(same) < 0.5 * min(crossed), (same, crossed)


def test_protocol_refusals(rig):
    import socket
    door, _live, _sim, head = rig

    def ask(text: str) -> str:
        with socket.create_connection(("127.0.0.1", door.port), timeout=10) as s:
            s.sendall(text.encode())
            return s.recv(4096).decode()

    assert ask("OPTIONS * RTSP/1.0\r\nCSeq: 1\r\n\r\n").startswith("RTSP/1.0 200")
    assert "GET_PARAMETER" in ask("OPTIONS * RTSP/1.0\r\nCSeq: 1\r\n\r\n")
    assert ask(f"DESCRIBE rtsp://127.0.0.1:{door.port}/{head} RTSP/1.0\r\nCSeq: 2\r\n\r\n").startswith(
        "RTSP/1.0 401")
    assert 'WWW-Authenticate: Digest realm="pantilt"' in ask(
        f"DESCRIBE rtsp://127.0.0.1:{door.port}/{head} RTSP/1.0\r\nCSeq: 2\r\n\r\n")
    assert ask("DESCRIBE rtsp://x/ RTSP/2.0\r\nCSeq: 3\r\n\r\n").startswith("RTSP/1.0 505")
    assert ask("BREW rtsp://x/ RTSP/1.0\r\nCSeq: 4\r\n\r\n").startswith("RTSP/1.0 405")
    assert ask("garbage\r\n\r\n").startswith("RTSP/1.0 400")


def test_connections_past_the_cap_get_503_and_close(rig):
    import socket
    door = rig[0]
    held = [socket.create_connection(("127.0.0.1", door.port), timeout=10) for _ in range(door.max_clients)]
    try:
        deadline = time.monotonic() + 5
        while door.clients < door.max_clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert door.clients == door.max_clients
        with socket.create_connection(("127.0.0.1", door.port), timeout=10) as extra:
            assert extra.recv(4096).startswith(b"RTSP/1.0 503")
            assert extra.recv(4096) == b""           # and closed
    finally:
        for s in held:
            s.close()
    deadline = time.monotonic() + 5
    while door.clients and time.monotonic() < deadline:
        time.sleep(0.01)
    assert door.clients == 0                         # every closed connection gave its place back


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_rtp_timestamps_are_the_frames_exposure_times(rig, transport):
    """The gaps between the decoded frames' timestamps (from RTP's 90 kHz clock) are the gaps between
    their exposures (stamped into each image when the camera read began), not between their sendings."""
    import av
    door, _live, _sim, head = rig
    pts, exposures = [], []
    with av.open(url(door, head), options={"rtsp_transport": transport, "analyzeduration": "0",
                                           "probesize": "32768"}, timeout=20) as c:
        for packet in c.demux(video=0):
            frames = packet.decode()
            if packet.pts is None:   # FFmpeg gives the stream's first packet no time
                continue
            for frame in frames:
                pts.append(float(packet.pts * packet.time_base))
                exposures.append(read_stamp(frame.to_ndarray(format="gray")))
            if len(pts) >= 12:
                break
    gaps = np.diff(pts) - np.diff(exposures)
    assert np.diff(exposures).min() > 0.02, exposures      # distinct frames, read right
    assert np.abs(gaps).max() < 0.003, gaps                 # the stamp is to the millisecond
