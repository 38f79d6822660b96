"""The simulated camera over HTTP: real socket, PNG/JPEG decode, pose follows the SimHead."""

import socket
import threading
import time
import tomllib

import cv2
import httpx
import numpy as np
import pytest

from calibration.board import detect
from drivers.sim.camera import BACKGROUND, Renderer
from drivers.sim.camera_server import serve_camera
from drivers.sim.motion import SimHead
from drivers.sim.rig import rig_from_mapping
from tests.conftest import RIGS


def make_rig(noise=0.0, blur=0.0, settle_s=0.05):
    data = tomllib.loads((RIGS / "ptu-d46.toml").read_text())
    data["camera"].update(noise=noise, blur=blur)
    data["head"]["settle_s"] = settle_s
    return rig_from_mapping(data)


@pytest.fixture
def served():
    rig = make_rig()
    renderer = Renderer(rig)
    head = SimHead(rig.head)
    time.sleep(rig.head.settle_s)   # a head just made counts as just stopped: let it settle
    server = serve_camera(renderer, head, "127.0.0.1", 0)
    host, port = server.server_address[:2]
    with httpx.Client(base_url=f"http://{host}:{port}", timeout=10) as client:
        yield rig, renderer, head, server, client
    server.shutdown()


def decode(resp):
    assert resp.status_code == 200
    return cv2.imdecode(np.frombuffer(resp.content, np.uint8), cv2.IMREAD_UNCHANGED)


def test_png_and_jpeg_decode_to_the_camera_size(served):
    rig, renderer, head, server, client = served
    png = client.get("/snapshot.png")
    assert png.headers["content-type"] == "image/png"
    img = decode(png)
    assert img.shape == (rig.camera.height, rig.camera.width) and img.dtype == np.uint8
    # settled head, noise 0: the PNG is exactly the render at the head's true angles
    assert np.array_equal(img, renderer.render(*head.angles()))
    jpg = client.get("/snapshot.jpg")
    assert jpg.headers["content-type"] == "image/jpeg"
    j = decode(jpg)
    assert j.shape == img.shape
    assert np.abs(j.astype(int) - img.astype(int)).mean() < 3


def test_index_and_unknown_paths(served):
    *_, client = served
    page = client.get("/")
    assert page.status_code == 200 and "snapshot.png" in page.text and "1280x960" in page.text
    missing = client.get("/nope")
    assert missing.status_code == 404 and "/snapshot.png" in missing.text


def test_pose_follows_the_head(served):
    rig, renderer, head, server, client = served
    model = rig.model()
    # a pose that sees the board, reached by a real move of the simulated head
    from scipy.optimize import least_squares
    c = np.array([[rig.board.size[0] / 2, rig.board.size[1] / 2, 0.0]])
    a0 = least_squares(lambda a: (model.project(c, a[0], a[1]) - model.principal_point).ravel(), [0.0, 0.0]).x
    for d_pan_deg in (0.0, -6.0):
        ps, ts = model.steps_from_angles(a0[0] + np.radians(d_pan_deg), a0[1])
        with head.lock:
            head.pan.move_to(round(float(ps)))
            head.tilt.move_to(round(float(ts)))
        assert head.wait_idle(timeout=10)
        time.sleep(rig.head.settle_s + 0.02)
        img = decode(client.get("/snapshot.png"))
        pan, tilt = head.angles()
        det = detect(img, rig.board)
        assert len(det) > 60
        e = np.linalg.norm(det.pixels - model.project(det.object_points, pan, tilt), axis=1)
        assert np.median(e) < 0.1, f"image doesn't match the head's pose at pan offset {d_pan_deg}"
    # and a stale pose would not match: 6 degrees of pan is ~115 px
    e_old = np.linalg.norm(det.pixels - model.project(det.object_points, *a0), axis=1)
    assert np.median(e_old) > 50


def board_centroid_x(img) -> float:
    """Column centroid of what isn't background: where the board is, robust to its periodic squares."""
    mask = np.abs(img.astype(float) - BACKGROUND) > 20
    return float(np.nonzero(mask)[1].mean())


def test_snapshot_during_a_move_shows_an_intermediate_pose(served):
    rig, renderer, head, server, client = served
    start = renderer.render(*head.angles())
    with head.lock:
        head.pan.speed = 100.0          # slow (~5 deg/s) so that the move lasts 2 s
        head.pan.move_to(head.pan.position() - 200)
    end = renderer.render(*head.angles(head.clock() + 60))
    time.sleep(0.6)
    assert head.moving()
    img = decode(client.get("/snapshot.png"))
    assert head.moving()
    x0, x, x1 = board_centroid_x(start), board_centroid_x(img), board_centroid_x(end)
    assert abs(x1 - x0) > 100
    # neither where it started nor where it will stop, but on the way
    assert min(x0, x1) + 10 < x < max(x0, x1) - 10, (x0, x, x1)
    head.pan.halt()
    head.wait_idle(timeout=10)


def test_concurrent_clients_and_shutdown_frees_the_port(served):
    rig, renderer, head, server, client = served
    host, port = server.server_address[:2]
    results = []

    def fetch():
        with httpx.Client(timeout=20) as c:
            results.append(c.get(f"http://{host}:{port}/snapshot.jpg").status_code)

    threads = [threading.Thread(target=fetch) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert results == [200, 200, 200]
    server.shutdown()
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://{host}:{port}/snapshot.png", timeout=2)
    # the port can be bound again
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((host, port))
    s.close()


def test_a_snapshot_costs_its_render_not_a_delayed_ack():
    """The HTTP answer adds little to the render it carries: headers and body leave in two writes,
    and with Nagle's algorithm a body within one segment (a small camera's PNG) waited for the
    client's delayed ACK of the headers: 40 ms on loopback, each time, half of every frame's
    exposure-to-image time in the RTSP benchmark."""
    data = tomllib.loads((RIGS / "ptu-d46.toml").read_text())
    data["camera"].update(width=320, height=240, K=[[275.0, 0, 161.0], [0, 275.0, 119.5], [0, 0, 1]])
    rig = rig_from_mapping(data)
    server = serve_camera(Renderer(rig), SimHead(rig.head), "127.0.0.1", 0)
    host, port = server.server_address[:2]
    try:
        with httpx.Client(base_url=f"http://{host}:{port}", timeout=10) as client:
            client.get("/snapshot.png")   # the connection is open and warm
            overheads = []
            for _ in range(7):
                t0 = time.perf_counter()
                r = client.get("/snapshot.png")
                overheads.append(time.perf_counter() - t0 - float(r.headers["x-render-seconds"]))
    finally:
        server.shutdown()
    # the delayed ACK held nearly every answer 40 ms or more, beyond what a loaded machine adds
    assert sorted(overheads)[3] < 0.03, [round(x * 1000, 1) for x in overheads]


def test_the_head_remembers_its_past_poses_across_new_commands():
    rig = make_rig()
    head = SimHead(rig.head)
    with head.lock:
        head.pan.speed = 400.0
        head.pan.set_velocity(400.0)
    time.sleep(0.15)
    t_then = head.clock()
    then = head.angles(t_then)
    time.sleep(0.05)
    with head.lock:
        head.pan.set_velocity(-400.0)    # a new segment: the pose at t_then is the old one's
        head.pan.halt()
    assert head.angles(t_then) == pytest.approx(then, abs=1e-12)
    assert head.moving(t_then) and head.angles() != pytest.approx(then, abs=1e-6)


def test_a_camera_with_latency_hands_out_the_frame_exposed_that_long_ago_and_says_when(served):
    """``camera.latency_s`` 0.25: a snapshot taken while the head turns shows the pose of a quarter second
    before the request (the head having been told to go the other way since), stamped X-Exposure-Time."""
    from drivers.camera import HttpSnapshotCamera, exposure_of
    rig, renderer, head, server, client = served
    rig.camera.latency_s = 0.25
    with head.lock:
        head.pan.speed = 300.0
        head.pan.set_velocity(-300.0)
    time.sleep(0.45)
    with head.lock:
        head.pan.set_velocity(300.0)        # turning back: what the camera shows is from before this
    cam = HttpSnapshotCamera(f"http://{server.server_address[0]}:{server.server_address[1]}/snapshot.png")
    try:
        asked_wall, asked = time.time(), head.clock()
        img = cam.snapshot()
        answered_wall = time.time()
    finally:
        cam.close()
    exposed_wall = exposure_of(img)
    assert exposed_wall is not None and asked_wall - 0.251 < exposed_wall < answered_wall - 0.249, \
        (exposed_wall - asked_wall, answered_wall - asked_wall)
    exposed = head.clock() - (time.time() - exposed_wall)        # the same moment on the head's clock
    diff = {k: np.abs(img.astype(float) - renderer.render_head(head, t).astype(float)).mean()
            for k, t in (("at its exposure", exposed), ("at the request", asked))}
    assert diff["at its exposure"] < 0.5 and diff["at the request"] > 5 * diff["at its exposure"] + 1, diff
    rig.camera.stamps = False
    assert "x-exposure-time" not in client.get("/snapshot.jpg").headers
    with head.lock:
        head.pan.halt()


def test_the_cameras_timing_keys_are_checked_by_name():
    from calibration.errors import ConfigError
    from drivers.sim.simulator import Simulator
    from tests.small_rigs import small_rig
    for bad, key in (({"latency_s": -0.1}, "camera.latency_s"), ({"exposure_s": "long"}, "camera.exposure_s"),
                     ({"stamps": "yes"}, "camera.stamps")):
        with pytest.raises(ConfigError) as e:
            small_rig(**bad)
        assert e.value.key == key, (bad, e.value.key)
    rig = small_rig(latency_s=0.2, exposure_s=0.02, stamps=False)
    assert (rig.camera.latency_s, rig.camera.exposure_s, rig.camera.stamps) == (0.2, 0.02, False)
    sim = Simulator(rig)
    try:
        with pytest.raises(ConfigError) as e:
            sim.set_camera(latency_s=-1.0)
        assert e.value.key == "camera.latency_s"
        with pytest.raises(ConfigError) as e:
            sim.set_camera(frame_rate=5)
        assert e.value.key == "frame_rate"
        sim.set_camera(latency_s=0.1, stamps=True)
        assert (sim.rig.camera.latency_s, sim.rig.camera.stamps) == (0.1, True)
    finally:
        sim.close()
