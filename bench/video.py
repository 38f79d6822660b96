"""Glass-to-glass latency and the encoder's CPU: ``python bench/video.py [--seconds 10] [--size 640x480]``.

The example FLIR rig simulated in process, its rendered camera wrapped so each image carries the
time its exposure began (``time.monotonic()`` just before the simulator renders it, as 32 black or
white blocks along the top); the service (REST + the RTSP door) on loopback. Clients decode frames
and read the time back off the picture:

- RTSP: PyAV (FFmpeg's RTSP client, what NVRs run) over TCP interleaved, decoding H.264, once with
  FFmpeg's defaults and once with the low-delay flags NVRs set for live view (``-fflags nobuffer
  -flags low_delay``); FFmpeg's H.264 parser holds each frame until the next begins, one frame interval;
- RTSP on the marker bit: a minimal client here that hands each frame to libavcodec when its
  last RTP packet (marker bit) arrives: the server's and the decoder's share without that hold;
- MJPEG: ``GET /api/v1/heads/{id}/stream.mjpeg`` read part by part and decoded with OpenCV.

Latency = decode done - exposure began, per frame (the same clock: one process). Then the CPU of
the encoder thread and of the door's loop thread per second, with 1 and with 4 RTSP clients
(ffmpeg processes decoding to null, so their decoding is not counted here).
Target (issue 23): RTSP latency under 150 ms; the encoder's CPU does not grow with clients.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.rtsp.conftest import StampedCamera, read_stamp  # noqa: E402

WARMUP_S = 2.0


def steady(samples: list[tuple[float, float]]) -> list[float]:
    """The latencies of the frames decoded ``WARMUP_S`` after the first: FFmpeg's stream probing (its
    defaults: up to 5 s) holds the first second of frames and hands them out late, all at once."""
    if not samples:
        return []
    start = samples[0][0] + WARMUP_S
    return [lat for t, lat in samples if t >= start]


LOW_DELAY = {"fflags": "nobuffer", "flags": "low_delay"}   # what NVRs set for live view (Frigate, go2rtc's ffmpeg)


def rtsp_latencies(url: str, seconds: float, options: dict) -> list[float]:
    import av
    out = []
    end = time.monotonic() + seconds + WARMUP_S
    with av.open(url, options={"rtsp_transport": "tcp", **options}, timeout=20) as c:
        for frame in c.decode(video=0):
            img = frame.to_ndarray(format="gray")
            out.append((time.monotonic(), time.monotonic() - read_stamp(img)))
            if time.monotonic() > end:
                break
    return steady(out)


def _rtsp_request(sock, reader, method, url, cseq, auth=None, extra=""):
    from pantilt_service.edge.digest import parse_params, response_for
    head = f"{method} {url} RTSP/1.0\r\nCSeq: {cseq}\r\n{extra}"
    if auth is not None:
        user, password, ch, nc = auth
        r = response_for(user, password, ch["realm"], method, url, ch["nonce"], f"{nc:08x}", "b0b0", "auth")
        head += (f'Authorization: Digest username="{user}", realm="{ch["realm"]}", nonce="{ch["nonce"]}", '
                 f'uri="{url}", response="{r}", qop=auth, nc={nc:08x}, cnonce="b0b0"\r\n')
    sock.sendall((head + "\r\n").encode())
    lines = []
    while True:
        line = reader.readline().decode().rstrip("\r\n")
        if not line:
            break
        lines.append(line)
    headers = {k.strip().lower(): v.strip() for k, _, v in (x.partition(":") for x in lines[1:])}
    body = reader.read(int(headers.get("content-length", 0)))
    status = int(lines[0].split()[1])
    challenge = parse_params(headers["www-authenticate"].split(" ", 1)[1]) if status == 401 else None
    return status, headers, body, challenge


def marker_latencies(url: str, user: str, password: str, seconds: float) -> list[float]:
    """A minimal RTSP/TCP client: RTP depacketised (single NAL, FU-A), each frame handed to libavcodec
    when its marker bit comes: the video path without FFmpeg's H.264 parser, which holds a frame until
    the next one begins."""
    import socket
    from urllib.parse import urlsplit

    import av
    u = urlsplit(url)
    sock = socket.create_connection((u.hostname, u.port), timeout=20)
    reader = sock.makefile("rb")
    plain = f"rtsp://{u.hostname}:{u.port}{u.path}"
    _, _, _, ch = _rtsp_request(sock, reader, "DESCRIBE", plain, 1)
    status, _, sdp, _ = _rtsp_request(sock, reader, "DESCRIBE", plain, 2, (user, password, ch, 1))
    assert status == 200, status
    import base64
    sprop = sdp.decode().split("sprop-parameter-sets=")[1].split()[0].split(";")[0]
    params = [base64.b64decode(x) for x in sprop.split(",")]
    status, hdr, _, _ = _rtsp_request(sock, reader, "SETUP", plain + "/trackID=0", 3, (user, password, ch, 2),
                                      "Transport: RTP/AVP/TCP;unicast;interleaved=0-1\r\n")
    session = hdr["session"].split(";")[0]
    _rtsp_request(sock, reader, "PLAY", plain, 4, (user, password, ch, 3), f"Session: {session}\r\n")
    codec = av.CodecContext.create("h264", "r")
    out, nals, fu = [], [], b""
    start = b"\x00\x00\x00\x01"
    first = b"".join(start + p for p in params)
    end = time.monotonic() + seconds + WARMUP_S
    while time.monotonic() < end:
        if reader.read(1) != b"$":
            continue
        channel, length = reader.read(1)[0], int.from_bytes(reader.read(2), "big")
        pkt = reader.read(length)
        if channel != 0:
            continue
        marker, payload = pkt[1] & 0x80, pkt[12:]
        kind = payload[0] & 0x1F
        if kind == 28:
            if payload[1] & 0x80:
                fu = bytes(((payload[0] & 0xE0) | (payload[1] & 0x1F),))
            fu += payload[2:]
            if payload[1] & 0x40:
                nals.append(fu)
        else:
            nals.append(payload)
        if marker:
            data = first + b"".join(start + n for n in nals)
            first, nals = b"", []
            for frame in codec.decode(av.Packet(data)):
                out.append((time.monotonic(), time.monotonic() - read_stamp(frame.to_ndarray(format="gray"))))
    sock.close()
    return steady(out)


def mjpeg_latencies(url: str, token: str, seconds: float) -> list[float]:
    import cv2
    import httpx
    out, buf = [], b""
    end = time.monotonic() + seconds + WARMUP_S
    with httpx.stream("GET", url, headers={"Authorization": f"Bearer {token}"}, timeout=20) as r:
        for chunk in r.iter_raw():
            buf += chunk
            while True:
                a = buf.find(b"\xff\xd8")
                b = buf.find(b"\xff\xd9", a + 2) if a >= 0 else -1
                if a < 0 or b < 0:
                    break
                jpeg, buf = buf[a:b + 2], buf[b + 2:]
                img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
                out.append((time.monotonic(), time.monotonic() - read_stamp(img)))
            if time.monotonic() > end:
                break
    return steady(out)


def thread_cpu(native_ids) -> float:
    total = 0.0
    tick = __import__("os").sysconf("SC_CLK_TCK")
    for tid in native_ids:
        try:
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except FileNotFoundError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def threads(prefix: str) -> list[int]:
    return [t.native_id for t in threading.enumerate() if t.name.startswith(prefix) and t.native_id]


def cpu_with_clients(door, url: str, n: int, seconds: float) -> tuple[float, float, int]:
    procs = [subprocess.Popen(["ffmpeg", "-v", "quiet", "-rtsp_transport", "tcp", "-i", url, "-f", "null", "-"],
                              stdin=subprocess.DEVNULL) for _ in range(n)]
    try:
        time.sleep(3.0)   # connected and playing
        enc0, loop0 = thread_cpu(threads("rtsp-encode")), thread_cpu(threads("rtsp"))
        frames0 = sum(e["frames"] for e in door.health()["encoders"].values())
        t0 = time.monotonic()
        time.sleep(seconds)
        dt = time.monotonic() - t0
        enc1, loop1 = thread_cpu(threads("rtsp-encode")), thread_cpu(threads("rtsp"))
        frames = sum(e["frames"] for e in door.health()["encoders"].values()) - frames0
        clients = door.health()["sessions"]
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(10)
    encoder = (enc1 - enc0) / dt
    loop_only = ((loop1 - loop0) - (enc1 - enc0)) / dt   # "rtsp" matches both: the loop is the difference
    return encoder, loop_only, frames, clients


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--size", default="320x240", help="the simulated camera's image size")
    args = ap.parse_args()
    assert shutil.which("ffmpeg"), "needs Debian's ffmpeg (make ffmpeg)"
    w, h = (int(x) for x in args.size.split("x"))

    import copy
    import tomllib

    from drivers.sim.rig import rig_from_mapping
    from drivers.sim.simulator import Simulator
    from pantilt_service.app import create_app
    from pantilt_service.config import OnvifConfig, OnvifUserConfig, RtspConfig
    from pantilt_service.rtsp.door import RtspDoor
    from tests.service.conftest import RIG_FILES, Live, Sim, make_config

    table = copy.deepcopy(tomllib.loads(RIG_FILES["flir-ptu"].read_text()))
    sx, sy = w / table["camera"]["width"], h / table["camera"]["height"]
    k = table["camera"]["K"]
    table["camera"].update(width=w, height=h, K=[[k[0][0] * sx, 0, k[0][2] * sx], [0, k[1][1] * sy, k[1][2] * sy],
                                                  [0, 0, 1]])
    rig = rig_from_mapping(table)
    sim = Simulator(rig)
    hp = sim.start_tcp("127.0.0.1", 0)
    cp = sim.start_camera("127.0.0.1", 0)
    s = Sim(sim, f"socket://{hp[0]}:{hp[1]}", f"http://{cp[0]}:{cp[1]}/snapshot.png", rig)
    token = "bench-video-token-0123456789"
    config = make_config([s], tokens={token: "admin"})
    config.onvif = OnvifConfig(port=0, discovery=False, users=[OnvifUserConfig("nvr", "nvr-bench-pw", "viewer")])
    config.rtsp = RtspConfig(port=0)
    with tempfile.TemporaryDirectory() as tmp:
        live = Live(create_app(config, store_path=Path(tmp) / "bench.db", camera_factory=StampedCamera), token=token)
        head = config.heads[0].id
        live.wait_connected(head)
        door = RtspDoor(live.app.state.control, live.app.state.feeds, config).start()
        url = door.url(head).replace("rtsp://", "rtsp://nvr:nvr-bench-pw@")
        try:
            print(f"camera {w}x{h}, {args.seconds:g} s per measurement, loopback, one process")
            for name, lat in (("RTSP (FFmpeg, default)", rtsp_latencies(url, args.seconds, {})),
                              ("RTSP (FFmpeg, low-delay)", rtsp_latencies(url, args.seconds, LOW_DELAY)),
                              ("RTSP (on marker bit)", marker_latencies(url, "nvr", "nvr-bench-pw", args.seconds)),
                              ("MJPEG (HTTP)", mjpeg_latencies(f"{live.url}/api/v1/heads/{head}/stream.mjpeg",
                                                               token, args.seconds))):
                ms = sorted(x * 1000 for x in lat)
                print(f"  glass-to-glass {name:24s} median {statistics.median(ms):6.1f} ms   "
                      f"90th pct {ms[int(len(ms) * 0.9)]:6.1f} ms   max {ms[-1]:6.1f} ms   [{len(ms)} frames]")
            rend = sorted(x * 1000 for x in StampedCamera.renders[5:])
            print(f"  of which the simulator's render and fetch (exposure -> image in hand): median "
                  f"{statistics.median(rend):6.1f} ms")
            rows = []
            for n in (1, 4):
                enc, loop, frames, clients = cpu_with_clients(door, url, n, args.seconds)
                rows.append(enc)
                print(f"  {n} client(s) ({clients} sessions): encoder {enc * 100:5.1f} % of a core, door loop "
                      f"{loop * 100:5.1f} %, {frames / args.seconds:4.1f} frames/s encoded")
            print(f"  target: RTSP latency < 150 ms; encoder CPU with 4 clients / with 1: {rows[1] / rows[0]:.2f}")
        finally:
            door.stop()
            live.stop()
            sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
