"""Changing a running simulator's truth: Simulator.disturb / restore, and the same over the camera's HTTP."""

import math
import time

import cv2
import httpx
import numpy as np
import pytest

from calibration.board import detect
from calibration.errors import ConfigError
from calibration.transforms import rotation_error_rad
from drivers.sim.simulator import Simulator
from tests.small_rigs import small_rig


@pytest.fixture
def sim():
    with Simulator(small_rig(noise=0.0, blur=0.0)) as s:
        yield s


def test_scale_and_lost_steps_change_where_the_axes_truly_are(sim):
    scale = sim.rig.head.pan_scale
    before = sim.head.true_angles(1000, 200)
    t = sim.disturb(pan_scale_rel=0.003)
    assert t["pan_scale"] == pytest.approx(scale * 1.003) and sim.head.true_angles(1000, 200)[0] == pytest.approx(
        before[0] * 1.003)
    sim.disturb(tilt_lost_steps=10)
    assert sim.head.true_angles(1000, 200)[1] == pytest.approx(before[1] - 10 * sim.rig.head.tilt_scale)
    assert sim.truth()["tilt_lost_steps"] == 10 and len(sim.truth()["disturbances"]) == 2
    # the live head (what the camera server renders) follows: its angles at its count are the disturbed ones
    assert sim.head.angles() == sim.head.true_angles(*sim.head.steps())
    # a reset re-homes the axis: the lost steps are found again, the scale error stays
    sim.head.tilt.set_position(0)
    assert sim.truth()["tilt_lost_steps"] == 0 and sim.truth()["pan_scale"] == pytest.approx(scale * 1.003)
    t = sim.restore()
    assert t["pan_scale"] == scale and t["disturbances"] == [] and sim.head.true_angles(1000, 200) == before


def test_a_camera_turn_moves_the_image_by_the_turn(sim):
    rig = sim.rig
    d0 = detect(sim.render(0, 0), rig.board)
    T8 = rig.T_tilt_cam.copy()
    sim.disturb(camera_rotvec_deg=[0.2, 0.0, 0.0])      # about the camera's x: the image moves up/down
    assert np.degrees(rotation_error_rad(rig.T_tilt_cam[:3, :3], T8[:3, :3])) == pytest.approx(0.2, abs=1e-9)
    d1 = detect(sim.render(0, 0), rig.board)
    common = np.intersect1d(d0.ids, d1.ids)
    shift = d1.pixels[np.searchsorted(d1.ids, common)] - d0.pixels[np.searchsorted(d0.ids, common)]
    f = rig.camera.K[1, 1]
    assert np.median(np.abs(shift[:, 1])) == pytest.approx(f * math.tan(math.radians(0.2)), rel=0.05)
    assert np.median(np.abs(shift[:, 0])) < 0.1
    sim.restore()
    assert np.array_equal(rig.T_tilt_cam, T8)
    d2 = detect(sim.render(0, 0), rig.board)
    assert np.allclose(d2.pixels, d0.pixels)


def test_bad_disturbances_are_refused_by_name(sim):
    for kwargs, key in (({"pan_scale_rel": float("nan")}, "pan_scale_rel"),
                        ({"tilt_scale_rel": -1.0}, "tilt_scale_rel"),
                        ({"pan_lost_steps": "3"}, "pan_lost_steps"),
                        ({"camera_rotvec_deg": [0.1, 0.2]}, "camera_rotvec_deg"),
                        ({"camera_rotvec_deg": [0, 0, True]}, "camera_rotvec_deg")):
        with pytest.raises(ConfigError) as e:
            sim.disturb(**kwargs)
        assert e.value.key == key
    assert sim.truth()["disturbances"] == []        # nothing half-applied


def test_the_caller_s_rig_is_not_the_simulator_s_truth():
    rig = small_rig()
    with Simulator(rig) as s:
        s.disturb(pan_scale_rel=0.01, camera_rotvec_deg=[0, 0, 1.0])
        assert rig.head.pan_scale == 8.976e-4 and s.rig.head.pan_scale != rig.head.pan_scale
        assert not np.array_equal(rig.T_tilt_cam, s.rig.T_tilt_cam)


def snapshot(client):
    r = client.get("/snapshot.png")
    assert r.status_code == 200
    return cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_GRAYSCALE)


def test_disturb_over_http_changes_what_the_camera_serves(sim):
    host, port = sim.start_camera("127.0.0.1", 0)
    time.sleep(sim.rig.head.settle_s)   # a head just made counts as just stopped: let it settle
    with httpx.Client(base_url=f"http://{host}:{port}", timeout=10) as c:
        before = detect(snapshot(c), sim.rig.board)
        t = c.get("/sim/truth").json()
        assert t["tilt_lost_steps"] == 0 and t["disturbances"] == []
        r = c.post("/sim/disturb", json={"tilt_lost_steps": 10})
        assert r.status_code == 200 and r.json()["tilt_lost_steps"] == 10
        after = detect(snapshot(c), sim.rig.board)
        common = np.intersect1d(before.ids, after.ids)
        dv = after.pixels[np.searchsorted(after.ids, common), 1] - before.pixels[np.searchsorted(before.ids, common), 1]
        # 10 steps short on tilt: the camera looks 0.51 deg lower than it counts, the board moves up in the image
        expect = sim.rig.camera.K[1, 1] * math.tan(10 * sim.rig.head.tilt_scale)
        assert np.median(np.abs(dv)) == pytest.approx(expect, rel=0.05)
        for body, key in (({"tilt_lost": 1}, "tilt_lost"), ({"pan_scale_rel": "x"}, "pan_scale_rel")):
            bad = c.post("/sim/disturb", json=body)
            assert bad.status_code == 400 and bad.json()["key"] == key and key in bad.json()["error"]
        assert c.post("/sim/disturb", content=b"{nope", headers={"content-type": "application/json"}).status_code == 400
        assert c.post("/sim/disturb", json=[1, 2]).status_code == 400
        assert c.get("/sim/truth").json()["tilt_lost_steps"] == 10       # the refused ones changed nothing
        assert c.post("/sim/restore").json()["disturbances"] == []
        assert np.allclose(detect(snapshot(c), sim.rig.board).pixels, before.pixels, atol=0.02)
        assert c.post("/sim/nothing").status_code == 404


def test_a_camera_server_without_a_simulator_has_no_controls():
    from drivers.sim.camera import Renderer
    from drivers.sim.camera_server import serve_camera
    from drivers.sim.motion import SimHead
    rig = small_rig()
    server = serve_camera(Renderer(rig), SimHead(rig.head), "127.0.0.1", 0)
    try:
        host, port = server.server_address[:2]
        with httpx.Client(base_url=f"http://{host}:{port}", timeout=10) as c:
            assert c.get("/sim/truth").status_code == 404
            assert c.post("/sim/disturb", json={"pan_scale_rel": 0.1}).status_code == 404
    finally:
        server.shutdown()
