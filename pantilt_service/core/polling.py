"""What the worker learns from its unit and tells: polls, the head's state, move events, the stops.

:class:`Polling` is the part of :class:`~pantilt_service.core.worker.HeadWorker` that runs between
commands: it reads the unit (fast while moving, slow when idle), keeps the state served from
memory, publishes move and link events, stops a continuous move before a limit
(:mod:`pantilt_service.core.guard`) or when its dead-man runs out, and, at bring-up, stops a head
found moving that this process did not command.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from .ports import now_iso

from . import guard
from .errors import CommandTimeout, PanTiltError, UnavailableError

log = logging.getLogger("pantilt.heads")

POLL_VELOCITY_S = 0.05   # 20 Hz while a continuous move runs: it is stopped before a limit from these reads
POLL_MOVING_S = 0.12     # ~8 Hz while moving
POLL_IDLE_S = 0.6        # ~1.7 Hz idle
SPEED_BASELINE_S = 2 * POLL_VELOCITY_S    # the speed the guard brakes for, over this long (guard.seen_speed)
SPEED_READS = 8                           # the reads it looks back over
REST_WAIT_S = 3.0        # a halted move's move_aborted waits at most this long for a read of the head at rest


@dataclass
class HeadState:
    """What the service knows of a head, served from memory."""
    connected: bool = False
    moving: bool = False
    pan_steps: int | None = None
    tilt_steps: int | None = None
    #: "unit" (read from it), "estimated" (a unit that never answers: from the commands sent, see
    #: drivers/pelco_d/estimate.py) or "unknown" (after a fault until re-read, or a silent unit before its first move)
    position_source: str = "unknown"
    error: str | None = None
    time: str = field(default_factory=now_iso)
    velocity: bool = False

    @property
    def position_known(self) -> bool:
        return self.position_source in KNOWN_SOURCES and self.pan_steps is not None

    @property
    def move_status(self) -> str:
        if not self.connected or self.position_source not in KNOWN_SOURCES:
            return "UNKNOWN"
        return "MOVING" if self.moving else "IDLE"

    def copy(self) -> "HeadState":
        return HeadState(**self.__dict__)


KNOWN_SOURCES = ("unit", "estimated")


def position_source(unit) -> str:
    """Where the unit's position comes from now (drivers: PanTiltUnit.position_source)."""
    return getattr(unit, "position_source", "unit")


class Polling:
    """Mixed into HeadWorker: the methods its thread runs between commands (they share its attributes)."""

    def stop_lag(self) -> float:
        """How old a read can be when the stop it prompts goes out (see guard.stop_lag)."""
        return guard.stop_lag(POLL_VELOCITY_S, self._poll_s)

    def _bring_up_check(self) -> None:
        """At bring-up, from the first two polls that read the unit (one that failed says nothing of it): a
        head moving that this process did not command (e.g. left jogging by a service that crashed, its
        dead-man gone with it) is stopped, once, and an event says so."""
        if self._brought_up:
            return
        s = self.state()
        if s.error is not None:
            return
        first = self._first_read
        if first is None and not s.moving and s.pan_steps is not None:
            # one round of reads can miss a head turned at a speed rather than to a target (a FLIR left in
            # velocity mode gives its target as where it is): the position at the next poll does not
            self._first_read = (s.pan_steps, s.tilt_steps, self._moves_sent)
            self._fast_until = max(self._fast_until, time.monotonic() + 2 * POLL_MOVING_S)
            return
        self._brought_up = True
        moved = first is not None and first[2] == self._moves_sent and (s.pan_steps, s.tilt_steps) != first[:2]
        if s.moving or moved:
            self._stop_found_moving()

    def _stop_found_moving(self) -> None:
        if not self.stop_found_moving or self._move is not None or self._deadline is not None:
            return
        t0 = time.perf_counter()
        try:
            self.unit.halt()
        except PanTiltError as e:
            self._count_error("halt", e)
            log.warning("head %s was found moving at start-up and could not be stopped: %s", self.id, e)
            return
        finally:
            self._observe("halt", t0)
        log.warning("head %s was found moving at start-up, not commanded by this service: halted", self.id)
        self._fast_until = time.monotonic() + 2.0
        self._abort_move("found moving at start-up", always=True)

    def _guard_limits(self, p: int, t: int, speeds: tuple[float, float]) -> None:
        """During a continuous move: stop each axis that could no longer stop inside its limit."""
        m = self._move
        if m is None or m["kind"] != "velocity" or self._deadline is None or not m.get("velocity"):
            return
        v = list(m["velocity"])
        stop = guard.axes_to_stop(self._limits, self._resolution, v, (p, t), speeds, self.stop_lag())
        if not any(stop):
            return
        for i in range(2):
            if stop[i]:
                v[i] = 0.0
        try:
            if any(v):
                self.unit.velocity(v[0], v[1])      # the other axis goes on
                m["velocity"] = tuple(v)
                return
            self.unit.halt()
        except PanTiltError as e:
            self._count_error("limit_stop", e)
            self._deadline = time.monotonic()      # the dead-man retries the stop at once
            return
        self._deadline = None
        self._set_state(velocity=False)
        self._end_move("move_completed", "limit")
        self._fast_until = time.monotonic() + 2.0

    def _deadman(self) -> None:
        try:
            self.unit.halt()
        except PanTiltError as e:
            self._count_error("deadman", e)
            self._fault(e)
            # the head may still be spinning (the link was down): keep the dead-man armed until a halt gets through
            self._deadline = time.monotonic() + 0.25
            return
        self._deadline = None
        self._set_state(velocity=False)
        self._end_move("move_completed", "deadman")
        self._fast_until = time.monotonic() + 2.0

    # -- moves and polling -------------------------------------------------------------------------
    def _started(self, kind, pan, tilt, velocity=None, via=None, rising=None) -> None:
        """``via``: the waypoint of a move finishing from below; ``rising``: the axes it leaves with their gears
        pushed up, once it arrives (guard.Approach.rising). Until then no axis is known to be."""
        self._moves_sent += 1
        self._rising = (False, False)
        self._publish_rest(force=True)   # a halted move's end, before the next move's start
        if self._move is not None:
            self._end_move("move_aborted", "superseded")
        if kind != "velocity" and self._deadline is not None:
            self._deadline = None   # a position move ends the continuous one
        self._move = {"kind": kind, "target": (pan, tilt), "t0": time.monotonic(), "seen_moving": False,
                      "velocity": velocity, "via": via, "epoch": self._cmd_epoch, "rising": rising}
        self._set_state(moving=True)
        ev = {"type": "move_started", "head": self.id, "kind": kind}
        if kind == "velocity":
            ev["velocity_steps_s"] = list(velocity)
        else:
            ev["target_steps"] = [pan, tilt]
            if via is not None:
                ev["via_steps"] = list(via)
        self.bus.publish(ev)

    def _abort_move(self, reason: str, *, always: bool = False) -> None:
        """A halted move (or one found running) ends now; its ``move_aborted`` goes out once a poll begun
        after the halt sees the head at rest, with where it came to rest: the last read before the halt
        lags the head, and the head brakes on after it."""
        m, self._move = self._move, None
        self._rising = (False, False)
        if m is None and not always:
            return
        ev = {"type": "move_aborted", "head": self.id, "reason": reason}
        if m is not None:
            ev["kind"] = m["kind"]
            if m["kind"] != "velocity":
                ev["target_steps"] = list(m["target"])
        with self._cond:
            earlier, self._resting = self._resting, (time.monotonic(), ev)
        if earlier is not None:   # halted again while braking: the first halt's move ended here
            s = self.state()
            self.bus.publish({**earlier[1], "position_steps": [s.pan_steps, s.tilt_steps]})

    def _publish_rest(self, poll_started: float | None = None, moving: bool = True, *, force: bool = False) -> None:
        """The pending ``move_aborted`` with the position just read, when that read says the head rests
        (or it waited ``REST_WAIT_S``, or ``force``: a new move, a fault)."""
        with self._cond:
            pending = self._resting
            if pending is None:
                return
            since, ev = pending
            if not force and (poll_started is None or poll_started < since
                              or (moving and time.monotonic() - since < REST_WAIT_S)):
                return
            self._resting = None
        s = self.state()
        self.bus.publish({**ev, "position_steps": [s.pan_steps, s.tilt_steps]})

    def _end_move(self, kind: str, reason: str) -> None:
        m, self._move = self._move, None
        arrived = m is not None and kind == "move_completed" and reason == "arrived" and m.get("rising")
        self._rising = tuple(m["rising"]) if arrived else (False, False)
        if kind == "move_aborted" and m is None:
            return
        s = self.state()
        ev = {"type": kind, "head": self.id, "reason": reason, "position_steps": [s.pan_steps, s.tilt_steps]}
        if m is not None:
            ev["kind"] = m["kind"]
            if m["kind"] != "velocity":
                ev["target_steps"] = list(m["target"])
        self.bus.publish(ev)

    def _poll(self) -> None:
        self._last_poll = started = time.monotonic()
        t0 = time.perf_counter()
        read_start = self._last_poll
        try:
            source = position_source(self.unit)
            if source == "unknown":
                # a unit that never answers, before its first absolute move: nothing to read or estimate yet
                moving, (p, t) = bool(self.unit.is_moving()), (None, None)
            else:
                # one round of reads: when it says stopped, its position is the final one
                moving, (p, t) = self.unit.motion()
                moving = bool(moving)
            notices = self.unit.notices()
        except PanTiltError as e:
            self._count_error("poll", e)
            self._fault(e)
            return
        finally:
            self._observe("poll", t0)
        self._publish_notices(notices)
        now = time.monotonic()
        self._poll_s = 0.7 * self._poll_s + 0.3 * (time.perf_counter() - t0)
        if p is not None:
            with self._state_lock:
                self._history.append(((read_start + now) / 2, p, t))
                recent = list(self._history)[-SPEED_READS:]
            self._guard_limits(p, t, guard.seen_speed(recent, SPEED_BASELINE_S))
        was = self.state()
        self._set_state(connected=True, pan_steps=p, tilt_steps=t, moving=moving, position_source=source,
                        error=None, velocity=self._deadline is not None)
        # back after a fault (which leaves the position unknown); a silent unit's "unknown" is no fault
        if not was.connected or (was.position_source == "unknown" and was.error is not None):
            self.bus.publish({"type": "link_up", "head": self.id})
        self._publish_rest(started, moving)
        if self.metrics is not None and self.unit is not None:
            self.metrics.reconnects.labels(self.id).set(self.unit.health().reconnects)
        m = self._move
        if m is not None:
            if moving:
                m["seen_moving"] = True
            elif m["kind"] != "velocity":
                goal = m.get("via") or m["target"]
                at_goal = all(v is None or v == q for v, q in zip(goal, (p, t)))
                if at_goal or m["seen_moving"] or time.monotonic() - m["t0"] > 1.0:
                    if m.get("via") is not None:
                        self._finish_approach(m)
                    else:
                        self._end_move("move_completed", "arrived" if at_goal else "stopped")
            elif m["seen_moving"] and self._deadline is None:
                self._end_move("move_completed", "stopped")
        if (p, t, moving) != (was.pan_steps, was.tilt_steps, was.moving) or not was.connected:
            self._publish_state()

    def _finish_approach(self, m: dict) -> None:
        """The final leg of a move that turned back below its target (``approach_to``): sent from the poll that
        saw the head at rest at the waypoint, unless a halt or a newer move came since (it is the same move:
        no new move_started, the same move_seq)."""
        try:
            with self._wire():
                if self._move is not m or self._halts != m["epoch"]:
                    return
                self.unit.move_to(*m["target"])
                m.update(via=None, t0=time.monotonic(), seen_moving=False)
        except PanTiltError as e:
            self._count_error("move", e)
            self._fault(e)

    def _publish_notices(self, notices) -> None:
        """What the unit said by itself (FLIR: an axis stopped at a limit, a cable came loose)."""
        for n in notices:
            d = n.as_dict()
            self.bus.publish({**d, "type": "limit_hit" if d.get("kind") == "limit_hit" else "unit_notice",
                              "head": self.id, "notice": d.get("kind")})

    def _fault(self, e: Exception) -> None:
        was = self.state()
        self._set_state(connected=False if isinstance(e, (UnavailableError, CommandTimeout)) else was.connected,
                        position_source="unknown", error=str(e))
        self._publish_rest(force=True)
        if self._move is not None:
            self._end_move("move_aborted", f"link: {e}")
        if was.connected:
            if self.metrics is not None:
                self.metrics.link_down.labels(self.id).inc()
            self.bus.publish({"type": "link_down", "head": self.id, "error": str(e)})
            self._publish_state()

    def _set_state(self, **kw) -> None:
        with self._state_lock:
            for k, v in kw.items():
                setattr(self._state, k, v)
            self._state.time = now_iso()

    def _publish_state(self) -> None:
        s = self.state()
        self.bus.publish({"type": "state", "head": self.id, "connected": s.connected, "moving": s.moving,
                          "move_status": s.move_status, "pan_steps": s.pan_steps, "tilt_steps": s.tilt_steps,
                          "position_source": s.position_source, "error": s.error})

    # -- metrics ---------------------------------------------------------------------------------
    def _observe(self, kind: str, t0: float) -> None:
        self.commands += 1
        if self.metrics is not None:
            self.metrics.commands.labels(self.id, kind).inc()
            self.metrics.latency.labels(self.id, kind).observe(time.perf_counter() - t0)

    def _count_error(self, kind: str, e: Exception) -> None:
        if self.metrics is not None:
            self.metrics.errors.labels(self.id, type(e).__name__).inc()
