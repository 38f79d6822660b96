"""Every way a run can fail gives the head back: a database that refuses the run's writes leaves no lease.

A real SQLite file, made to refuse updates of the runs table by a trigger another connection installs
(as a full disk or an I/O error would refuse them); the service's own connection meets it like any
database error.
"""

from __future__ import annotations

import sqlite3
import time

import pytest

from tests.service.conftest import Live, make_config
from tests.small_rigs import small_rig_table

HEAD = "ptu1"
FAST_HEAD = {"max_speed": 12000, "acceleration": 48000, "baudrate": 38400}


@pytest.fixture(scope="module")
def rig(module_harness):
    return module_harness.sim(rig=small_rig_table(), **FAST_HEAD)


@pytest.fixture(scope="module")
def served(rig, tmp_path_factory):
    from calibration.result import jsonable, result_from_model
    from pantilt_service.app import create_app
    db = tmp_path_factory.mktemp("runfail") / "pantilt.db"
    live = Live(create_app(make_config([rig]), store_path=db))
    live.wait_connected(HEAD)
    result = jsonable(result_from_model(rig.rig.model(), head=HEAD, rms_px=0.05, stations=25))
    assert live.client.put(f"/heads/{HEAD}/calibration", json=result).status_code == 200
    yield live, db
    live.stop()


class RefusedUpdates:
    """While entered, the runs table refuses every UPDATE of the file (a real SQLite error in the service)."""

    def __init__(self, db):
        self.db = db

    def __enter__(self):
        with sqlite3.connect(self.db) as con:
            con.execute("CREATE TRIGGER refuse_run_updates BEFORE UPDATE ON runs "
                        "BEGIN SELECT RAISE(ABORT, 'disk I/O error (test)'); END")
        return self

    def __exit__(self, *exc):
        with sqlite3.connect(self.db) as con:
            con.execute("DROP TRIGGER refuse_run_updates")


def wait_for(pred, timeout=10.0, what="the condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(0.02)
    raise AssertionError(f"{what} did not happen within {timeout} s")


@pytest.mark.parametrize("body", [{"kind": "calibrate", "pan_range_deg": [-20, 20], "tilt_range_deg": [-12, 12],
                                   "stations": 9},
                                  {"kind": "verify", "stations": 5},
                                  {"kind": "register", "stations": 3}], ids=lambda b: b["kind"])
def test_a_database_error_at_a_runs_start_releases_the_head(served, body):
    live, db = served
    c = live.client
    with RefusedUpdates(db):
        r = c.post(f"/heads/{HEAD}/calibrations", json=body)
        assert r.status_code == 202, r.text
        rid = r.json()["id"]
        wait_for(lambda: c.get(f"/heads/{HEAD}").json()["leased_by"] is None, 10, "the lease's release")
        run = c.get(f"/calibrations/{rid}").json()
        assert run["state"] == "failed" and "database" in run["error"], run
        # every door answers again (here REST): a move is taken, another run may start
        assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
        assert c.post(f"/calibrations/{rid}/cancel").status_code == 409   # over: nothing left to cancel
    live.wait_idle(HEAD)
    r = c.post(f"/heads/{HEAD}/calibrations", json={"kind": "verify", "stations": 5})   # the head is free again
    assert r.status_code == 202, r.text
    assert c.post(f"/calibrations/{r.json()['id']}/cancel").status_code == 200
    wait_for(lambda: c.get(f"/heads/{HEAD}").json()["leased_by"] is None, 10, "the cancelled run's end")
