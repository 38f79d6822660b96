"""Several heads follow one target (spec section 12, ``POST /targets/track``) on the real app against three
simulated FLIR heads over TCP, in one world (the board's frame).

``a`` stands where drivers/sim/rigs/ptu-d46.toml does, ``b`` where pelco-d-side.toml does (40 degrees round
the board), both with half-size cameras (640x480) that render the moving ArUco marker; ``c`` stands 35
degrees round the other way and has no camera: it can't see the target, it only follows the world point.
Each head's calibration is its rig's truth. What the heads do is measured outside the service: in ``a``'s
and ``b``'s rendered images by OpenCV's own detector, and for ``c`` from the simulator's truth (where the
target is, where ``c`` really points).
"""

from __future__ import annotations

import copy
import math
import threading
import time
import tomllib

import cv2
import httpx
import numpy as np
import pytest

from calibration import synthetic_heads as sh
from calibration import triangulation as tr
from drivers.sim.rig import rig_from_mapping
from drivers.sim.simulator import Simulator
from pantilt_service.app import create_app
from pantilt_service.config import Config, HeadConfig, ServerConfig
from tests.conftest import RIGS
from tests.harness import wait_for
from tests.service.conftest import Live, truth_result
from tests.service.track_checks import image_error, wait_state

PATH = [[0.75, 0.45, -0.7], [1.75, 0.45, -0.7]]     # metres, world: between the heads and the board
SPEED = 0.12                                       # m/s: 3.5 to 5 deg/s as the heads see it
WIDTH = 640


def _half(table: dict) -> dict:
    t = copy.deepcopy(table)
    K = np.array(t["camera"]["K"], float)
    K[:2] /= 2
    t["camera"].update(width=t["camera"]["width"] // 2, height=t["camera"]["height"] // 2, K=K.tolist())
    return t


def _rigs():
    ptu = tomllib.loads((RIGS / "ptu-d46.toml").read_text())
    side = tomllib.loads((RIGS / "pelco-d-side.toml").read_text())
    a = _half(ptu)
    b = copy.deepcopy(a)
    b["camera"], b["T_base_world"] = _half(side)["camera"], side["T_base_world"]
    moved = sh.moved_about(rig_from_mapping(a).model(), math.radians(-35), [0.7, 0.5, 0.0]).T_base_world
    c = copy.deepcopy(a)
    c["T_base_world"] = {"rotvec": cv2.Rodrigues(moved[:3, :3])[0].ravel().tolist(), "t": moved[:3, 3].tolist()}
    return {"a": rig_from_mapping(a), "b": rig_from_mapping(b), "c": rig_from_mapping(c)}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    rigs, sims, heads = _rigs(), {}, []
    for hid, rig in rigs.items():
        sim = sims[hid] = Simulator(rig)
        h, p = sim.start_tcp()
        camera = None
        if hid != "c":
            ch, cp = sim.start_camera()
            camera = f"http://{ch}:{cp}/snapshot.png"
        heads.append(HeadConfig(id=hid, protocol="flir-ptu", port=f"socket://{h}:{p}", baudrate=rig.head.baudrate,
                                camera=camera, board=rig.board, timeout=0.5))
    heads.append(HeadConfig(id="bare", protocol="flir-ptu", port="socket://127.0.0.1:9", timeout=0.2))
    app = create_app(Config(server=ServerConfig(), heads=heads, tokens=[]),
                     store_path=tmp_path_factory.mktemp("together") / "pantilt.db")
    lv = Live(app)
    for hid in rigs:
        lv.wait_connected(hid)
        assert lv.client.put(f"/heads/{hid}/calibration", json=truth_result(sims[hid], hid)).status_code == 200
    lv.sims, lv.models = sims, {h: r.model() for h, r in rigs.items()}
    lv.events = []
    lv.service.bus.listen(lambda e: lv.events.append(e) if e.get("type") == "track" else None)
    yield lv
    lv.stop()
    for s in sims.values():
        s.close()


@pytest.fixture
def home(live):
    def go():
        live.client.delete("/targets/track")
        for s in live.sims.values():
            s.set_targets([])
        for h in live.sims:
            assert live.client.post(f"/heads/{h}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
        for h in live.sims:
            live.wait_idle(h)
    go()
    yield
    go()


def _moving_marker(live):
    for h in ("a", "b"):
        live.sims[h].set_targets([{"id": 7, "size_m": 0.08, "path": PATH, "speed_m_s": SPEED, "loop": False,
                                   "start_s": 0.5}])


def _wait(client, states, timeout=10.0) -> dict:
    return wait_state(client, "/targets/track", states, timeout)


def _off_axis_deg(live, head: str, world, steps=None) -> float:
    """How far from ``head``'s optical axis (its principal point) the world point really is, degrees (with the
    head where it is, or at ``steps``)."""
    m = live.models[head]
    steps = np.array(live.sims[head].head.steps(time.monotonic()) if steps is None else steps, float)
    px = tr.pixels_at_steps(m, np.asarray(world, float)[None], steps)[0]
    return math.degrees(math.atan(np.linalg.norm(px - m.principal_point) / m.K[0, 0]))


def test_two_heads_follow_one_marker_a_head_without_a_camera_points_at_it_and_a_halt_ends_it(live, home):
    c = live.client
    _moving_marker(live)
    r = c.post("/targets/track", json={"heads": ["a", "b", "c"], "target": {"marker": 7}})
    assert r.status_code == 202, r.text
    assert r.json()["state"] == "acquiring" and set(r.json()["heads"]) == {"a", "b", "c"}
    s = _wait(c, ("tracking",))
    assert s["state"] == "tracking", s
    errors, off_c, unfollowed_c, world_err = {"a": [], "b": []}, [], [], []
    start = {h: live.sims[h].head.steps()[0] for h in live.sims}
    c_start = live.sims["c"].head.steps()
    time.sleep(1.5)                                       # the pursuit settles on the target's motion
    done = threading.Event()

    def blind_head():          # c's aim and the world point, against the truth, five times a second
        with httpx.Client(base_url=live.url + "/api/v1", timeout=15) as own:
            while not done.wait(0.2):
                truth = live.sims["a"].truth()["targets"][0]["world"]
                off_c.append(_off_axis_deg(live, "c", truth))
                unfollowed_c.append(_off_axis_deg(live, "c", truth, c_start))
                world_err.append(np.linalg.norm(np.subtract(own.get("/targets/track").json()["world"], truth)))
    sampler = threading.Thread(target=blind_head)
    sampler.start()
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        for h in ("a", "b"):
            errors[h].append(image_error(c, h, np.array(s["heads"][h]["hold_pixel"])))
    done.set()
    sampler.join()
    view = c.get("/targets/track").json()
    assert view["state"] == "tracking" and view["fixes"] >= 5, view
    # the heads turned with the target (unfollowed, it would leave a's view to the right, and c's)
    assert all(abs(live.sims[h].head.steps()[0] - start[h]) > 20 for h in ("a", "c")), start
    for h in ("a", "b"):
        seen = [e for e in errors[h] if e is not None]
        assert len(seen) >= 0.6 * len(errors[h]), (h, errors[h])
        rms = math.sqrt(np.mean(np.square(seen)))
        # on a quiet machine a few pixels; with ~1 s from exposure to detection on a busy one (2 frames a
        # second, two cameras rendering in this process) up to a tenth of the width, where the unfollowed
        # marker would be out of the image
        assert rms < 0.15 * WIDTH and max(seen) < 0.25 * WIDTH, (h, rms, seen)
    # the head that sees nothing points at the world point: within 4.5 degrees (median; seen 0.9-1.8 on a busy
    # machine, 3.2 once in a suite run, where c lags by the load's exposure-to-command time), never 8, and at a
    # third or less of where the point would be from c standing where it was (the target crosses 25 degrees)
    assert np.median(off_c) < 4.5 and max(off_c) < 8.0, off_c
    assert np.median(off_c) < np.median(unfollowed_c) / 3, (off_c, unfollowed_c)
    # the world point follows the marker: within 15 cm (median; its lag behind the moving truth, which grows
    # with the load's exposure-to-fix time: 10.3 cm once in a suite run against a 10 cm bound) while the marker
    # travels 36 cm
    assert np.median(world_err) < 0.15, world_err
    cov = np.array(view["covariance"])
    assert cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert view["heads"]["c"]["sees"] is False and view["heads"]["a"]["sees"] is True

    # a halt on one head ends the track: every head comes to rest and stays
    assert c.post("/heads/b/halt").status_code == 200
    s = _wait(c, ("stopped", "lost"), timeout=3.0)
    assert s["state"] == "stopped" and "halt" in s["reason"] and "head b" in s["reason"], s
    wait_for(lambda: all(f["state"] == "stopped" for f in c.get("/targets/track").json()["heads"].values()),
             3.0, what="every head's part of the track to end")
    for h in live.sims:
        live.wait_idle(h, timeout=3.0)
    at = {h: live.sims[h].head.steps() for h in live.sims}
    time.sleep(0.6)                                     # past the dead-man: nothing moves them again
    assert {h: live.sims[h].head.steps() for h in live.sims} == at
    assert any(e.get("track") == s["id"] and e["state"] == "stopped" for e in live.events)


@pytest.mark.parametrize("body, status, words", [
    ({"heads": ["a"], "target": {"marker": 7}}, 422, "heads"),
    ({"heads": ["a", "a"], "target": {"marker": 7}}, 422, "named twice"),
    ({"heads": ["a", "nosuch"], "target": {"marker": 7}}, 404, "nosuch"),
    ({"heads": ["a", "bare"], "target": {"marker": 7}}, 409, "bare"),
    ({"heads": ["a", "c"], "target": {"marker": 7}}, 404, "camera"),
    ({"heads": ["a", "b"], "target": {"pixel": [10, 10]}}, 422, "clicked region"),
])
def test_bad_requests_are_refused_and_move_no_head(live, body, status, words):
    before = {h: live.sims[h].head.steps() for h in live.sims}
    r = live.client.post("/targets/track", json=body)
    assert r.status_code == status and words in r.text, (r.status_code, r.text)
    time.sleep(0.1)
    assert {h: live.sims[h].head.steps() for h in live.sims} == before


def test_external_detections_per_head_are_triangulated_and_a_newer_move_ends_the_track(live, home):
    """A detector posts each head's pixels with their exposures: the point is where the rays cross. Then an
    operator moves one head: the track ends there, and that head goes where it was sent."""
    c = live.client
    X = [0.8, 0.45, -0.7]
    assert c.post("/targets/track", json={"heads": ["a", "b", "c"], "target": "external"}).status_code == 202

    def detections():
        for h in ("a", "b"):
            t = time.time()
            steps = np.array(live.sims[h].head.steps(time.monotonic()), float)
            px = tr.pixels_at_steps(live.models[h], np.array([X]), steps)[0]
            r = c.post("/targets/track/detections", json={"head": h, "time": t, "pixel": [float(v) for v in px]})
            assert r.status_code == 202, r.text
    detections()
    s = _wait(c, ("tracking",))
    # the first fix is of heads at rest: where the rays cross, to the millimetre
    assert s["fixes"] == 1 and np.linalg.norm(np.subtract(s["last_fix"]["world"], X)) < 0.005, s
    for _ in range(2):
        time.sleep(0.05)
        detections()
    s = wait_for(lambda: (v := c.get("/targets/track").json())["fixes"] >= 3 and v, 3, what="two more fixes")
    # the heads follow from the first fix on, and a later detection's steps are the service's estimate at its
    # exposure (its poll history), which trails the simulator's truth by up to a poll's motion: centimetres at 1 m
    # (2.6 and 7.5 cm seen on a loaded machine)
    assert np.linalg.norm(np.subtract(s["last_fix"]["world"], X)) < 0.15, s
    r = c.post("/targets/track/detections", json={"head": "bare", "time": time.time(), "pixel": [1, 1]})
    assert r.status_code == 404 and "bare" in r.text

    assert c.post("/heads/a/move", json={"pan_steps": -200, "tilt_steps": 0}).status_code == 202
    s = _wait(c, ("stopped", "lost"), timeout=3.0)
    assert s["state"] == "stopped" and "superseded" in s["reason"] and "head a" in s["reason"], s
    live.wait_idle("a")
    assert abs(live.sims["a"].head.steps()[0] + 200) <= 1
