"""Retention on a real SQLite file: what is pruned after its days, and what never is."""

from __future__ import annotations

import time

import pytest

from pantilt_service.config import RetentionConfig
from pantilt_service.config_file import config_from_mapping
from pantilt_service.core.errors import ConfigError, NotFound
from pantilt_service.core.retention import Retention
from pantilt_service.store import Store

DAY = 86400.0


def finished_run(store, head="ptu1", kind="verify", state="succeeded"):
    rid = store.create_run(head, {"kind": kind}, "test")
    store.add_run_event(rid, {"type": "started"})
    store.put_station_image(rid, 0, b"\xff\xd8jpeg")
    store.update_run(rid, state=state)
    return rid


def test_old_runs_images_and_audit_are_pruned_and_what_is_needed_is_kept(tmp_path):
    store = Store(tmp_path / "p.db")
    old_verify = finished_run(store)
    store.add_verification(old_verify, "ptu1", None, {"verdict": "ok", "pointing_error_px": {"median": 0.1}})
    failed = finished_run(store, kind="calibrate", state="failed")
    cal_run = finished_run(store, kind="calibrate")
    cid = store.add_calibration("ptu1", {"rms_px": 0.1}, source=cal_run, activate=True)
    store.update_run(cal_run, calibration=cid)
    newest_verify = finished_run(store)      # the head's newest verification: its card shows it
    store.add_verification(newest_verify, "ptu1", cid, {"verdict": "ok", "pointing_error_px": {"median": 0.1}})
    running = store.create_run("ptu1", {"kind": "calibrate"}, "test", state="running")
    store.audit("test", "ptu1", "move", {"pan_steps": 1})
    retention = Retention(store, RetentionConfig(runs_days=30, station_images_days=7, audit_days=90))

    assert retention.prune() == {"runs": 0, "station_images": 0, "audit": 0}      # nothing is old yet
    counts = retention.prune(now=time.time() + 10 * DAY)                          # images go first
    assert counts == {"runs": 0, "station_images": 4, "audit": 0}
    with pytest.raises(NotFound):
        store.station_image(old_verify, 0)
    counts = retention.prune(now=time.time() + 100 * DAY)
    assert counts == {"runs": 2, "station_images": 0, "audit": 1}
    for gone in (old_verify, failed):
        with pytest.raises(NotFound):
            store.get_run(gone)
        assert store.run_events(gone) == []
    assert [v["run"] for v in store.list_verifications("ptu1")] == [newest_verify]
    for kept in (cal_run, newest_verify, running):
        assert store.get_run(kept)["id"] == kept
    assert store.get_calibration(cid)["active"] is True
    assert store.audit_log() == []
    store.close()
    reopened = Store(tmp_path / "p.db")     # committed: what was pruned stays pruned, the rest is there
    assert {r["id"] for r in reopened.list_runs("ptu1")} == {cal_run, newest_verify, running}
    assert reopened.integrity_check() == "ok"
    reopened.close()


def test_retention_zero_keeps_for_ever(tmp_path):
    store = Store(tmp_path / "p.db")
    rid = finished_run(store)
    store.audit("test", "ptu1", "move", None)
    counts = Retention(store, RetentionConfig(runs_days=0, station_images_days=0, audit_days=0)).prune(
        now=time.time() + 1000 * DAY)
    assert counts == {"runs": 0, "station_images": 0, "audit": 0} and store.station_image(rid, 0)
    store.close()


def test_the_retention_table_in_the_configuration():
    assert config_from_mapping({}).retention == RetentionConfig()
    r = config_from_mapping({"retention": {"runs_days": 60, "audit_days": 0}}).retention
    assert (r.runs_days, r.station_images_days, r.audit_days) == (60, 90, 0)
    for bad, key in (({"runs_days": -1}, "retention.runs_days"), ({"run_days": 3}, "retention.run_days"),
                     ({"audit_days": "1y"}, "retention.audit_days")):
        with pytest.raises(ConfigError) as e:
            config_from_mapping({"retention": bad})
        assert e.value.key == key
