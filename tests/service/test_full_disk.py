"""A full disk under the database: commands that reached the head say so, /healthz says the database fails.

Two ways to fill it, both giving SQLite's real SQLITE_FULL: a small tmpfs filled to the last byte
(needs root, as CI and this machine have), and SQLite's own ``PRAGMA max_page_count`` with the
free pages used up (anywhere).
Real app under uvicorn, real simulator over TCP (see conftest.py).
"""

from __future__ import annotations

import errno
import os
import sqlite3
import subprocess
import time

import httpx
import pytest

from tests.service.test_link_faults import FAST

HEAD = "pelco1"


class TmpfsDisk:
    """A 4 MiB tmpfs; ``fill()`` writes a file until ENOSPC, ``free()`` removes it."""

    def __init__(self, where):
        self.dir = where
        self.dir.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(self.dir)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"can't mount a tmpfs here ({r.stderr.strip()}); the max_page_count variant runs")
        self.filler = self.dir / "filler"
        self.db = self.dir / "pantilt.db"

    def fill(self, store) -> None:
        with open(self.filler, "wb", buffering=0) as f:
            for size in (1 << 16, 4096, 1):
                while True:
                    try:
                        f.write(b"\0" * size)
                    except OSError as e:
                        assert e.errno == errno.ENOSPC, e
                        break
        assert os.statvfs(self.dir).f_bavail == 0

    def free(self, store) -> None:
        self.filler.unlink()

    def close(self) -> None:
        subprocess.run(["umount", "-l", str(self.dir)], capture_output=True)


class PageLimit:
    """The database capped at its current size (``max_page_count``), its free pages used up by a blob
    table and the room left in the pages of the tables the test writes by rows marked 'filler'."""

    FILL = ("INSERT INTO filler VALUES (zeroblob(?))",
            "INSERT INTO audit (time, who, action) VALUES ('t', 'filler', hex(zeroblob(?)))",
            "INSERT INTO presets VALUES ('filler', hex(randomblob(8)) || ?, 0, 0, 't')",
            "INSERT INTO calibrations (head, created, json) VALUES ('filler', 't', zeroblob(?))")

    def __init__(self, where):
        self.db = where / "pantilt.db"

    def fill(self, store) -> None:
        with store._lock:
            db = store._db
            db.execute("CREATE TABLE IF NOT EXISTS filler (b BLOB)")
            n = db.execute("PRAGMA page_count").fetchone()[0]
            db.execute(f"PRAGMA max_page_count = {n}")
            for sql in self.FILL:
                for size in (4000, 500, 50, 1):
                    try:
                        while True:
                            db.execute(sql, (size,))
                    except sqlite3.OperationalError as e:
                        assert "full" in str(e), e

    def free(self, store) -> None:
        with store._lock:
            db = store._db
            db.execute("PRAGMA max_page_count = 1073741823")
            for table, column in (("filler", "1"), ("audit", "who"), ("presets", "head"), ("calibrations", "head")):
                db.execute(f"DELETE FROM {table} WHERE {column} = {'1' if column == '1' else repr('filler')}")

    def close(self) -> None:
        pass


@pytest.fixture(params=["tmpfs", "page_limit"])
def disk(request, tmp_path):
    d = TmpfsDisk(tmp_path / "disk") if request.param == "tmpfs" else PageLimit(tmp_path)
    yield d
    d.close()


def _audits(store) -> list:
    return [a for a in store.audit_log(None, 10 ** 6) if a["who"] != "filler"]


def _failures(live) -> float:
    for line in httpx.get(live.url + "/metrics", timeout=10).text.splitlines():
        if line.startswith("pantilt_audit_failures_total "):
            return float(line.split()[1])
    raise AssertionError("no pantilt_audit_failures_total in /metrics")


@pytest.mark.timeout(90)
def test_on_a_full_disk_commands_that_reached_the_head_are_reported_and_healthz_fails(
        disk, sim_factory, serve_factory, config_factory):
    sim = sim_factory("pelco-d", camera=False, **FAST)
    live = serve_factory(config_factory([sim]), db=disk.db)
    live.wait_connected(HEAD, 15)
    c = live.client
    store = live.service.store
    assert c.get("/healthz").json()["database"] == "ok"
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 200, "tilt_steps": 0}).status_code == 202
    live.wait_idle(HEAD)
    audited = len(_audits(store))
    assert _failures(live) == 0

    disk.fill(store)
    r = c.post(f"/heads/{HEAD}/move", json={"pan_steps": 1500, "tilt_steps": 100})
    assert r.status_code == 202, r.text                      # it went out: say so
    live.wait_idle(HEAD)
    assert sim.true_steps() == pytest.approx((1500, 100), abs=0.5), "the head did not move"
    r = c.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": -20.0, "timeout_s": 5.0})
    assert r.status_code == 202, r.text
    time.sleep(0.3)
    assert sim.sim.head.moving(time.monotonic())
    r = c.post(f"/heads/{HEAD}/halt")
    assert r.status_code == 200 and r.json() == {"halted": True}, r.text
    assert sim.sim.head.wait_idle(3)
    at = sim.true_steps()
    time.sleep(0.5)
    assert sim.true_steps() == pytest.approx(at, abs=0.5), "the halt did not stop the head"
    assert c.get("/audit").status_code == 200   # (a halt's record follows its answer; reading the log waits for it)
    assert _failures(live) >= 3, "the lost audit records were not counted"
    assert len(_audits(store)) == audited

    h = c.get("/healthz")
    assert h.status_code == 503 and h.json()["ok"] is False, h.text
    assert h.json()["database"].startswith("error") and "full" in h.json()["database"], h.text
    # what can't be done without the database says why: SQLite's own reason, not the failed ROLLBACK's
    from pantilt_service.api.routes.calibrations import RESULT_EXAMPLE
    for method, path, body in (("POST", f"/heads/{HEAD}/presets", {"name": "door", "pan_steps": 1, "tilt_steps": 0}),
                               ("PUT", f"/heads/{HEAD}/calibration", {**RESULT_EXAMPLE, "head": HEAD})):
        r = c.request(method, path, json=body)
        assert r.status_code == 503 and r.json()["error"] == "storage", (path, r.status_code, r.text)
        assert "full" in r.json()["detail"] and "rollback" not in r.json()["detail"].lower(), r.text

    disk.free(store)   # and it recovers by itself once there is room again
    h = c.get("/healthz")
    assert h.status_code == 200 and h.json() == {**h.json(), "ok": True, "database": "ok"}, h.text
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
    assert len(_audits(store)) == audited + 1
