"""HALT ends every run, whatever phase it is in, and every motion a run or a schedule would make next.

One simulator (the half-size example rig with a quick head) and one service (real app under uvicorn,
a real SQLite file) for the module. A halt goes through ``POST /heads/{id}/halt`` as an operator's
would; afterwards the head's serial line (``GET /heads/{id}/frames``) carries no move command and the
simulator's true position stays where the halt left it.
"""

from __future__ import annotations

import re
import threading
import time

import pytest

from tests.service.conftest import Live, make_config
from tests.small_rigs import small_rig_table

HEAD = "ptu1"
FAST_HEAD = {"max_speed": 12000, "acceleration": 48000, "baudrate": 38400}
RANGES = {"pan_range_deg": [-20, 20], "tilt_range_deg": [-12, 12], "stations": 9}
#: FLIR PTU commands that make the head move: a position, an offset, a speed in velocity mode
MOVE_COMMAND = re.compile(r"^(PP|TP|PO|TO|PS|TS)-?[0-9]")


@pytest.fixture(scope="module")
def rig(module_harness):
    return module_harness.sim(rig=small_rig_table(), **FAST_HEAD)


@pytest.fixture(scope="module")
def live(rig, tmp_path_factory):
    from pantilt_service.app import create_app
    app = create_app(make_config([rig]), store_path=tmp_path_factory.mktemp("halt") / "pantilt.db")
    lv = Live(app)
    lv.wait_connected(HEAD)
    yield lv
    lv.stop()


@pytest.fixture
def events(live):
    """The service's events from now on (the bus's own listeners run on the publishing thread)."""
    seen: list[dict] = []
    live.service.bus.listen(seen.append)
    return seen


def wait_for(pred, timeout=30.0, what="the condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(0.02)
    raise AssertionError(f"{what} did not happen within {timeout} s")


def run_events(seen, rid, kind=None):
    return [e["event"] for e in list(seen) if e.get("type") == "calibration" and e.get("run") == rid
            and isinstance(e.get("event"), dict) and (kind is None or e["event"].get("type") == kind)]


def finished(c, rid, timeout=20.0) -> dict:
    return wait_for(lambda: (lambda j: j if j["state"] not in ("queued", "running") else None)(
        c.get(f"/calibrations/{rid}").json()), timeout, f"the end of run {rid}")


def head_state(c) -> dict:
    return c.get(f"/heads/{HEAD}").json()


def resting(c) -> bool:
    h = head_state(c)
    return not h["moving"] and h["move_status"] == "IDLE"


def assert_nothing_moves_after(live, rig, t_halt: float, hold_s: float = 1.2) -> None:
    """No move command on the line after ``t_halt`` (wall clock), and the true position holds for ``hold_s``."""
    wait_for(lambda: not rig.sim.head.moving(time.monotonic()), 5, "the head coming to rest")
    here = rig.true_steps()
    time.sleep(hold_s)   # watching for a move that should not come: a wait with no event to wait on
    assert rig.true_steps() == pytest.approx(here, abs=0.5)
    sent = [f["text"].strip() for f in live.client.get(f"/heads/{HEAD}/frames", params={"n": 1000}).json()
            if f["dir"] == "tx" and f["time"] > t_halt]
    assert not [t for t in sent if MOVE_COMMAND.match(t)], sent


def halt(c) -> float:
    t = time.time()
    r = c.post(f"/heads/{HEAD}/halt")
    assert r.status_code == 200, r.text
    return t


def assert_halted(run: dict) -> None:
    assert run["state"] == "cancelled", run
    assert run["halted"] is True, run
    assert "halt" in run["error"], run
    assert run["result"] is None and run["calibration"] is None


def released(live) -> None:
    wait_for(lambda: head_state(live.client)["leased_by"] is None, 5, "the lease's release")
    # the head is the operator's again: a move is taken
    assert live.client.post(f"/heads/{HEAD}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
    live.wait_idle(HEAD)


def after_first_station(events, rid, kind):
    """The first head event ``kind`` (move_started, move_completed) after the run's first station."""
    def find():
        seen = list(events)
        first = next((i for i, e in enumerate(seen) if e.get("type") == "calibration" and e.get("run") == rid
                      and isinstance(e.get("event"), dict) and e["event"].get("type") in ("station", "skipped")),
                     None)
        if first is None:
            return None
        return next((e for e in seen[first:] if e.get("type") == kind and e.get("head") == HEAD), None)
    return wait_for(find, 20, f"a {kind} after the first station")


def test_a_halt_while_the_head_rests_at_a_station_ends_the_run(live, rig, events):
    """The issue's case: the head stopped at a station (settling, then the snapshot), HALT: 200, and the run
    drove the head on to its next station."""
    c = live.client
    rid = c.post(f"/heads/{HEAD}/calibrations", json=RANGES).json()["id"]
    after_first_station(events, rid, "move_completed")   # at the second station: settle 0.3 s, then the image
    t = halt(c)
    run = finished(c, rid, timeout=3.0)
    assert_halted(run)
    assert "station" in run["error"], run["error"]
    assert_nothing_moves_after(live, rig, t)
    last = run_events(events, rid)[-1]
    assert last["type"] == "finished" and last["state"] == "cancelled" and last["halted"] is True
    released(live)


def test_a_halt_during_a_move_ends_the_run_as_halted(live, rig, events):
    c = live.client
    rid = c.post(f"/heads/{HEAD}/calibrations", json=RANGES).json()["id"]
    after_first_station(events, rid, "move_started")
    t = halt(c)
    run = finished(c, rid, timeout=5.0)
    assert_halted(run)
    assert_nothing_moves_after(live, rig, t)
    released(live)


def test_a_halt_while_the_run_solves_ends_it_and_stores_nothing(live, rig, events):
    c = live.client
    before = c.get(f"/heads/{HEAD}/calibrations").json()
    solving = threading.Event()

    def on_event(ev):   # on the run's own thread: the halt lands while the run is in its solve
        if ev.get("type") == "calibration" and isinstance(ev.get("event"), dict) \
                and ev["event"].get("type") == "solving" and not solving.is_set():
            solving.set()
            with live.client.__class__(base_url=live.url + "/api/v1", timeout=10) as hc:
                assert hc.post(f"/heads/{HEAD}/halt").status_code == 200
    live.service.bus.listen(on_event)
    rid = c.post(f"/heads/{HEAD}/calibrations", json={**RANGES, "activate": True}).json()["id"]
    run = finished(c, rid, timeout=60.0)
    assert solving.is_set()
    assert_halted(run)
    assert "solv" in run["error"], run["error"]
    after = c.get(f"/heads/{HEAD}/calibrations").json()
    assert [x["id"] for x in after["calibrations"]] == [x["id"] for x in before["calibrations"]]
    assert after["active"] == before["active"]
    released(live)


# -- a schedule's chain: verify, then (drifted) recalibrate, then verify the new calibration ---------------

CHAIN = {"kind": "verify", "every": "7d", "stations": 5, "on_drift": "recalibrate",
         "pan_range_deg": [-20, 20], "tilt_range_deg": [-12, 12], "calibrate_stations": 9}


@pytest.fixture
def drifted_head(live, rig):
    """The rig's truth as the active calibration, then the camera turned 0.2 deg in its mount: a verification
    says drifted, and the schedule CHAIN recalibrates."""
    from calibration.result import jsonable, result_from_model
    c = live.client
    result = jsonable(result_from_model(rig.rig.model(), head=HEAD, rms_px=0.05, stations=25))
    r = c.put(f"/heads/{HEAD}/calibration", json=result)
    assert r.status_code == 200, r.text
    rig.sim.disturb(camera_rotvec_deg=[0.0, 0.2, 0.0])
    assert c.put(f"/heads/{HEAD}/schedules", json=[CHAIN]).status_code == 200
    yield r.json()["id"]
    c.put(f"/heads/{HEAD}/schedules", json=[])
    rig.sim.restore()


def runs_after(c, rid) -> list[dict]:
    n = int(rid.split("-")[1])
    return [r for r in c.get(f"/heads/{HEAD}/calibrations").json()["runs"] if int(r["id"].split("-")[1]) > n]


def schedule_status(c) -> dict:
    return c.get(f"/heads/{HEAD}/schedules").json()[0]["status"]


def test_a_halt_between_a_schedules_runs_ends_its_chain(live, rig, events, drifted_head):
    """HALT pressed as the drifted verification ends (the chain's next step is the recalibration): nothing
    more moves; the schedule says it was halted."""
    c = live.client
    fired = threading.Event()

    def on_event(ev):   # on the verification's own thread, before the chain can go on
        e = ev.get("event")
        if ev.get("type") == "calibration" and isinstance(e, dict) and e.get("type") == "finished" \
                and e.get("verdict") == "drifted" and not fired.is_set():
            fired.set()
            with live.client.__class__(base_url=live.url + "/api/v1", timeout=10) as hc:
                assert hc.post(f"/heads/{HEAD}/halt").status_code == 200
    live.service.bus.listen(on_event)
    first = c.post(f"/heads/{HEAD}/schedules/0/run").json()["id"]
    status = wait_for(lambda: (lambda st: st if st.get("halted") else None)(schedule_status(c)), 30,
                      "the schedule saying it was halted")
    assert fired.is_set()
    assert status["state"] == "idle" and "halted" in status["message"], status
    assert runs_after(c, first) == []   # no recalibration started
    assert c.get(f"/calibrations/{first}").json()["state"] == "succeeded"   # the verification itself had finished
    assert head_state(c)["calibration"] == drifted_head
    released(live)


def test_a_halt_during_a_schedules_recalibration_ends_the_run_and_the_chain(live, rig, events, drifted_head):
    c = live.client
    first = c.post(f"/heads/{HEAD}/schedules/0/run").json()["id"]
    cal = wait_for(lambda: runs_after(c, first), 30, "the recalibration run")[0]["id"]
    after_first_station(events, cal, "move_completed")
    t = halt(c)
    run = finished(c, cal, timeout=3.0)
    assert_halted(run)
    assert_nothing_moves_after(live, rig, t)
    kept = wait_for(lambda: next((e for e in list(events) if e.get("type") == "recalibration"
                                  and e.get("state") == "halted"), None), 10, "the recalibration's end")
    assert kept["calibration"] == drifted_head and cal in kept["message"]
    status = wait_for(lambda: (lambda st: st if st["state"] == "idle" else None)(schedule_status(c)), 10,
                      "the schedule's end")
    assert "halted" in status["message"], status
    assert [r["id"] for r in runs_after(c, first)] == [cal]   # the new calibration's verification never started
    assert head_state(c)["calibration"] == drifted_head
    released(live)


# -- other doors: the same halt, the same end ------------------------------------------------------------

def test_an_onvif_stop_ends_a_run_as_a_rest_halt_does(live, rig, events):
    """An NVR's PTZ Stop (ONVIF, loopback without users) while the head rests at a station."""
    import httpx

    from pantilt_service.config import OnvifConfig
    from pantilt_service.onvif.server import OnvifServer
    from tests.onvif.conftest import envelope
    config = make_config([rig])
    config.onvif = OnvifConfig(port=0, discovery=False, users=[])
    srv = OnvifServer(live.app.state.control, config, rest_port=live.port, host="127.0.0.1", port=0).start()
    try:
        c = live.client
        rid = c.post(f"/heads/{HEAD}/calibrations", json=RANGES).json()["id"]
        after_first_station(events, rid, "move_completed")
        t = time.time()
        stop = envelope(f"<tptz:Stop><tptz:ProfileToken>{HEAD}</tptz:ProfileToken><tptz:PanTilt>true</tptz:PanTilt>"
                        "</tptz:Stop>", user=None)
        r = httpx.post(f"http://127.0.0.1:{srv.port}/onvif/ptz_service", content=stop.encode(), timeout=10,
                       headers={"Content-Type": "application/soap+xml; charset=utf-8"})
        assert r.status_code == 200, r.text
        run = finished(c, rid, timeout=3.0)
        assert_halted(run)
        assert "onvif" in run["error"], run["error"]
        assert_nothing_moves_after(live, rig, t)
    finally:
        srv.stop()
    released(live)
