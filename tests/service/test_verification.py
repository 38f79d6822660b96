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

import numpy as np
import pytest

from tests.harness import Live, Sim, make_config
from tests.small_rigs import small_rig_table
from tests.truth import projected_truth

HEAD = "ptu1"
ADMIN, VIEWER = "admin-token-0123456789", "viewer-token-0123456789"


#: a quicker head than the example's (its moves take a quarter of the time, the line 4x the bytes a second):
#: runs of five stations in a few seconds
FAST_HEAD = {"max_speed": 12000, "acceleration": 48000, "baudrate": 38400}


@pytest.fixture
def small_sim(sim_factory):
    def make(scene=None):
        return sim_factory(rig=small_rig_table(scene=scene), **FAST_HEAD)
    return make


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
    live.service.scheduler.clock = lambda: time.time() + 3700     # an hour and more later: the schedule is due
    after = wait_verification(c, run_number(before["run"]))      # the schedule's own, after the change
    assert after["view"]["params"]["trigger"] == "every 1h"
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
    assert done["median_px_before"] > 1.0 and done["median_px_after"] < before["median_px"] + 0.05
    # the new calibration was checked where the drifted one was: the medians compare on the same stations
    drifted_at = [(r["pan_steps"], r["tilt_steps"]) for r in
                  c.get(f"/calibrations/{verify_run}").json()["result"]["stations_detail"]]
    assert [(r["pan_steps"], r["tilt_steps"]) for r in after["stations_detail"]] == drifted_at
    assert done["stations_compared"] >= 3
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


def test_a_due_run_waits_for_the_operator_and_for_a_run_going_and_says_so(small_sim, serve_factory):
    s = small_sim()
    live = serve_factory(make_config([s]))
    live.wait_connected(HEAD)
    c = live.client
    seen = []
    live.service.bus.listen(lambda ev: seen.append({**ev, "t": time.monotonic()}) if ev.get("type") == "schedule"
                            else None)
    upload(live, s.rig.model())
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 200}).status_code == 202
    moved = time.monotonic()
    r = c.put(f"/heads/{HEAD}/schedules", json=[{"every": "5m", "quiet": "4s", "stations": 5}])
    assert r.status_code == 200, r.text
    live.service.scheduler.clock = lambda: time.time() + 301     # five minutes later: due
    waiting = wait_event(seen, "schedule", state="waiting")
    assert "operator moved the head" in waiting["message"] and "4s" in waiting["message"], waiting
    status = c.get(f"/heads/{HEAD}/schedules").json()[0]["status"]
    assert status["state"] == "waiting" and "operator" in status["message"]
    running = wait_event(seen, "schedule", state="running", timeout=15)
    assert running["t"] - moved >= 4.0          # not before the head was left alone for the quiet time
    first = running["run"]
    assert c.get(f"/calibrations/{first}").json()["params"]["trigger"] == "every 5m"
    wait_run(c, first)

    # a run going (here an admin's own verification) is never interrupted: the due schedule waits for it
    seen.clear()
    mine = c.post(f"/heads/{HEAD}/calibrations", json={"kind": "verify", "stations": 5})
    assert mine.status_code == 202, mine.text
    mine = mine.json()["id"]
    live.service.scheduler.clock = lambda: time.time() + 700     # five minutes after the first: due again, meanwhile
    waiting = wait_event(seen, "schedule", state="waiting")
    assert f"run {mine} is going" in waiting["message"], waiting
    assert c.post(f"/heads/{HEAD}/schedules/0/run").status_code == 409      # nor does run-now
    done = wait_run(c, mine)
    assert done["state"] == "succeeded"
    nxt = wait_event(seen, "schedule", state="running", timeout=15)
    assert run_number(nxt["run"]) > run_number(mine)
    nxt_run = c.get(f"/calibrations/{nxt['run']}").json()
    assert nxt_run["created"] >= done["finished"]


def test_after_a_reset_the_head_is_verified(small_sim, serve_factory):
    """The tilt axis loses 10 steps: drifted. The unit is power-cycled (its link drops and it re-homes, which
    finds the lost steps): the schedule "after = reset" verifies it again, and the calibration holds."""
    s = small_sim()
    live = serve_factory(make_config([s]))
    live.wait_connected(HEAD)
    c = live.client
    upload(live, s.rig.model())
    assert c.put(f"/heads/{HEAD}/schedules", json=[{"after": "reset", "quiet": "0s", "stations": 5}]).status_code == 200
    s.sim.disturb(tilt_lost_steps=10)
    time.sleep(1.5)
    assert c.get(f"/heads/{HEAD}/verifications").json() == []          # nothing is due without a reset
    r = c.post(f"/heads/{HEAD}/schedules/0/run")
    lost = wait_verification(c, 0)
    assert lost["verdict"] == "drifted"

    with s.sim.head.lock:                                              # the power cycle
        s.sim.head.pan.set_position(0)
        s.sim.head.tilt.set_position(0)
    for link in list(s.sim.links):
        link.close()
    again = wait_verification(c, run_number(lost["run"]), timeout=40)
    assert again["view"]["params"]["trigger"].startswith("after reset"), again["view"]["params"]
    assert again["verdict"] == "ok", again["view"]["result"]["message"]
    assert s.sim.truth()["tilt_lost_steps"] == 0


def test_schedules_are_validated_kept_across_a_restart_and_only_admins_change_them(small_sim, tmp_path):
    from pantilt_service.app import create_app
    s = small_sim()
    config = make_config([s], tokens={ADMIN: "admin", VIEWER: "viewer"})
    config.heads[0].schedules = [{"every": "6h", "stations": 7}]   # [[heads.schedules]] as the file has it
    db = tmp_path / "p.db"
    live = Live(create_app(config, store_path=db), token=ADMIN)
    try:
        c = live.client
        got = c.get(f"/heads/{HEAD}/schedules").json()
        assert [{k: v for k, v in g.items() if k != "status"} for g in got] == [
            {"index": 0, "kind": "verify", "every": "6h", "stations": 7, "on_drift": "notify", "drift_px": 1.0}]
        assert got[0]["status"]["source"] == "config" and got[0]["status"]["next_due"] is not None
        for bad, key in (([{"every": "6 hours"}], "schedules[0].every"), ([{"cron": "0 3 * *"}], "schedules[0].cron"),
                         ([{"every": "1h"}, {"cron": "61 * * * *"}], "schedules[1].cron"),
                         ([{"every": "1h", "on_drift": "panic"}], "schedules[0].on_drift"),
                         ([{"every": "1h", "stations": 12}], "schedules[0].stations"),
                         ([{"kind": "fit", "every": "1h"}], "schedules[0].kind"),
                         ([{"stations": 7}], "schedules[0].every"), ({"every": "1h"}, "schedules"),
                         ([{"every": "1h", "bogus": 1}], "schedules[0].bogus")):
            r = c.put(f"/heads/{HEAD}/schedules", json=bad)
            assert r.status_code == 422 and r.json()["key"] == key, (bad, r.text)
        viewer = {"Authorization": f"Bearer {VIEWER}"}
        assert c.put(f"/heads/{HEAD}/schedules", json=[], headers=viewer).status_code == 403
        assert c.post(f"/heads/{HEAD}/schedules/0/run", headers=viewer).status_code == 403
        assert c.get(f"/heads/{HEAD}/schedules", headers=viewer).status_code == 200
        new = [{"kind": "verify", "cron": "30 2 * * mon-fri", "stations": 5, "on_drift": "recalibrate",
                "drift_px": 0.8}, {"kind": "calibrate", "every": "7d", "quiet": "10m"}]
        put = c.put(f"/heads/{HEAD}/schedules", json=new)
        assert put.status_code == 200, put.text
        assert c.put(f"/heads/{HEAD}/schedules", json=put.json()).status_code == 200   # what GET gives goes back
        assert c.post(f"/heads/{HEAD}/schedules/2/run").status_code == 404
        audit = c.get("/audit", params={"head": HEAD}).json()
        assert audit[0]["action"] == "schedules" and audit[0]["who"] == "admin-test"
    finally:
        live.stop()
    live = Live(create_app(config, store_path=db), token=ADMIN)      # the PUT outlasts a restart
    try:
        got = live.client.get(f"/heads/{HEAD}/schedules").json()
        assert [{k: v for k, v in g.items() if k not in ("status", "index")} for g in got] == [
            {**new[0]}, {"kind": "calibrate", "every": "7d", "quiet": "10m", "drift_px": 1.0}]
        assert got[0]["status"]["source"] == "stored"
    finally:
        live.stop()


def test_the_board_free_check_beside_the_board_and_without_it(small_sim, serve_factory, tmp_path):
    """On the rig with a textured surrounding: the first board-free verification takes the baseline (views a
    quarter turn away from the board); a 0.3 % pan scale change is then measured by both checks, side by side.
    With the board gone (the service's board setting no longer finds one) the board-free check alone gives
    the verdict."""
    import dataclasses

    from calibration.board import BoardSpec
    s = small_sim(scene={"texture": True, "seed": 5})
    db = tmp_path / "bf.db"
    live = serve_factory(make_config([s]), db=db)
    live.wait_connected(HEAD)
    c = live.client
    cid = upload(live, s.rig.model())
    body = {"kind": "verify", "stations": 5, "board_free": True}
    first = wait_run(c, c.post(f"/heads/{HEAD}/calibrations", json=body).json()["id"])
    assert first["state"] == "succeeded", first["error"]
    bf = first["result"]["board_free"]
    assert bf["baseline_taken"] and first["result"]["verdict"] == "ok"
    centre = bf["steps"][0]
    assert 1650 < abs(centre[0]) < 1850 and len(bf["steps"]) == 5     # a quarter turn from the board

    s.sim.disturb(pan_scale_rel=0.003)
    moved = wait_run(c, c.post(f"/heads/{HEAD}/calibrations", json=body).json()["id"])
    res = moved["result"]
    assert res["verdict"] == "drifted" and res["method"] == "board"
    assert res["drift"]["pan_scale_rel"] == pytest.approx(0.003, abs=3e-4)
    assert res["board_free"]["verdict"] == "drifted" and res["board_free"]["baseline"] == first["id"]
    # the board-free numbers are ~10x noisier than the board's (~150 features a view pair): within 4 sigma
    change, std = res["board_free"]["change"], res["board_free"]["change_std"]
    assert 1e-4 < std["pan_scale_rel"] < 6e-4 and 1e-4 < std["tilt_scale_rel"] < 6e-4
    assert abs(change["pan_scale_rel"] - 0.003) < 4 * std["pan_scale_rel"]
    assert abs(change["tilt_scale_rel"]) < 4 * std["tilt_scale_rel"]
    print(f"\n0.3 % pan scale: board {res['drift']['pan_scale_rel']:.5f} +- {res['drift_std']['pan_scale_rel']:.5f}, "
          f"board-free {res['board_free']['change']['pan_scale_rel']:.5f} "
          f"+- {res['board_free']['change_std']['pan_scale_rel']:.5f}")
    s.sim.restore()
    live.stop()

    other = make_config([s])
    other.heads[0].board = dataclasses.replace(BoardSpec(), dictionary="DICT_4X4_250")   # no such board in view
    live = serve_factory(other, db=db)
    live.wait_connected(HEAD)
    blind = wait_run(live.client, live.client.post(f"/heads/{HEAD}/calibrations",
                                                   json={"kind": "verify", "stations": 5}).json()["id"])
    assert blind["state"] == "succeeded", blind["error"]
    res = blind["result"]
    assert res["method"] == "board_free" and res["pointing_error_px"] is None and res["calibration"] == cid
    assert res["verdict"] == "ok" and "no board in view" in res["message"], res["message"]
    change, std = res["board_free"]["change"], res["board_free"]["change_std"]
    assert abs(change["pan_scale_rel"]) < 4 * std["pan_scale_rel"]
    assert abs(change["tilt_scale_rel"]) < 4 * std["tilt_scale_rel"]


def test_a_calibrate_schedule_on_an_uncalibrated_head_activates_a_calibration_that_passes_its_check(
        small_sim, serve_factory):
    s = small_sim()
    live = serve_factory(make_config([s]))
    live.wait_connected(HEAD)
    c = live.client
    seen = []
    live.service.bus.listen(lambda ev: seen.append(ev) if ev.get("type") == "recalibration" else None)
    assert c.put(f"/heads/{HEAD}/schedules", json=[{"kind": "calibrate", "cron": "0 3 * * sun", "stations": 9,
                                                    "pan_range_deg": [-20, 20], "tilt_range_deg": [-12, 12]}]
                 ).status_code == 200
    r = c.post(f"/heads/{HEAD}/schedules/0/run")
    assert r.status_code == 202 and r.json()["kind"] == "calibrate", r.text
    assert r.json()["params"]["stations"] == 9 and r.json()["params"]["activate"] is False
    done = wait_event(seen, "recalibration", timeout=60)
    assert done["state"] == "activated", done
    head = c.get(f"/heads/{HEAD}").json()
    assert head["calibration"] == done["calibration"]
    res = c.get(f"/heads/{HEAD}/calibration").json()
    assert res["model_check"]["ok"] and res["pan"]["scale"] == pytest.approx(s.rig.head.pan_scale, rel=2e-3)
