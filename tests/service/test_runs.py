"""Calibration runs through the API: start to stored result with events, leases, cancel, restart, SIGKILL."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest

from tests.harness import Live, make_config

HEAD = "ptu1"
SMALL = {"pan_range_deg": [-20, 20], "tilt_range_deg": [-12, 12], "stations": 9}
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _wait_run(c, rid, timeout=90):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        j = c.get(f"/calibrations/{rid}").json()
        if j["state"] not in ("queued", "running"):
            return j
        time.sleep(0.3)
    raise AssertionError(f"run {rid} did not finish")


@pytest.mark.slow
def test_run_from_start_to_stored_result_with_events_then_restart(sim_factory, tmp_path):
    from pantilt_service.app import create_app
    sim = sim_factory("flir-ptu")
    db = tmp_path / "p.db"
    live = Live(create_app(make_config([sim]), store_path=db))
    try:
        live.wait_connected(HEAD)
        c = live.client
        c.post(f"/heads/{HEAD}/presets", json={"name": "home-ish", "pan_steps": 10, "tilt_steps": -10})
        r = c.post(f"/heads/{HEAD}/calibrations", json={**SMALL, "activate": True})
        assert r.status_code == 202, r.text
        run = r.json()
        rid = run["id"]
        assert run["state"] == "running" and run["head"] == HEAD and run["result"] is None

        events = []

        def listen():
            with httpx.Client(base_url=live.url + "/api/v1", timeout=60) as sc:
                with sc.stream("GET", f"/calibrations/{rid}/events") as resp:
                    for line in resp.iter_lines():
                        if line.startswith("data: "):
                            events.append(json.loads(line[6:]))
        t = threading.Thread(target=listen)
        t.start()
        time.sleep(0.5)
        # the head is leased: operators' moves are refused, state still readable
        h = c.get(f"/heads/{HEAD}").json()
        assert h["leased_by"] == rid
        for path, body in ((f"/heads/{HEAD}/move", {"pan_steps": 0}), (f"/heads/{HEAD}/home", None),
                           (f"/heads/{HEAD}/velocity", {"pan_deg_s": 1}),
                           (f"/heads/{HEAD}/presets/home-ish/goto", None), (f"/heads/{HEAD}/calibrations", SMALL)):
            r = c.post(path, json=body)
            assert r.status_code == 409 and r.json()["error"] == "busy" and rid in r.json()["detail"], (path, r.text)
        done = _wait_run(c, rid)
        t.join(10)
        assert not t.is_alive()   # the stream ends with the run
        assert done["state"] == "succeeded", done["error"]
        res = done["result"]
        assert res["format"] == "pantilt-calibration/1" and res["head"] == HEAD
        assert res["pan"]["scale"] == pytest.approx(sim.rig.head.pan_scale, rel=2e-3)
        assert res["rms_px"] < 1.0
        kinds = [e["type"] for e in events]
        assert kinds[0] == "started" and kinds[-1] == "finished" and "done" in kinds and "solving" in kinds
        stations = [e for e in events if e["type"] == "station"]
        assert len(stations) >= 6 and all("image" not in e and "detection" not in e for e in events)
        prog = [e["progress"] for e in events if "progress" in e]
        assert prog == sorted(prog) and prog[-1] == 1.0
        assert [e["seq"] for e in events] == sorted({e["seq"] for e in events})
        img = c.get(stations[0]["image_url"].removeprefix("/api/v1"))
        assert img.status_code == 200 and img.content[:2] == b"\xff\xd8"
        cid = done["calibration"]
        assert c.get(f"/heads/{HEAD}/calibration").json()["id"] == cid   # activate: true
        hist = c.get(f"/heads/{HEAD}/calibrations").json()
        assert hist["active"] == cid and hist["runs"][0]["id"] == rid and hist["runs"][0]["state"] == "succeeded"
        # replayed after the fact, the events are the same
        with httpx.Client(base_url=live.url + "/api/v1", timeout=10) as sc:
            replay = [json.loads(l[6:]) for l in sc.get(f"/calibrations/{rid}/events").text.splitlines()
                      if l.startswith("data: ")]
        assert [e["seq"] for e in replay] == [e["seq"] for e in events]
        # a reconnecting EventSource (Last-Event-ID) gets only what came after what it has
        with httpx.Client(base_url=live.url + "/api/v1", timeout=10) as sc:
            rest = [json.loads(l[6:]) for l in sc.get(f"/calibrations/{rid}/events",
                                                      headers={"Last-Event-ID": str(events[2]["seq"])}
                                                      ).text.splitlines() if l.startswith("data: ")]
            assert sc.get(f"/calibrations/{rid}/events", headers={"Last-Event-ID": "x"}).status_code == 422
        assert [e["seq"] for e in rest] == [e["seq"] for e in events[3:]]
        assert c.get(f"/heads/{HEAD}").json()["leased_by"] is None
        assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 100}).status_code == 202
        assert c.post(f"/calibrations/{rid}/cancel").status_code == 409   # finished runs can't be cancelled
    finally:
        live.stop()
    # restart on the same file: calibrations, presets, history and audit are all there
    live = Live(create_app(make_config([sim]), store_path=db))
    try:
        live.wait_connected(HEAD)
        c = live.client
        assert c.get(f"/heads/{HEAD}/calibration").json()["id"] == cid
        assert c.get(f"/calibrations/{rid}").json()["state"] == "succeeded"
        assert [p["name"] for p in c.get(f"/heads/{HEAD}/presets").json()] == ["home-ish"]
        assert {a["action"] for a in c.get("/audit").json()} >= {"calibrate", "preset_save", "move"}
        assert c.get(f"/heads/{HEAD}").json()["degrees_from"] == "calibration"
    finally:
        live.stop()


def test_halt_and_cancel_during_a_run(sim_factory, serve_factory, config_factory):
    sim = sim_factory("flir-ptu")
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD)
    c = live.client
    rid = c.post(f"/heads/{HEAD}/calibrations", json={"pan_range_deg": [-40, 40], "tilt_range_deg": [-25, 25],
                                                     "stations": 25}).json()["id"]
    time.sleep(0.8)
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 5}).status_code == 409
    assert c.post(f"/heads/{HEAD}/halt").status_code == 200           # halt always works
    r = c.post(f"/calibrations/{rid}/cancel")
    assert r.status_code in (200, 409)   # 409 if the halt already ended it (the head stopped short)
    j = _wait_run(c, rid, timeout=20)
    assert j["state"] in ("cancelled", "failed") and j["result"] is None and j["error"]
    time.sleep(0.3)
    assert not sim.sim.head.moving(time.monotonic())
    assert c.get(f"/heads/{HEAD}").json()["leased_by"] is None
    # a plan outside the limits is refused before anything moves
    before = sim.true_steps()
    r = c.post(f"/heads/{HEAD}/calibrations", json={"pan_range_deg": [-170, 170], "tilt_range_deg": [-10, 10]})
    assert r.status_code == 422 and r.json()["error"] == "limit"
    r = c.post(f"/heads/{HEAD}/calibrations", json={"pan_range_deg": [0, 1], "tilt_range_deg": [-10, 10]})
    assert r.status_code == 422 and "pan range" in r.json()["detail"]
    assert sim.true_steps() == before


def test_cancel_marks_cancelled(sim_factory, serve_factory, config_factory):
    sim = sim_factory("flir-ptu")
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD)
    c = live.client
    rid = c.post(f"/heads/{HEAD}/calibrations", json=SMALL).json()["id"]
    time.sleep(0.5)
    r = c.post(f"/calibrations/{rid}/cancel")
    assert r.status_code == 200, r.text
    j = _wait_run(c, rid, timeout=20)
    assert j["state"] == "cancelled"


@pytest.mark.slow
def test_sigkill_during_a_run_marks_it_interrupted(tmp_path):
    db = tmp_path / "demo.db"
    env = dict(os.environ, PYTHONPATH=ROOT)
    cmd = [sys.executable, "-m", "pantilt_service.cli", "demo", "--port", "0", "--database", str(db)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path)
    try:
        url = None
        end = time.monotonic() + 30
        while url is None and time.monotonic() < end:
            line = proc.stdout.readline()
            m = re.search(r"(http://127\.0\.0\.1:\d+)/ ", line)
            if m:
                url = m.group(1)
        assert url, "the demo printed no URL"
        c = httpx.Client(base_url=url + "/api/v1", timeout=10)
        end = time.monotonic() + 15
        while not c.get(f"/heads/{HEAD}").json()["connected"]:
            assert time.monotonic() < end
            time.sleep(0.1)
        assert c.post(f"/heads/{HEAD}/presets", json={"name": "p1", "pan_steps": 1, "tilt_steps": 2}).status_code == 201
        rid = c.post(f"/heads/{HEAD}/calibrations", json=SMALL).json()["id"]
        end = time.monotonic() + 30
        while c.get(f"/calibrations/{rid}").json()["progress"] <= 0:
            assert time.monotonic() < end
            time.sleep(0.1)
        c.close()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    from pantilt_service.store import Store
    assert sqlite3.connect(db).execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    s = Store(db)
    assert s.interrupted == [rid]
    run = s.get_run(rid)
    assert run["state"] == "interrupted" and run["error"]
    assert len(s.run_events(rid)) >= 2                       # what was reported before the kill is kept
    assert s.get_preset(HEAD, "p1")["tilt_steps"] == 2
    assert any(a["action"] == "calibrate" for a in s.audit_log())
    assert s.integrity_check() == "ok"
    s.close()


def test_graceful_stop_during_a_run_marks_it_interrupted(sim_factory, tmp_path):
    from pantilt_service.app import create_app
    from pantilt_service.store import Store
    sim = sim_factory("flir-ptu")
    db = tmp_path / "p.db"
    live = Live(create_app(make_config([sim]), store_path=db))
    try:
        live.wait_connected(HEAD)
        rid = live.client.post(f"/heads/{HEAD}/calibrations", json=SMALL).json()["id"]
        time.sleep(0.5)
    finally:
        live.stop()
    s = Store(db)
    assert s.get_run(rid)["state"] == "interrupted" and s.interrupted == []   # recorded by the shutdown itself
    s.close()
    time.sleep(0.3)
    assert not sim.sim.head.moving(time.monotonic())


# -- intrinsics_from: keep K and distortion of a stored calibration -------------------------------

def _stored_result(sim, head=HEAD, **changes):
    from calibration.result import result_from_model
    return {**result_from_model(sim.rig.model(), head=head, rms_px=0.1, stations=60), **changes}


def test_a_run_keeps_the_intrinsics_of_a_stored_calibration(sim_factory, serve_factory, config_factory):
    sim = sim_factory("flir-ptu")
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD)
    c = live.client
    stored = _stored_result(sim)
    r = c.put(f"/heads/{HEAD}/calibration", json=stored)
    assert r.status_code == 200, r.text
    cid = r.json()["id"]
    r = c.post(f"/heads/{HEAD}/calibrations", json={**SMALL, "intrinsics_from": cid})
    assert r.status_code == 202, r.text
    assert r.json()["params"]["intrinsics_from"] == cid
    done = _wait_run(c, r.json()["id"])
    assert done["state"] == "succeeded", done["error"]
    res = done["result"]
    assert res["intrinsics_from"] == cid and res["intrinsics"]["source"] == "given"
    assert np.asarray(res["K"]) == pytest.approx(np.asarray(stored["K"]), rel=1e-12, abs=1e-12)
    assert res["dist"] == pytest.approx(stored["dist"], abs=1e-12)
    assert res["image_size"] == stored["image_size"]
    assert res["pan"]["scale"] == pytest.approx(sim.rig.head.pan_scale, rel=2e-3)
    assert c.get(f"/heads/{HEAD}/calibrations/{done['calibration']}").json()["intrinsics_from"] == cid


def test_intrinsics_from_refusals_say_why_and_start_nothing(sim_factory, serve_factory, config_factory):
    sim = sim_factory("flir-ptu")
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD)
    c = live.client
    store = live.service.store
    own = store.add_calibration(HEAD, _stored_result(sim))
    other = store.add_calibration("ptu9", _stored_result(sim, head="ptu9"))
    small = store.add_calibration(HEAD, _stored_result(sim, image_size=[640, 480]))
    broken = store.add_calibration(HEAD, _stored_result(sim, K=[[0, 0, 320], [0, 0, 240], [0, 0, 1]]))
    before = sim.true_steps()
    for cid, code, words in (("c-999", 404, ["c-999", own]), ("r-1", 404, ["r-1"]), ("", 422, []),
                             (other, 422, [other, "ptu9", HEAD]),
                             (small, 422, [small, "640x480", "1280x960"]),
                             (broken, 422, [broken, "focal length"])):
        r = c.post(f"/heads/{HEAD}/calibrations", json={**SMALL, "intrinsics_from": cid})
        assert r.status_code == code, (cid, r.text)
        assert r.status_code != 500
        for w in words:
            assert w in r.json()["detail"], (cid, w, r.text)
        if code == 422 and cid:
            assert r.json()["key"] == "intrinsics_from"
    r = c.post(f"/heads/{HEAD}/calibrations", json={**SMALL, "intrinsics_from": 17})
    assert r.status_code == 422
    assert c.get(f"/heads/{HEAD}/calibrations").json()["runs"] == []
    assert not any(a["action"] == "calibrate" for a in c.get("/audit").json())
    assert c.get(f"/heads/{HEAD}").json()["leased_by"] is None
    time.sleep(0.2)
    assert sim.true_steps() == before
