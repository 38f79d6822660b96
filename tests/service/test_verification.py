"""Verification runs and schedules on the simulator under a running service (spec sections 7 and 8).

The head is the half-size example rig (tests/small_rigs.py: 640x480) served over TCP with its HTTP
camera; the active calibration is uploaded as test_api.py does. The simulator's truth is changed
under the running service (``Simulator.disturb``) as a knock or wear would, and the service sees only
the commanded steps and the camera's images.
"""

from __future__ import annotations

import json
import math
import time

import cv2
import numpy as np
import pytest

from tests.service.conftest import Live, Sim, make_config
from tests.small_rigs import small_rig

HEAD = "ptu1"
ADMIN, VIEWER = "admin-token-0123456789", "viewer-token-0123456789"


@pytest.fixture
def small_sim():
    from drivers.sim.simulator import Simulator
    started = []

    def make(**rig):
        r = small_rig(**rig)
        sim = Simulator(r)
        started.append(sim)
        h, p = sim.start_tcp("127.0.0.1", 0)
        ch, cp = sim.start_camera("127.0.0.1", 0)
        return Sim(sim, f"socket://{h}:{p}", f"http://{ch}:{cp}/snapshot.png", r)
    yield make
    for s in started:
        s.close()


def upload(live, model, **extra) -> str:
    from calibration.result import jsonable, result_from_model
    result = jsonable(result_from_model(model, head=HEAD, rms_px=0.05, stations=25, **extra))
    r = live.client.put(f"/heads/{HEAD}/calibration", json=result)
    assert r.status_code == 200, r.text
    return r.json()["id"]


def wait_run(c, rid, timeout=60):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        j = c.get(f"/calibrations/{rid}").json()
        if j["state"] not in ("queued", "running"):
            return j
        time.sleep(0.2)
    raise AssertionError(f"run {rid} did not finish")


def run_number(rid: str) -> int:
    return int(rid.split("-")[1])


def newest_run(c) -> int:
    runs = c.get(f"/heads/{HEAD}/calibrations").json()["runs"]
    return max((run_number(r["id"]) for r in runs), default=0)


def wait_verification(c, after_run: int, timeout=40) -> dict:
    """The first verification of a run newer than ``after_run`` to finish, with its run view."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        rows = [v for v in c.get(f"/heads/{HEAD}/verifications").json() if run_number(v["run"]) > after_run]
        if rows:
            v = min(rows, key=lambda v: run_number(v["run"]))
            return {**v, "view": c.get(f"/calibrations/{v['run']}").json()}
        time.sleep(0.2)
    raise AssertionError(f"no verification after run r-{after_run} within {timeout} s")


def projected_truth(rig, object_points, ps, ts):
    """Where the rig's truth puts board corners at these steps: composed from the rig's own matrices (not
    HeadModel) and projected by OpenCV."""
    h = rig.head
    pan, tilt = h.pan_scale * ps + h.pan_offset, h.tilt_scale * ts + h.tilt_offset
    c, s = math.cos(pan), math.sin(pan)
    T5 = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    c, s = math.cos(tilt), math.sin(tilt)
    T4 = np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])
    T_cam_world = np.linalg.inv(T5 @ T4 @ rig.T_tilt_cam) @ rig.T_base_world
    rvec, _ = cv2.Rodrigues(T_cam_world[:3, :3])
    px, _ = cv2.projectPoints(object_points.reshape(-1, 1, 3), rvec, T_cam_world[:3, 3], rig.camera.K, rig.camera.dist)
    return px.reshape(-1, 2)


def test_an_unchanged_head_verifies_ok_with_the_calibrations_own_pointing_error(small_sim, serve_factory):
    """The active calibration is slightly off, as every calibration is (T8 turned 0.04 deg, the principal point
    0.3 px, the pan scale 1e-4): the run says ok, and its pointing error is that calibration's error against
    the rig's truth projected independently here, within the detection noise."""
    from calibration.transforms import T_from_R_t, matrix_from_rotvec
    s = small_sim()
    live = serve_factory(make_config([s]))
    live.wait_connected(HEAD)
    c = live.client
    r = c.post(f"/heads/{HEAD}/calibrations", json={"kind": "verify"})
    assert r.status_code == 409 and r.json()["error"] == "no_calibration", r.text   # nothing to verify yet

    truth = s.rig.model()
    K = truth.K.copy()
    K[0, 2] += 0.3
    active = truth.copy(K=K, pan_scale=truth.pan_scale * (1 + 1e-4),
                        T_tilt_cam=truth.T_tilt_cam @ T_from_R_t(matrix_from_rotvec(np.radians([0.04, 0.0, 0.0]))))
    cid = upload(live, active)
    for bad, key in (({"kind": "verify", "stations": 4}, "stations"), ({"kind": "verify", "stations": 10}, "stations"),
                     ({"kind": "verify", "pan_range_deg": [-10, 10]}, "pan_range_deg"),
                     ({"kind": "verify", "activate": True}, "activate"), ({"kind": "check"}, None),
                     ({"kind": "calibrate", "drift_px": 2}, "drift_px")):
        r = c.post(f"/heads/{HEAD}/calibrations", json=bad)
        assert r.status_code == 422, (bad, r.text)
        if key is not None:
            assert r.json().get("key") == key and key in r.json()["detail"], r.text
    assert c.post(f"/heads/{HEAD}/calibrations", json={"kind": "verify", "calibration": "c-99"}).status_code == 404
    assert s.sim.head.steps(time.monotonic()) == (0, 0)   # none of the refusals moved the head

    r = c.post(f"/heads/{HEAD}/calibrations", json={"kind": "verify", "stations": 5})
    assert r.status_code == 202, r.text
    assert r.json()["kind"] == "verify" and r.json()["params"]["calibration"] == cid
    done = wait_run(c, r.json()["id"])
    assert done["state"] == "succeeded", done["error"]
    res = done["result"]
    assert done["kind"] == "verify" and res["kind"] == "verify" and res["calibration"] == cid
    assert {"stations", "pointing_error_px", "reprojection_rms_px", "drift", "verdict"} <= set(res)
    assert set(res["drift"]) == {"pan_scale_rel", "tilt_scale_rel", "pan_offset_deg", "tilt_offset_deg"}
    assert res["verdict"] == "ok", res["message"]
    assert res["stations"] == 5

    # independently: the active calibration's prediction against the truth for the board's corners in view
    board = s.rig.board.corners_world()
    medians = []
    for row in res["stations_detail"]:
        ps, ts = row["pan_steps"], row["tilt_steps"]
        true_px = projected_truth(s.rig, board, ps, ts)
        inside = ((true_px > 5) & (true_px < [635, 475])).all(axis=1)
        e = np.linalg.norm(active.project_steps(board[inside], ps, ts) - true_px[inside], axis=1)
        medians.append(np.median(e))
        assert row["pointing_median_px"] == pytest.approx(np.median(e), abs=0.1), row
    assert 0.25 < np.median(medians) < 0.9                       # the calibration's own error is what it sees
    assert res["pointing_error_px"]["median"] == pytest.approx(np.median(medians), abs=0.1)
    assert res["reprojection_rms_px"] < 0.15                     # far above the detector's noise

    head = c.get(f"/heads/{HEAD}").json()
    assert head["verification"]["verdict"] == "ok" and head["verification"]["run"] == done["id"]
    assert head["verification"]["median_px"] == pytest.approx(res["pointing_error_px"]["median"])
    metrics = c.get("/metrics").text
    assert f'pantilt_verification_pointing_error_px{{head="{HEAD}"}} {res["pointing_error_px"]["median"]}' in metrics
    assert f'pantilt_verification_drifted{{head="{HEAD}"}} 0.0' in metrics
    kinds = [json.loads(line[6:])["type"] for line in c.get(f"/calibrations/{done['id']}/events").text.splitlines()
             if line.startswith("data: ")]
    assert kinds[0] == "started" and kinds.count("station") == 5 and kinds[-2:] == ["done", "finished"]
    assert c.get(f"/calibrations/{done['id']}/stations/0/image").headers["content-type"] == "image/jpeg"


DISTURBANCES = [
    ({"pan_scale_rel": 0.003}, lambda d: d["pan_scale_rel"] == pytest.approx(0.003, abs=3e-4)),
    ({"camera_rotvec_deg": [0.0, 0.2, 0.0]}, lambda d: abs(d["pan_offset_deg"]) == pytest.approx(0.2, abs=0.03)),
    ({"tilt_lost_steps": 10}, lambda d: d["tilt_offset_deg"] == pytest.approx(-math.degrees(10 * 8.976e-4), abs=0.01)),
]


@pytest.mark.parametrize("disturbance, check", DISTURBANCES, ids=["pan-scale-0.3%", "camera-turned-0.2deg",
                                                                   "tilt-lost-10-steps"])
def test_a_scheduled_verification_catches_a_change_of_the_truth(small_sim, serve_factory, disturbance, check):
    s = small_sim()
    live = serve_factory(make_config([s]))
    live.wait_connected(HEAD)
    c = live.client
    cid = upload(live, s.rig.model())
    schedule = {"kind": "verify", "every": "1h", "quiet": "0s", "stations": 5, "drift_px": 1.0, "on_drift": "notify"}
    assert c.put(f"/heads/{HEAD}/schedules", json=[schedule]).status_code == 200
    r = c.post(f"/heads/{HEAD}/schedules/0/run")                    # before the change: run now
    assert r.status_code == 202 and r.json()["kind"] == "verify", r.text
    before = wait_verification(c, 0)
    assert before["verdict"] == "ok" and before["calibration"] == cid, before
    assert before["view"]["params"]["schedule"] == 0 and before["view"]["params"]["trigger"] == "run now"

    s.sim.disturb(**disturbance)
    r = c.put(f"/heads/{HEAD}/schedules", json=[{**schedule, "every": "1s"}])
    assert r.status_code == 200 and r.json()[0]["every"] == "1s", r.text
    after = wait_verification(c, run_number(before["run"]))      # the schedule's own, after the change
    assert after["view"]["params"]["trigger"] == "every 1s"
    res = after["view"]["result"]
    assert after["verdict"] == "drifted", res["message"]
    assert check(res["drift"]), res["drift"]
    assert res["reprojection_rms_px"] < 0.15         # the camera still sees sharply: it is the head that moved
    head = c.get(f"/heads/{HEAD}").json()["verification"]
    assert head["verdict"] == "drifted" and run_number(head["run"]) >= run_number(after["run"])
    assert f'pantilt_verification_drifted{{head="{HEAD}"}} 1.0' in c.get("/metrics").text
    status = c.get(f"/heads/{HEAD}/schedules").json()[0]["status"]
    assert status["last_started"] is not None and status["source"] == "stored"


def test_recalibrate_restores_pointing_and_keeps_the_old_calibration_when_the_new_one_cant_be_had(
        small_sim, serve_factory):
    """The camera turns 0.2 deg in its mount. A verification says drifted; with on_drift = "recalibrate" a
    calibration run keeping the active intrinsics follows, then a verification of the new calibration, which is
    activated because it points better: back to the error from before the knock. When the calibration can't be
    had (here: its plan beyond the head's limits), the old calibration stays active and the event says why."""
    s = small_sim()
    live = serve_factory(make_config([s]))
    live.wait_connected(HEAD)
    c = live.client
    seen = []
    live.service.bus.listen(lambda ev: seen.append(ev) if ev.get("type") in ("recalibration", "drift") else None)
    old = upload(live, s.rig.model())
    schedule = {"kind": "verify", "every": "7d", "stations": 5, "on_drift": "recalibrate",
                "pan_range_deg": [-200, 200], "tilt_range_deg": [-12, 12], "calibrate_stations": 9}
    assert c.put(f"/heads/{HEAD}/schedules", json=[schedule]).status_code == 200
    c.post(f"/heads/{HEAD}/schedules/0/run")
    before = wait_verification(c, 0)
    assert before["verdict"] == "ok"

    s.sim.disturb(camera_rotvec_deg=[0.0, 0.2, 0.0])
    c.post(f"/heads/{HEAD}/schedules/0/run")
    drifted = wait_verification(c, run_number(before["run"]))
    assert drifted["verdict"] == "drifted" and drifted["median_px"] > 1.0
    kept = wait_event(seen, "recalibration", state="kept")
    assert kept["calibration"] == old and "could not start" in kept["message"] and "pan" in kept["message"], kept
    assert any(e["type"] == "drift" and e["action"] == "recalibrate" for e in seen)
    assert c.get(f"/heads/{HEAD}").json()["calibration"] == old
    assert c.get(f"/heads/{HEAD}").json()["verification"]["verdict"] == "drifted"

    schedule["pan_range_deg"] = [-20, 20]
    assert c.put(f"/heads/{HEAD}/schedules", json=[schedule]).status_code == 200
    t0 = time.monotonic()
    c.post(f"/heads/{HEAD}/schedules/0/run")
    done = wait_event(seen, "recalibration", state="activated", timeout=90)
    took = time.monotonic() - t0
    print(f"\nverify + recalibrate (9 stations) + verify: {took:.1f} s")
    verify_run, cal_run, check_run = done["runs"]
    cal = c.get(f"/calibrations/{cal_run}").json()
    assert cal["kind"] == "calibrate" and cal["params"]["intrinsics_from"] == old and cal["params"]["activate"] is False
    assert cal["result"]["K"] == c.get(f"/heads/{HEAD}/calibrations/{old}").json()["K"]     # the intrinsics kept
    new = done["calibration"]
    head = c.get(f"/heads/{HEAD}").json()
    assert head["calibration"] == new != old
    after = c.get(f"/calibrations/{check_run}").json()["result"]
    assert after["calibration"] == new and after["verdict"] == "ok"
    # back to the pointing error from before the knock (both are the detection noise, ~0.05 px)
    assert after["pointing_error_px"]["median"] < before["median_px"] + 0.05
    assert head["verification"]["run"] == check_run and head["verification"]["verdict"] == "ok"
    assert done["median_px_before"] > 1.0 and done["median_px_after"] == after["pointing_error_px"]["median"]
    status = c.get(f"/heads/{HEAD}/schedules").json()[0]["status"]
    assert status["state"] == "idle" and status["recalibration"]["state"] == "activated"


def wait_event(seen, kind, timeout=30, **match):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for ev in list(seen):
            if ev.get("type") == kind and all(ev.get(k) == v for k, v in match.items()):
                return ev
        time.sleep(0.1)
    raise AssertionError(f"no {kind} event {match} within {timeout} s: {seen}")
