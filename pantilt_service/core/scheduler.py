"""The scheduler: one thread that starts each head's scheduled runs when they are due, and acts on drift.

Schedules (:mod:`pantilt_service.core.schedules`) come from the configuration's ``[[heads.schedules]]``
unless a ``PUT /heads/{id}/schedules`` stored others (they survive a restart). A due schedule starts
its run through the one run-start path (:func:`pantilt_service.core.runs.start_run`), so it takes the
head's lease like any run. It waits, and says so in the schedule's status and a ``schedule`` event,
while the head is leased (it never interrupts a run), unreachable, or was moved by an operator
within the schedule's ``quiet`` time (default 5 minutes).

What a run found is acted on in a chain of runs, each stored like any run
(:mod:`pantilt_service.core.schedule_chains`). A halt of the head (any door's) ends a chain before its
next run, and due runs wait the ``quiet`` time after it as after an operator's move.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import datetime, timezone

from .commands import StartRun
from .errors import BusyError, NotFound, PanTiltError
from .leased import OWN_HALTS
from .schedule_chains import WHO, ScheduleChains
from .schedules import Schedule, next_due, parse_schedules

log = logging.getLogger("pantilt.scheduler")

TICK_S = 0.5
FINISHED = ("succeeded", "failed", "cancelled", "interrupted")
RESET_REASON = "the unit answered again after its link was down (a power cycle re-homes it)"


def configured_schedules(config) -> dict[str, list[Schedule]]:
    """Each head's ``[[heads.schedules]]`` of ``config``, validated (ConfigError naming ``heads[0].schedules[1].cron``)."""
    return {h.id: parse_schedules(h.schedules, f"heads[{i}].schedules") for i, h in enumerate(config.heads)}


def clock_keys(schedules: list[Schedule]) -> list[str]:
    """Each schedule's key: what it is (its signature), and which of equal ones it is."""
    seen: dict[str, int] = {}
    keys = []
    for s in schedules:
        sig = s.signature()
        keys.append(f"{sig}#{seen.get(sig, 0)}")
        seen[sig] = seen.get(sig, 0) + 1
    return keys


def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    return datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


class Scheduler(ScheduleChains):
    """Starts due scheduled runs for every head of a :class:`~pantilt_service.core.service.Service`."""

    def __init__(self, service, *, tick_s: float = TICK_S, clock=time.time):
        self.service = service
        self.tick_s = tick_s
        self.clock = clock
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._schedules: dict[str, list[Schedule]] = {}
        self._source: dict[str, str] = {}
        # each schedule's clock is kept under its key (what it is, not where it is in the list): saving the
        # list with one changed restarts that one's, not the others'
        self._keys: dict[str, list[str]] = {}
        self._anchor: dict[tuple[str, str], float] = {}     # (head, key) -> when it came into force
        self._last: dict[tuple[str, str], float | None] = {}   # (head, key) -> its last start (read once)
        self._due_cache: dict[tuple[str, str], tuple] = {}  # (head, key) -> (last, anchor, next due)
        self._status: dict[tuple[str, int], dict] = {}
        self._pending: dict[tuple[str, int], str] = {}
        self._chains: dict[str, threading.Thread] = {}
        self._down: set[str] = set()
        self._reconnects: dict[str, int] = {}
        self._halts_lock = threading.Lock()   # taken by halt listeners under a worker's lock: nothing else inside
        self._halts: dict[str, tuple[int, float]] = {}   # head -> (operator halts so far, monotonic time of the last)
        service.bus.listen(self._on_event)
        for w in service.workers.values():
            w.on_halt(lambda reason, head=w.id: self._on_halt(head, reason))
        # the configuration's [[heads.schedules]], validated now: a service does not start with a bad one
        self._configured: dict[str, list[Schedule]] = configured_schedules(service.config)

    # -- the head's schedules -----------------------------------------------------------------------
    def schedules(self, head_id: str) -> list[Schedule]:
        with self._lock:
            if head_id not in self._schedules:
                w = self.service.worker(head_id)
                stored = self.service.store.get_schedules(head_id)
                if stored is None:
                    self._schedules[head_id], self._source[head_id] = list(self._configured.get(w.id, [])), "config"
                else:
                    try:
                        self._schedules[head_id] = parse_schedules(stored["schedules"], "schedules")
                        self._source[head_id] = "stored"
                    except PanTiltError as e:   # stored by an older version that took what this one refuses
                        log.error("head %s: stored schedules can't be used (%s); the configuration's apply", head_id, e)
                        self._schedules[head_id], self._source[head_id] = \
                            list(self._configured.get(w.id, [])), "config"
                self._keys[head_id] = clock_keys(self._schedules[head_id])
                now = self.clock()
                for k in self._keys[head_id]:
                    self._anchor.setdefault((head_id, k), now)
            return self._schedules[head_id]

    def put(self, head_id: str, items, who: str | None) -> list[dict]:
        """Replace the head's schedules (validated: ConfigError naming e.g. ``schedules[1].every``); the new view."""
        self.service.worker(head_id)
        parsed = parse_schedules(items, "schedules")
        self.service.store.put_schedules(head_id, [s.as_dict() for s in parsed], who)
        self.schedules(head_id)
        with self._lock:
            old = {k: i for i, k in enumerate(self._keys.get(head_id, []))}
            keys = clock_keys(parsed)
            status, pending = {}, {}
            now = self.clock()
            for j, k in enumerate(keys):
                if k in old:   # unchanged: its clock, status and pending reset go on
                    i = old[k]
                    if (head_id, i) in self._status:
                        status[(head_id, j)] = self._status[(head_id, i)]
                    if (head_id, i) in self._pending:
                        pending[(head_id, j)] = self._pending[(head_id, i)]
                else:
                    self._anchor[(head_id, k)] = now
            for key in [k for k in self._status if k[0] == head_id]:
                self._status.pop(key)
            for key in [k for k in self._pending if k[0] == head_id]:
                self._pending.pop(key)
            self._status.update(status)
            self._pending.update(pending)
            self._schedules[head_id], self._source[head_id], self._keys[head_id] = parsed, "stored", keys
        self.service.bus.publish({"type": "schedules", "head": head_id, "count": len(parsed), "who": who})
        return self.view(head_id)

    def view(self, head_id: str) -> list[dict]:
        """The schedules as ``GET /heads/{id}/schedules`` shows them: section 7's keys, ``index`` and ``status``."""
        out = []
        now = self.clock()
        for i, s in enumerate(self.schedules(head_id)):
            with self._lock:
                st = dict(self._status.get((head_id, i), {"state": "idle", "message": None}))
                pending = self._pending.get((head_id, i))
            last = self._last_start(head_id, i, s)
            due = self._next_due(head_id, i, s, now)
            st.update(source=self._source.get(head_id, "config"), last_started=_iso(last), next_due=_iso(due),
                      pending=pending, enabled=s.enabled)
            out.append({"index": i, **s.as_dict(), "status": st})
        return out

    # -- running --------------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="pantilt-scheduler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def run_now(self, head_id: str, index: int, who: str) -> dict:
        """Start schedule ``index`` now (no quiet wait; a run going is still not interrupted): its first run."""
        schedules = self.schedules(head_id)
        if not 0 <= index < len(schedules):
            raise NotFound(f"head {head_id} has no schedule {index} (it has {len(schedules)}: "
                           f"0..{len(schedules) - 1})" if schedules else f"head {head_id} has no schedules")
        with self._lock:
            chain = self._chains.get(head_id)
            if chain is not None and chain.is_alive():
                raise BusyError(f"head {head_id}'s scheduled runs are going ({self._running_text(head_id)}); "
                                "wait for them to end")
        return self._launch(head_id, index, schedules[index], "run now", who)

    def _loop(self) -> None:
        while not self._stop.wait(self.tick_s):
            for head_id in list(self.service.workers):
                try:
                    self._tick(head_id)
                except Exception:
                    log.exception("scheduler: head %s", head_id)

    def _tick(self, head_id: str) -> None:
        self.service.verifications.latest(head_id)   # keeps the gauges with the active calibration
        self._watch_link(head_id)
        with self._lock:
            chain = self._chains.get(head_id)
        if chain is not None and chain.is_alive():
            return
        now = self.clock()
        for i, s in enumerate(self.schedules(head_id)):
            if not s.enabled:
                continue
            reason = self._due(head_id, i, s, now)
            if reason is None:
                continue
            wait = self._blocker(head_id, s)
            if wait is not None:
                self._set_status(head_id, i, "waiting", wait, reason=reason)
                continue
            try:
                self._launch(head_id, i, s, reason, WHO)
            except PanTiltError as e:
                # refused before anything moved (a run started meanwhile, no calibration, no plan): try later
                why = self._blocker(head_id, s) if isinstance(e, BusyError) else None
                self._set_status(head_id, i, "waiting", why or f"the run could not start: {e}", reason=reason)
                continue
            return   # one chain at a time per head

    def _due(self, head_id: str, i: int, s: Schedule, now: float) -> str | None:
        with self._lock:
            pending = self._pending.get((head_id, i))
        if pending is not None:
            return f"after reset: {pending}"
        due = self._next_due(head_id, i, s, now)
        if due is not None and now >= due:
            return f"every {s.every}" if s.every else f"cron {s.cron!r}"
        return None

    def _blocker(self, head_id: str, s: Schedule) -> str | None:
        """Why a due schedule must wait now (None: it may start)."""
        w = self.service.worker(head_id)
        st = w.state()
        if not st.connected:
            return f"head {head_id} is not connected ({st.error}); the run waits for it"
        if w.leased_by is not None:
            return f"run {w.leased_by} is going; a scheduled run never interrupts one and waits for it to end"
        last = w.last_operator_move
        if last is not None and s.quiet_s > 0:
            ago = time.monotonic() - last
            if ago < s.quiet_s:
                return (f"an operator moved the head {ago:.0f} s ago; the run waits until the head has been left "
                        f"alone for {s.quiet}")
        halted = self._last_halt(head_id)
        if halted is not None and s.quiet_s > 0:
            ago = time.monotonic() - halted
            if ago < s.quiet_s:
                return (f"the head was halted {ago:.0f} s ago; the run waits until the head has been left alone "
                        f"for {s.quiet}")
        if s.kind == "verify" and self.service.active_calibration(head_id) is None:
            return f"head {head_id} has no active calibration to verify"
        return None

    def _set_status(self, head_id: str, i: int, state: str, message: str | None, **extra) -> None:
        with self._lock:
            old = self._status.get((head_id, i), {})
            changed = old.get("state") != state or old.get("message") != message
            st = {**old, "state": state, "message": message, **extra}
            if changed:
                st["since"] = _iso(self.clock())
            self._status[(head_id, i)] = st
        if changed:
            self.service.bus.publish({"type": "schedule", "head": head_id, "schedule": i, "state": state,
                                      "message": message, **{k: v for k, v in extra.items() if k in ("run", "reason")}})

    def _key(self, head_id: str, i: int, s: Schedule) -> str:
        with self._lock:
            keys = self._keys.get(head_id)
            return keys[i] if keys is not None and i < len(keys) else clock_keys([s])[0]

    def _last_start(self, head_id: str, i: int, s: Schedule) -> float | None:
        """When the schedule last started (kept in the store over restarts; read from it once)."""
        k = self._key(head_id, i, s)
        with self._lock:
            if (head_id, k) in self._last:
                return self._last[(head_id, k)]
        store = self.service.store
        last = store.schedule_start(head_id, k)
        if last is None:   # kept by an older version under the schedule's place in the list
            last = store.schedule_start(head_id, f"{i}:{s.signature()}")
        with self._lock:
            self._last[(head_id, k)] = last
        return last

    def _next_due(self, head_id: str, i: int, s: Schedule, now: float) -> float | None:
        """``next_due``, worked out again only when the last start or the anchor changed (not every tick)."""
        k = self._key(head_id, i, s)
        last = self._last_start(head_id, i, s)
        with self._lock:
            anchor = self._anchor.setdefault((head_id, k), now)
            cached = self._due_cache.get((head_id, k))
        if cached is not None and cached[:2] == (last, anchor):
            return cached[2]
        due = next_due(s, last, anchor)
        with self._lock:
            self._due_cache[(head_id, k)] = (last, anchor, due)
        return due

    # -- halts -----------------------------------------------------------------------------------------
    def _on_halt(self, head_id: str, reason: str) -> None:
        """A halt of the head (any door's; not a run's own nor a cancel's): the chain going stops before its next
        run, and due runs wait the quiet time, as after an operator's move."""
        if reason in OWN_HALTS:
            return
        with self._halts_lock:
            n, _ = self._halts.get(head_id, (0, 0.0))
            self._halts[head_id] = (n + 1, time.monotonic())

    def _halt_count(self, head_id: str) -> int:
        with self._halts_lock:
            return self._halts.get(head_id, (0, 0.0))[0]

    def _last_halt(self, head_id: str) -> float | None:
        with self._halts_lock:
            got = self._halts.get(head_id)
        return None if got is None else got[1]

    def _running_text(self, head_id: str) -> str:
        with self._lock:
            runs = [st.get("run") for (h, _), st in self._status.items()
                    if h == head_id and st.get("state") == "running"]
        return ", ".join(r for r in runs if r) or "starting"

    # -- a chain of runs -------------------------------------------------------------------------------
    def _launch(self, head_id: str, i: int, s: Schedule, reason: str, who: str) -> dict:
        """Start the schedule's first run (refusals raise here, before anything moves) and the chain after it."""
        svc = self.service
        extra = {"schedule": i, "trigger": reason}
        halts = self._halt_count(head_id)   # a halt from here on ends the chain before its next run
        active = svc.active_calibration(head_id)
        if s.kind == "verify" or active is not None:
            first = self._start(head_id, self._verify_cmd(s), who, extra)
            step = "verify"
        else:
            first = self._start(head_id, self._calibrate_cmd(head_id, s, None), who, extra)
            step = "calibrate"
        started = self.clock()
        k = self._key(head_id, i, s)
        svc.store.mark_schedule_start(head_id, k, started)
        with self._lock:
            self._last[(head_id, k)] = started
        with self._lock:
            self._pending.pop((head_id, i), None)
        self._set_status(head_id, i, "running", f"{s.describe()}: run {first} started ({reason})", run=first,
                         reason=reason)
        t = threading.Thread(target=self._chain, args=(head_id, i, s, extra, who, first, step, halts),
                             name=f"schedule-{head_id}-{i}", daemon=True)
        with self._lock:
            self._chains[head_id] = t
        t.start()
        return {"schedule": i, "run": first, "kind": s.kind, "trigger": reason}

    def _start(self, head_id: str, cmd: StartRun, who: str, extra: dict, **options) -> str:
        from .runs import start_run
        rid = start_run(self.service, head_id, cmd, who, extra=extra, **options)
        try:
            self.service.store.audit(who, head_id, "verify" if cmd.kind == "verify" else "calibrate",
                                     {"run": rid, "origin": "schedule", **extra})
        except Exception:
            log.exception("audit of scheduled run %s", rid)
        return rid

    # -- resets ----------------------------------------------------------------------------------------
    def _watch_link(self, head_id: str) -> None:
        """A link the transport reopened (a serial server's connection dropped as the unit lost power) is a
        reset too, though the worker never saw it down."""
        try:
            n = self.service.worker(head_id).health().get("reconnects")
        except Exception:   # a unit being replaced: the next tick looks again
            return
        if not isinstance(n, int):
            return
        with self._lock:
            seen = self._reconnects.get(head_id)
            self._reconnects[head_id] = n
        if seen is not None and n > seen:
            self._mark_reset(head_id, "the unit's link was reopened (a power cycle re-homes the unit)")

    def _mark_reset(self, head_id: str, reason: str) -> None:
        with self._lock:
            for i, s in enumerate(self._schedules.get(head_id, ())):
                if s.after == "reset" and s.enabled:
                    self._pending[(head_id, i)] = reason

    # -- events ----------------------------------------------------------------------------------------
    def _on_event(self, ev: dict) -> None:
        """From the publishing thread: the unit's link coming back (a power cycle re-homes it), or a reset."""
        kind, head = ev.get("type"), ev.get("head")
        if kind == "link_down":
            with self._lock:
                self._down.add(head)
            return
        if kind == "link_up":
            with self._lock:
                if head not in self._down:
                    return
                self._down.discard(head)
            reason = RESET_REASON
        elif kind == "unit_reset":
            reason = ev.get("reason") or "the unit was reset"
        else:
            return
        self._mark_reset(head, reason)
