"""The service's SQLite database: calibrations, runs and their events, presets, audit log.

Standard ``sqlite3`` with numbered migrations (``PRAGMA user_version``), WAL
mode and ``synchronous=FULL``: every write is its own committed transaction,
so whatever a call returned is on disk even if the process is killed the next
instant. One connection shared by the service's threads behind a lock (SQLite
serialises writers anyway, and the service's writes are small).

Ids are ``"c-N"`` for calibrations and ``"r-N"`` for runs (N the row id).
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import sqlite3
import threading
from pathlib import Path

from calibration.errors import ConfigError

from .core.errors import NotFound
from .core.ports import now_iso

log = logging.getLogger("pantilt.store")

MIGRATIONS: list[str] = [
    # 1: the first schema
    """
    CREATE TABLE calibrations (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        head TEXT NOT NULL,
        created TEXT NOT NULL,
        source TEXT,                      -- run id, or 'upload'
        rms_px REAL,
        active INTEGER NOT NULL DEFAULT 0,
        json TEXT NOT NULL
    );
    CREATE INDEX calibrations_head ON calibrations(head);
    CREATE UNIQUE INDEX calibrations_one_active ON calibrations(head) WHERE active = 1;
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        head TEXT NOT NULL,
        state TEXT NOT NULL,
        progress REAL NOT NULL DEFAULT 0,
        error TEXT,
        calibration_id INTEGER REFERENCES calibrations(id),
        params TEXT NOT NULL,
        who TEXT,
        created TEXT NOT NULL,
        finished TEXT
    );
    CREATE INDEX runs_head ON runs(head);
    CREATE TABLE run_events (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        run_id INTEGER NOT NULL REFERENCES runs(id),
        time TEXT NOT NULL,
        json TEXT NOT NULL
    );
    CREATE INDEX run_events_run ON run_events(run_id, id);
    CREATE TABLE station_images (
        run_id INTEGER NOT NULL REFERENCES runs(id),
        idx INTEGER NOT NULL,
        jpeg BLOB NOT NULL,
        PRIMARY KEY (run_id, idx)
    );
    CREATE TABLE presets (
        head TEXT NOT NULL,
        name TEXT NOT NULL,
        pan_steps INTEGER NOT NULL,
        tilt_steps INTEGER NOT NULL,
        created TEXT NOT NULL,
        PRIMARY KEY (head, name)
    );
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        time TEXT NOT NULL,
        who TEXT NOT NULL,
        head TEXT,
        action TEXT NOT NULL,
        detail TEXT
    );
    CREATE INDEX audit_head ON audit(head, id);
    """,
    # 2: where /healthz tries a write, so that a full disk or a read-only file shows there
    """
    CREATE TABLE health (
        id INTEGER PRIMARY KEY,
        time TEXT NOT NULL,
        probe BLOB
    );
    """,
    # 3: verification results (a verify run's result), per-head schedules set over the API, when each
    # schedule last started, and the board-free check's baselines
    """
    CREATE TABLE verifications (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        run_id INTEGER NOT NULL UNIQUE REFERENCES runs(id),
        head TEXT NOT NULL,
        calibration_id INTEGER REFERENCES calibrations(id),
        time TEXT NOT NULL,
        verdict TEXT NOT NULL,
        median_px REAL,
        json TEXT NOT NULL
    );
    CREATE INDEX verifications_head ON verifications(head, id);
    CREATE TABLE schedules (
        head TEXT PRIMARY KEY,
        json TEXT NOT NULL,
        updated TEXT NOT NULL,
        who TEXT
    );
    CREATE TABLE schedule_starts (
        head TEXT NOT NULL,
        signature TEXT NOT NULL,
        started REAL NOT NULL,
        PRIMARY KEY (head, signature)
    );
    CREATE TABLE rotation_baselines (
        calibration_id INTEGER PRIMARY KEY REFERENCES calibrations(id),
        run_id INTEGER REFERENCES runs(id),
        time TEXT NOT NULL,
        json TEXT NOT NULL
    );
    CREATE TABLE baseline_images (
        calibration_id INTEGER NOT NULL REFERENCES calibrations(id),
        idx INTEGER NOT NULL,
        png BLOB NOT NULL,
        PRIMARY KEY (calibration_id, idx)
    );
    """,
    # 4: keys a command may carry once only (request ids per head, ONVIF nonces), kept until they expire,
    # so that a restart does not forget them and let a retained or sniffed command run again
    """
    CREATE TABLE once_keys (
        scope TEXT NOT NULL,
        key TEXT NOT NULL,
        expires REAL NOT NULL,
        PRIMARY KEY (scope, key)
    );
    CREATE INDEX once_keys_expires ON once_keys(expires);
    """,
    # 5: a run a halt ended (state "cancelled", the error saying in which phase): clients tell it from a cancel
    """
    ALTER TABLE runs ADD COLUMN halted INTEGER NOT NULL DEFAULT 0;
    """,
]

RUN_STATES = ("queued", "running", "succeeded", "failed", "cancelled", "interrupted")
FINISHED = ("succeeded", "failed", "cancelled", "interrupted")


__all__ = ["Store", "now_iso", "parse_id", "MIGRATIONS", "RUN_STATES", "FINISHED"]


_ASCII_NUMBER = re.compile(r"[0-9]{1,19}")   # str.isdigit() takes '²' (int() then fails) and '١٢' (int() reads 12)


def parse_id(value: str, prefix: str) -> int:
    """``"c-17"`` -> 17; anything else raises NotFound (an id that can't exist)."""
    if isinstance(value, str) and value.startswith(prefix + "-") and _ASCII_NUMBER.fullmatch(value[len(prefix) + 1:]):
        n = int(value[len(prefix) + 1:])
        if 0 < n < 2 ** 63:
            return n
    shown = repr(value[:40] + "..." if isinstance(value, str) and len(value) > 40 else value)
    raise NotFound(f"no {'calibration' if prefix == 'c' else 'run'} {shown} (ids look like '{prefix}-17', "
                   "ASCII digits)")


class Store:
    """The database. ``Store(path)`` opens (creating and migrating) and recovers interrupted runs."""

    def __init__(self, path: str | Path, *, on_audit_failure=None):
        self.path = str(path)
        self.on_audit_failure = on_audit_failure   # called with the error when an audit record is lost
        self.audit_failures = 0
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=10.0)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._migrate()
        except sqlite3.DatabaseError as e:
            raise ConfigError(f"database {self.path} can't be used: {e}", "server.database") from None
        self.interrupted = self._recover()

    # -- plumbing -----------------------------------------------------------------------------
    def _migrate(self) -> None:
        with self._lock:
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version > len(MIGRATIONS):
                raise ConfigError(f"database {self.path} is schema version {version}, newer than this "
                                  f"pantilt ({len(MIGRATIONS)})", "server.database")
            for n in range(version, len(MIGRATIONS)):
                # the migration and its version bump commit together, or neither does
                self._db.executescript(f"BEGIN; {MIGRATIONS[n]} PRAGMA user_version = {n + 1}; COMMIT;")

    def _recover(self) -> list[str]:
        """Runs a dead process left queued/running can't be resumed: mark them interrupted."""
        with self._lock:
            rows = self._db.execute("SELECT id FROM runs WHERE state IN ('queued', 'running')").fetchall()
            if rows:
                self._db.execute("UPDATE runs SET state='interrupted', finished=?, "
                                 "error=COALESCE(error, 'the service stopped during the run') "
                                 "WHERE state IN ('queued', 'running')", (now_iso(),))
        return [f"r-{r['id']}" for r in rows]

    @contextlib.contextmanager
    def _transaction(self):
        """``BEGIN IMMEDIATE`` ... ``COMMIT``, rolled back on any error, which is the error raised: SQLite
        itself rolls back on some (a full disk), and the ROLLBACK's own "no transaction is active" must
        not replace the reason."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    try:
                        self._db.execute("ROLLBACK")
                    except sqlite3.Error as e:
                        log.warning("ROLLBACK after a failed transaction failed too: %s", e)
                raise

    def _exec(self, sql: str, args=()) -> sqlite3.Cursor:
        with self._lock:
            return self._db.execute(sql, args)

    def _all(self, sql: str, args=()) -> list[sqlite3.Row]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def _one(self, sql: str, args=()) -> sqlite3.Row | None:
        with self._lock:
            return self._db.execute(sql, args).fetchone()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    HEALTH_PROBE_BYTES = 8192   # a write that needs pages of its own, as the next audit record may

    def health(self) -> str:
        """"ok" when the database takes a write (health checks); else "error: " and SQLite's reason.

        The probe row is written and deleted in one transaction: the file doesn't grow, yet the
        write needs free pages and room for the WAL, which a full disk or ``max_page_count`` deny."""
        try:
            with self._transaction() as db:
                db.execute("INSERT INTO health (time, probe) VALUES (?, zeroblob(?))",
                           (now_iso(), self.HEALTH_PROBE_BYTES))
                db.execute("DELETE FROM health")
            return "ok"
        except sqlite3.Error as e:
            return f"error: {e}"

    def integrity_check(self) -> str:
        return self._one("PRAGMA integrity_check")[0]

    # -- once-only keys ---------------------------------------------------------------------------
    def claim_once(self, scope: str, key: str, expires: float, *, now: float | None = None) -> bool:
        """Claim ``key`` in ``scope`` until ``expires`` (Unix seconds): True the first time, False while a
        claim of it stands. Committed before it returns, so a process that dies right after still knows it.
        Expired claims are dropped as new ones come (at most a few hundred a call)."""
        import time as _time
        now = _time.time() if now is None else now
        with self._transaction() as db:
            db.execute("DELETE FROM once_keys WHERE rowid IN (SELECT rowid FROM once_keys WHERE expires < ? "
                       "LIMIT 256)", (now,))
            row = db.execute("SELECT expires FROM once_keys WHERE scope=? AND key=?", (scope, key)).fetchone()
            if row is not None and row[0] >= now:
                return False
            db.execute("INSERT OR REPLACE INTO once_keys (scope, key, expires) VALUES (?, ?, ?)",
                       (scope, key, float(expires)))
            return True

    def once_keys_count(self, scope: str | None = None) -> int:
        """How many claims are kept (in ``scope``, or in all)."""
        if scope is None:
            return self._one("SELECT COUNT(*) FROM once_keys")[0]
        return self._one("SELECT COUNT(*) FROM once_keys WHERE scope=?", (scope,))[0]

    # -- calibrations ---------------------------------------------------------------------------
    def add_calibration(self, head: str, result: dict, *, source: str | None = None,
                        activate: bool = False) -> str:
        created = result.get("created") if isinstance(result.get("created"), str) else now_iso()
        rms = result.get("rms_px")
        rms = float(rms) if isinstance(rms, (int, float)) and not isinstance(rms, bool) else None
        with self._transaction() as db:
            cur = db.execute("INSERT INTO calibrations (head, created, source, rms_px, json) "
                             "VALUES (?, ?, ?, ?, ?)", (head, created, source, rms, json.dumps(result)))
            cid = cur.lastrowid
            if activate:
                db.execute("UPDATE calibrations SET active=0 WHERE head=? AND active=1", (head,))
                db.execute("UPDATE calibrations SET active=1 WHERE id=?", (cid,))
        return f"c-{cid}"

    def _calibration_row(self, r: sqlite3.Row, with_result: bool = True) -> dict:
        d = {"id": f"c-{r['id']}", "head": r["head"], "created": r["created"], "source": r["source"],
             "rms_px": r["rms_px"], "active": bool(r["active"])}
        if with_result:
            d["result"] = json.loads(r["json"])
        return d

    def get_calibration(self, cid: str) -> dict:
        r = self._one("SELECT * FROM calibrations WHERE id=?", (parse_id(cid, "c"),))
        if r is None:
            raise NotFound(f"no calibration {cid!r}")
        return self._calibration_row(r)

    def active_calibration(self, head: str) -> dict | None:
        r = self._one("SELECT * FROM calibrations WHERE head=? AND active=1", (head,))
        return None if r is None else self._calibration_row(r)

    def activate_calibration(self, head: str, cid: str) -> dict:
        n = parse_id(cid, "c")
        with self._lock:
            r = self._db.execute("SELECT head FROM calibrations WHERE id=?", (n,)).fetchone()
            if r is None:
                raise NotFound(f"no calibration {cid!r}")
            if r["head"] != head:
                raise ConfigError(f"calibration {cid} belongs to head {r['head']!r}, not {head!r}", "id")
            with self._transaction() as db:
                db.execute("UPDATE calibrations SET active=0 WHERE head=? AND active=1", (head,))
                db.execute("UPDATE calibrations SET active=1 WHERE id=?", (n,))
        return self.get_calibration(cid)

    def list_calibrations(self, head: str) -> list[dict]:
        rows = self._all("SELECT * FROM calibrations WHERE head=? ORDER BY id DESC", (head,))
        return [self._calibration_row(r, with_result=False) for r in rows]

    # -- runs -----------------------------------------------------------------------------------
    def create_run(self, head: str, params: dict, who: str, state: str = "queued") -> str:
        cur = self._exec("INSERT INTO runs (head, state, params, who, created) VALUES (?, ?, ?, ?, ?)",
                         (head, state, json.dumps(params), who, now_iso()))
        return f"r-{cur.lastrowid}"

    def update_run(self, rid: str, *, state: str | None = None, progress: float | None = None,
                   error: str | None = None, calibration: str | None = None, halted: bool | None = None) -> None:
        sets, args = [], []
        if halted is not None:
            sets.append("halted=?")
            args.append(1 if halted else 0)
        if state is not None:
            assert state in RUN_STATES, state
            sets.append("state=?")
            args.append(state)
            if state in FINISHED:
                sets.append("finished=?")
                args.append(now_iso())
        if progress is not None:
            sets.append("progress=?")
            args.append(float(progress))
        if error is not None:
            sets.append("error=?")
            args.append(error)
        if calibration is not None:
            sets.append("calibration_id=?")
            args.append(parse_id(calibration, "c"))
        if sets:
            self._exec(f"UPDATE runs SET {', '.join(sets)} WHERE id=?", (*args, parse_id(rid, "r")))

    def _run_row(self, r: sqlite3.Row) -> dict:
        return {"id": f"r-{r['id']}", "head": r["head"], "state": r["state"], "progress": r["progress"],
                "error": r["error"],
                "calibration": None if r["calibration_id"] is None else f"c-{r['calibration_id']}",
                "params": json.loads(r["params"]), "who": r["who"], "created": r["created"],
                "finished": r["finished"], "halted": bool(r["halted"])}

    def get_run(self, rid: str) -> dict:
        r = self._one("SELECT * FROM runs WHERE id=?", (parse_id(rid, "r"),))
        if r is None:
            raise NotFound(f"no run {rid!r}")
        return self._run_row(r)

    def list_runs(self, head: str) -> list[dict]:
        return [self._run_row(r) for r in self._all("SELECT * FROM runs WHERE head=? ORDER BY id DESC", (head,))]

    def add_run_event(self, rid: str, event: dict) -> int:
        cur = self._exec("INSERT INTO run_events (run_id, time, json) VALUES (?, ?, ?)",
                         (parse_id(rid, "r"), now_iso(), json.dumps(event)))
        return cur.lastrowid

    def run_events(self, rid: str, after: int = 0) -> list[tuple[int, dict]]:
        rows = self._all("SELECT id, json FROM run_events WHERE run_id=? AND id>? ORDER BY id",
                         (parse_id(rid, "r"), after))
        return [(r["id"], json.loads(r["json"])) for r in rows]

    def put_station_image(self, rid: str, index: int, jpeg: bytes) -> None:
        self._exec("INSERT OR REPLACE INTO station_images (run_id, idx, jpeg) VALUES (?, ?, ?)",
                   (parse_id(rid, "r"), int(index), sqlite3.Binary(jpeg)))

    def station_image(self, rid: str, index: int) -> bytes:
        r = self._one("SELECT jpeg FROM station_images WHERE run_id=? AND idx=?", (parse_id(rid, "r"), index))
        if r is None:
            raise NotFound(f"run {rid} has no image for station {index}")
        return bytes(r["jpeg"])

    # -- verifications, schedules, baselines ------------------------------------------------------
    def add_verification(self, rid: str, head: str, calibration: str | None, result: dict) -> None:
        median = (result.get("pointing_error_px") or {}).get("median")
        self._exec("INSERT OR REPLACE INTO verifications "
                   "(run_id, head, calibration_id, time, verdict, median_px, json) VALUES (?, ?, ?, ?, ?, ?, ?)",
                   (parse_id(rid, "r"), head, None if calibration is None else parse_id(calibration, "c"), now_iso(),
                    str(result.get("verdict")), median if isinstance(median, (int, float)) else None,
                    json.dumps(result)))

    def _verification_row(self, r: sqlite3.Row, with_result: bool) -> dict:
        d = {"run": f"r-{r['run_id']}", "head": r["head"], "time": r["time"], "verdict": r["verdict"],
             "median_px": r["median_px"],
             "calibration": None if r["calibration_id"] is None else f"c-{r['calibration_id']}"}
        if with_result:
            d["result"] = json.loads(r["json"])
        return d

    def run_verification(self, rid: str) -> dict | None:
        r = self._one("SELECT * FROM verifications WHERE run_id=?", (parse_id(rid, "r"),))
        return None if r is None else self._verification_row(r, True)

    def list_verifications(self, head: str, limit: int = 500, calibration: str | None = None,
                           with_result: bool = False) -> list[dict]:
        """Newest first."""
        if calibration is None:
            rows = self._all("SELECT * FROM verifications WHERE head=? ORDER BY id DESC LIMIT ?", (head, limit))
        else:
            rows = self._all("SELECT * FROM verifications WHERE head=? AND calibration_id=? ORDER BY id DESC LIMIT ?",
                             (head, parse_id(calibration, "c"), limit))
        return [self._verification_row(r, with_result) for r in rows]

    def put_schedules(self, head: str, schedules: list[dict], who: str | None) -> None:
        self._exec("INSERT OR REPLACE INTO schedules (head, json, updated, who) VALUES (?, ?, ?, ?)",
                   (head, json.dumps(schedules), now_iso(), who))

    def get_schedules(self, head: str) -> dict | None:
        """{"schedules": [...], "updated", "who"} as last PUT, or None (the configuration's apply)."""
        r = self._one("SELECT * FROM schedules WHERE head=?", (head,))
        return None if r is None else {"schedules": json.loads(r["json"]), "updated": r["updated"], "who": r["who"]}

    def mark_schedule_start(self, head: str, signature: str, started: float) -> None:
        self._exec("INSERT OR REPLACE INTO schedule_starts (head, signature, started) VALUES (?, ?, ?)",
                   (head, signature, float(started)))

    def schedule_start(self, head: str, signature: str) -> float | None:
        r = self._one("SELECT started FROM schedule_starts WHERE head=? AND signature=?", (head, signature))
        return None if r is None else float(r["started"])

    def put_baseline(self, calibration: str, rid: str, baseline: dict, images: list[bytes]) -> None:
        n = parse_id(calibration, "c")
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute("DELETE FROM baseline_images WHERE calibration_id=?", (n,))
                self._db.execute("INSERT OR REPLACE INTO rotation_baselines (calibration_id, run_id, time, json) "
                                 "VALUES (?, ?, ?, ?)", (n, parse_id(rid, "r"), now_iso(), json.dumps(baseline)))
                for i, png in enumerate(images):
                    self._db.execute("INSERT INTO baseline_images (calibration_id, idx, png) VALUES (?, ?, ?)",
                                     (n, i, sqlite3.Binary(png)))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def get_baseline(self, calibration: str) -> tuple[dict, list[bytes]] | None:
        """(baseline, its images as PNG) of the board-free check for ``calibration``, or None."""
        n = parse_id(calibration, "c")
        r = self._one("SELECT * FROM rotation_baselines WHERE calibration_id=?", (n,))
        if r is None:
            return None
        imgs = self._all("SELECT png FROM baseline_images WHERE calibration_id=? ORDER BY idx", (n,))
        return {**json.loads(r["json"]), "run": f"r-{r['run_id']}", "time": r["time"]}, [bytes(i["png"]) for i in imgs]

    # -- retention ------------------------------------------------------------------------------
    def prune(self, *, runs_before: str | None = None, images_before: str | None = None,
              audit_before: str | None = None, batch: int = 500) -> dict:
        """Delete what is older than each ISO time given (None keeps it): finished runs with their events,
        station images and verification results; station images alone; audit records. Never a queued or
        running run, nor the run of a calibration (calibrations are kept), nor one a board-free baseline came
        from, nor a head's newest verification (what its card shows).
        Each kind in transactions of at most ``batch`` runs or rows, so a writer waits milliseconds, not
        minutes. Returns how many of each were deleted."""
        counts = {"runs": 0, "station_images": 0, "audit": 0}
        keep = ("state NOT IN ('queued', 'running') AND calibration_id IS NULL "
                "AND ('r-' || id) NOT IN (SELECT source FROM calibrations WHERE source IS NOT NULL) "
                "AND id NOT IN (SELECT run_id FROM rotation_baselines WHERE run_id IS NOT NULL) "
                "AND id NOT IN (SELECT MAX(run_id) FROM verifications GROUP BY head)")
        while runs_before is not None:
            with self._transaction() as db:
                ids = [r[0] for r in db.execute(
                    f"SELECT id FROM runs WHERE created < ? AND {keep} ORDER BY id LIMIT ?",
                    (runs_before, batch)).fetchall()]
                if not ids:
                    break
                marks = ",".join("?" * len(ids))
                for table in ("run_events", "station_images", "verifications"):
                    db.execute(f"DELETE FROM {table} WHERE run_id IN ({marks})", ids)
                db.execute(f"DELETE FROM runs WHERE id IN ({marks})", ids)
                counts["runs"] += len(ids)
        while images_before is not None:
            with self._transaction() as db:
                cur = db.execute("DELETE FROM station_images WHERE rowid IN (SELECT s.rowid FROM station_images s "
                                 "JOIN runs r ON r.id = s.run_id WHERE r.created < ? AND r.state NOT IN "
                                 "('queued', 'running') LIMIT ?)", (images_before, batch))
                if cur.rowcount <= 0:
                    break
                counts["station_images"] += cur.rowcount
        while audit_before is not None:
            with self._transaction() as db:
                cur = db.execute("DELETE FROM audit WHERE id IN (SELECT id FROM audit WHERE time < ? ORDER BY id "
                                 "LIMIT ?)", (audit_before, batch))
                if cur.rowcount <= 0:
                    break
                counts["audit"] += cur.rowcount
        return counts

    # -- presets --------------------------------------------------------------------------------
    def save_preset(self, head: str, name: str, pan_steps: int, tilt_steps: int) -> dict:
        self._exec("INSERT OR REPLACE INTO presets (head, name, pan_steps, tilt_steps, created) "
                   "VALUES (?, ?, ?, ?, ?)", (head, name, int(pan_steps), int(tilt_steps), now_iso()))
        return self.get_preset(head, name)

    def get_preset(self, head: str, name: str) -> dict:
        r = self._one("SELECT * FROM presets WHERE head=? AND name=?", (head, name))
        if r is None:
            raise NotFound(f"head {head!r} has no preset {name!r}")
        return dict(r)

    def list_presets(self, head: str) -> list[dict]:
        return [dict(r) for r in self._all("SELECT * FROM presets WHERE head=? ORDER BY name", (head,))]

    def delete_preset(self, head: str, name: str) -> None:
        if self._exec("DELETE FROM presets WHERE head=? AND name=?", (head, name)).rowcount == 0:
            raise NotFound(f"head {head!r} has no preset {name!r}")

    # -- audit ----------------------------------------------------------------------------------
    def audit(self, who: str, head: str | None, action: str, detail: dict | None = None) -> bool:
        """Record who did what; False when it can't be written (a full disk): logged and counted, never
        raised, because the command it records has already gone to the head and must be reported so."""
        try:
            self._exec("INSERT INTO audit (time, who, head, action, detail) VALUES (?, ?, ?, ?, ?)",
                       (now_iso(), who, head, action, json.dumps(detail) if detail is not None else None))
            return True
        except Exception as e:
            self.audit_failures += 1
            log.error("audit record not written (%s): %s by %s on %s %s", e, action, who, head, detail)
            if self.on_audit_failure is not None:
                self.on_audit_failure(e)
            return False

    def audit_log(self, head: str | None = None, limit: int = 100) -> list[dict]:
        if head is None:
            rows = self._all("SELECT * FROM audit ORDER BY id DESC LIMIT ?", (limit,))
        else:
            rows = self._all("SELECT * FROM audit WHERE head=? ORDER BY id DESC LIMIT ?", (head, limit))
        return [{"time": r["time"], "who": r["who"], "head": r["head"], "action": r["action"],
                 "detail": json.loads(r["detail"]) if r["detail"] else None} for r in rows]
