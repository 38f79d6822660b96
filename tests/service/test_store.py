"""The SQLite store: ids, activation, runs, presets, audit; durable across a SIGKILL."""

import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from pantilt_service.store import NotFound, Store
from calibration.errors import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_calibrations_and_activation(tmp_path):
    s = Store(tmp_path / "p.db")
    c1 = s.add_calibration("h1", {"rms_px": 0.2, "head": "h1"}, source="upload")
    c2 = s.add_calibration("h1", {"rms_px": 0.1}, activate=True)
    c3 = s.add_calibration("h2", {"rms_px": 0.3}, activate=True)
    assert (c1, c2, c3) == ("c-1", "c-2", "c-3")
    assert s.active_calibration("h1")["id"] == "c-2"
    s.activate_calibration("h1", "c-1")
    assert s.active_calibration("h1")["id"] == "c-1"
    assert s.active_calibration("h2")["id"] == "c-3"   # other heads untouched
    assert [c["active"] for c in s.list_calibrations("h1")] == [False, True]
    with pytest.raises(ConfigError, match="belongs to head 'h2'"):
        s.activate_calibration("h1", "c-3")
    for bad in ("c-99", "x-1", "c-", "c-1a", "17"):
        with pytest.raises(NotFound):
            s.get_calibration(bad)
    assert s.active_calibration("nobody") is None


def test_runs_events_presets_audit(tmp_path):
    s = Store(tmp_path / "p.db")
    r = s.create_run("h1", {"stations": 5}, "admin:lead")
    s.update_run(r, state="running", progress=0.5)
    e1 = s.add_run_event(r, {"type": "station", "index": 0})
    s.add_run_event(r, {"type": "station", "index": 1})
    assert [ev["index"] for _, ev in s.run_events(r)] == [0, 1]
    assert [ev["index"] for _, ev in s.run_events(r, after=e1)] == [1]
    s.put_station_image(r, 0, b"\xff\xd8jpeg")
    assert s.station_image(r, 0) == b"\xff\xd8jpeg"
    with pytest.raises(NotFound):
        s.station_image(r, 7)
    c = s.add_calibration("h1", {"rms_px": 0.1}, source=r)
    s.update_run(r, state="succeeded", progress=1.0, calibration=c)
    run = s.get_run(r)
    assert run["state"] == "succeeded" and run["calibration"] == c and run["finished"] and run["params"] == {"stations": 5}
    s.save_preset("h1", "door", 100, -20)
    s.save_preset("h1", "door", 101, -21)   # overwrite
    assert [(p["name"], p["pan_steps"]) for p in s.list_presets("h1")] == [("door", 101)]
    s.delete_preset("h1", "door")
    with pytest.raises(NotFound):
        s.delete_preset("h1", "door")
    s.audit("operator:t1", "h1", "move", {"pan_steps": 5})
    assert s.audit_log("h1")[0]["action"] == "move"
    s.close()
    s2 = Store(tmp_path / "p.db")   # reopen: all still there, migrations idempotent
    assert s2.get_run(r)["state"] == "succeeded" and s2.audit_log()[0]["who"] == "operator:t1"
    assert s2.interrupted == []


def test_unfinished_runs_become_interrupted(tmp_path):
    s = Store(tmp_path / "p.db")
    a = s.create_run("h1", {}, "x")
    b = s.create_run("h1", {}, "x", state="running")
    s.close()
    s2 = Store(tmp_path / "p.db")
    assert sorted(s2.interrupted) == sorted([a, b])
    assert s2.get_run(a)["state"] == s2.get_run(b)["state"] == "interrupted"


def test_not_a_database(tmp_path):
    p = tmp_path / "junk.db"
    p.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ConfigError, match="can't be used"):
        Store(p)


WRITER = r"""
import sys
sys.path.insert(0, sys.argv[2])
from pantilt_service.store import Store
s = Store(sys.argv[1])
run = s.create_run("h1", {}, "x", state="running")
i = 0
while True:
    s.add_run_event(run, {"i": i})
    if i % 10 == 0:
        s.save_preset("h1", f"p{i}", i, -i)
    print(i, flush=True)
    i += 1
"""


def test_sigkill_loses_nothing_committed(tmp_path):
    db = tmp_path / "p.db"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(db), ROOT], stdout=subprocess.PIPE, text=True)
    last = -1
    try:
        deadline = time.monotonic() + 20
        while last < 60 and time.monotonic() < deadline:
            last = int(proc.stdout.readline())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert last >= 60
    s = Store(db)
    assert s.integrity_check() == "ok"
    assert s.interrupted == ["r-1"]
    events = [e["i"] for _, e in s.run_events("r-1")]
    assert events[: last + 1] == list(range(last + 1))     # everything reported as written is there
    assert {p["name"] for p in s.list_presets("h1")} >= {f"p{i}" for i in range(0, last + 1, 10)}
    assert sqlite3.connect(db).execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_claim_once_outlives_the_process_and_expires(tmp_path):
    from pantilt_service.store import Store
    path = tmp_path / "once.db"
    s = Store(path)
    assert s.claim_once("ptu1", "r-1", expires=2000.0, now=1000.0)
    assert not s.claim_once("ptu1", "r-1", expires=2000.0, now=1500.0)
    assert s.claim_once("ptu2", "r-1", expires=2000.0, now=1500.0)   # scopes are apart
    s.close()
    s = Store(path)   # a restart remembers what was claimed
    assert not s.claim_once("ptu1", "r-1", expires=2000.0, now=1999.0)
    assert s.claim_once("ptu1", "r-1", expires=3000.0, now=2001.0)   # once expired, it may come again
    assert s.once_keys_count("ptu1") == 1
    s.close()
