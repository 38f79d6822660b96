"""The per-head worker: one thread per head owns its unit; every command goes through its queue.

Commands from any number of clients go through the queue, one at a time on the
wire; a newer move replaces a pending one (ONVIF semantics); ``halt`` empties
the pending moves and goes straight to ``unit.halt()``, which takes the
transport's priority lock, so it never waits behind the queue. The worker
polls the unit in the background (fast while moving, slow when idle; see
:class:`~pantilt_service.core.polling.Polling`) and serves the state from
memory. A continuous (velocity) move carries a dead-man deadline that the
worker enforces: a lost client never leaves a head spinning. It is also
stopped, from 20 Hz polls, while it can still stop inside the head's limits
(:mod:`pantilt_service.core.guard`), and a continuous move into a limit the
head is already at is refused (``LimitError``).

A calibration run leases its head: other owners' moves get ``BusyError`` while
halt always works.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import contextvars
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from drivers.registry import open_unit
from pantilt_service.config import HeadConfig
from . import guard
from .camera import HeadCamera
from .errors import (BusyError, CommandTimeout, ConfigError, PanTiltError, ProtocolError, Superseded,
                     UnavailableError, Unsupported)
from .events import EventBus
from .polling import POLL_IDLE_S, POLL_MOVING_S, POLL_VELOCITY_S, HeadState, Polling, position_source

log = logging.getLogger("pantilt.heads")
#: (head id, its halt count) when the command being executed arrived at the core (``Control.execute``)
ARRIVAL: contextvars.ContextVar[tuple[str, int] | None] = contextvars.ContextVar("arrival", default=None)

OPEN_BACKOFF_S = (0.5, 10.0)
COMMAND_WAIT_S = 10.0    # how long a caller waits for its command to reach the wire
HISTORY_POLLS = 64       # polls remembered (3 s at 20 Hz): a tracker's frames are younger than that
MOVE_CALLS = frozenset({"move_to", "move_by", "velocity"})
#: the worker's kinds that move the head (``approach_to``: a position move that finishes from below)
MOVE_KINDS = frozenset({"move_to", "approach_to", "move_by", "velocity"})
PROXY_METHODS = frozenset({"position", "move_to", "move_by", "velocity", "halt", "set_speed", "set_acceleration",
                           "is_moving", "limits", "resolution", "health"})


@dataclass
class _Cmd:
    kind: str
    args: tuple
    owner: str | None
    future: concurrent.futures.Future
    is_move: bool = False
    epoch: int = 0          # the worker's halt count when it was queued
    unless_moved: int | None = None   # a follower's: only while the newest move sent is still this one

    @property
    def moves(self) -> bool:
        """A command that makes the head move (a halt cancels it if it hasn't reached the wire)."""
        return self.is_move or (self.kind == "call" and bool(self.args) and self.args[0] in MOVE_CALLS)



class HeadWorker(Polling):
    """The one thread that talks to a head's unit; see the module docstring."""

    def __init__(self, config: HeadConfig, bus: EventBus, *, metrics=None,
                 unit_factory: Callable | None = None, camera_factory: Callable | None = None,
                 stop_found_moving: bool = True):
        self.config = config
        self.stop_found_moving = stop_found_moving
        self._brought_up = False   # the bring-up check (a head found moving) is made
        self._first_read: tuple[int, int, int] | None = None   # its first read: pan, tilt, moves sent by then
        self.id = config.id
        self.bus = bus
        self.metrics = metrics
        self._unit_factory = unit_factory
        self.unit = None
        self._unit_ready = False
        self._next_open = 0.0
        self._open_backoff = OPEN_BACKOFF_S[0]
        self._state = HeadState(error="not connected yet")
        self._state_lock = threading.Lock()
        self._queue: collections.deque[_Cmd] = collections.deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.leased_by: str | None = None
        self.last_operator_move: float | None = None   # monotonic time of the last move not a run's
        self._lease_lock = threading.Lock()
        self._limits = None        # drivers.unit.Limits, intersected with the config's soft limits
        self._resolution = None
        self._speed_range = None    # drivers.unit.PanTiltUnit.speed_range(): None when the unit doesn't say
        self._move: dict | None = None      # the move in flight: {"kind", "target", "t0", "seen_moving"}
        self._deadline: float | None = None  # dead-man of the velocity move in flight (monotonic)
        self._resting: tuple[float, dict] | None = None   # a halted move's move_aborted, waiting for the head to rest
        self._fast_until = 0.0
        self._last_poll = 0.0
        self._poll_s = 0.05                 # how long a poll takes (smoothed): the reads lag the head by it
        # (monotonic mid-read, pan, tilt) of recent polls: where the head was when a frame was exposed
        self._history: collections.deque[tuple[float, int, int]] = collections.deque(maxlen=HISTORY_POLLS)
        self.camera = HeadCamera(self.id, config.camera, camera_factory)   # snapshots go through its lock
        self.commands = 0
        self._halts = 0            # halts so far (halt_count): a move queued before the latest one is never sent
        self._cmd_epoch = 0        # ... that of the command being executed
        self._moves_sent = 0       # moves put on the wire so far: which one is the newest
        self._tried = threading.Event()   # set once the first connection attempt has ended, either way
        self._halt_listeners: list[Callable[[str], None]] = []
        # per axis: it rests having come up by the whole approach (an approach_to's final leg), so a move
        # up from there arrives from below; any other move, a halt or a fault forgets it
        self._rising = (False, False)

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"head-{self.id}", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
        with self._cond:
            pending, self._queue = list(self._queue), collections.deque()
        for c in pending:
            _fail(c.future, UnavailableError(f"head {self.id} is shutting down"))
        if self.unit is not None:
            try:
                if self._deadline is not None:   # never leave a continuous move running behind us
                    self.unit.halt()
            except PanTiltError:
                pass
            try:
                self.unit.close()
            except Exception:
                log.exception("closing head %s", self.id)
        self.camera.close()

    # -- what clients see ---------------------------------------------------------------------------
    def state(self) -> HeadState:
        with self._state_lock:
            return self._state.copy()

    @property
    def limits(self):
        return self._limits

    @property
    def speed_range(self) -> dict[str, tuple[float, float]] | None:
        """The unit's slowest and fastest speed per axis (steps/s), where it says."""
        return self._speed_range

    @property
    def queued(self) -> int:
        """Commands waiting for the worker (not yet picked up)."""
        with self._cond:
            return len(self._queue)

    @property
    def pending_moves(self) -> int:
        """Moves waiting for the wire (a newer move or a halt drops them)."""
        with self._cond:
            return sum(1 for c in self._queue if c.moves)

    @property
    def busy(self) -> bool:
        """A move is in flight (position or continuous, its dead-man armed) or waits for the wire."""
        return self._move is not None or self._deadline is not None or self.pending_moves > 0

    @property
    def halt_count(self) -> int:
        """Halts so far: a caller that remembers it can tell whether a halt came since."""
        return self._halts

    def snapshot(self) -> np.ndarray:
        return self.camera.snapshot()

    def on_halt(self, listener: Callable[[str], None]) -> Callable[[], None]:
        """Call ``listener(reason)`` at every halt, before it is counted and sent (a run leasing the head ends
        on it, whatever it is doing then). It runs under the worker's queue lock: it must only take note
        (set an event), never wait. Returns the function that removes it."""
        with self._cond:
            self._halt_listeners.append(listener)

        def remove() -> None:
            with self._cond:
                if listener in self._halt_listeners:
                    self._halt_listeners.remove(listener)
        return remove

    def position_history(self) -> list[tuple[float, int, int]]:
        """Recent polls, oldest first: (monotonic time of the read, pan steps, tilt steps)."""
        with self._state_lock:
            return list(self._history)

    @property
    def moves_sent(self) -> int:
        """Moves put on the wire so far: a follower that remembers its own can tell whether another came since."""
        return self._moves_sent

    @property
    def resolution(self):
        return self._resolution

    def frames(self, n: int = 100) -> list[dict]:
        if self.unit is None:
            return []
        return [f.as_dict() for f in self.unit.frames.recent(n)]

    def health(self) -> dict:
        if self.unit is None:
            return {"connected": False}
        h = self.unit.health()
        return {"connected": h.connected, "reconnects": h.reconnects, "commands": h.commands, "errors": h.errors,
                "timeouts": h.timeouts, "last_error": h.last_error, "last_ok": h.last_ok}

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Wait for the first connection attempt; UnavailableError naming why when the unit wasn't reached."""
        self._tried.wait(timeout)
        if not self._unit_ready:
            raise UnavailableError(self.state().error or f"head {self.id} was not reached within {timeout:.0f} s")

    def wait_idle(self, timeout: float) -> tuple[int, int]:
        """Wait until the move in flight has ended and the head is still; its position then (steps)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = self.state()
            if self._move is None and not s.moving and s.position_known:
                return s.pan_steps, s.tilt_steps
            if not s.connected and self._tried.is_set():
                raise UnavailableError(s.error or f"head {self.id} is not connected")
            time.sleep(0.02)
        raise CommandTimeout(f"head {self.id} did not stop within {timeout:g} s")

    # -- leases ----------------------------------------------------------------------------------
    def lease(self, owner: str) -> None:
        with self._lease_lock:
            if self.leased_by is not None and self.leased_by != owner:
                raise BusyError(f"head {self.id} is in use by calibration run {self.leased_by}")
            self.leased_by = owner

    def release(self, owner: str) -> None:
        with self._lease_lock:
            if self.leased_by == owner:
                self.leased_by = None

    def check_lease(self, owner: str | None) -> None:
        held = self.leased_by
        if held is not None and held != owner:
            raise BusyError(f"head {self.id} is in use by calibration run {held}; halt still works")

    # -- commands --------------------------------------------------------------------------------
    def submit(self, kind: str, *args, owner: str | None = None) -> concurrent.futures.Future:
        """Queue a command; the future resolves when it has been sent (or fails with the reason).

        kinds: move_to(pan, tilt), approach_to(pan, tilt) (finishing from below by the head's
        ``approach_steps``: one command, its turn-back and final leg, that a halt or a newer move ends
        at either), move_by(dpan, dtilt), velocity(pan_sps, tilt_sps, timeout_s),
        speed(pan_sps, tilt_sps), call(method_name, *args). Inside ``Control.execute`` a command counts
        from the halts when it arrived (``ARRIVAL``), so a halt while its target was solved cancels it.
        """
        self.check_lease(owner)
        if self._stop.is_set():
            raise UnavailableError(f"head {self.id} is shutting down")
        is_move = kind in MOVE_KINDS
        if is_move and owner is None:   # a person (or a client) moving the head: scheduled runs wait a while
            self.last_operator_move = time.monotonic()
        cmd = _Cmd(kind, args, owner, concurrent.futures.Future(), is_move)
        with self._cond:
            arrived = ARRIVAL.get()
            cmd.epoch = arrived[1] if arrived is not None and arrived[0] == self.id else self._halts
            if is_move:
                # ONVIF: the newest move wins; one still waiting for the wire is dropped
                keep = collections.deque()
                for c in self._queue:
                    if c.is_move:
                        _fail(c.future, Superseded("replaced by a newer move before it was sent"))
                    else:
                        keep.append(c)
                self._queue = keep
            self._queue.append(cmd)
            self._cond.notify_all()
        return cmd.future

    def submit_unless_moved(self, move_seq: int, kind: str, *args) -> concurrent.futures.Future:
        """``submit`` a move only while the newest move sent is ``move_seq`` and none waits: a follower (a
        track) never replaces a newer move from anyone else; ``Superseded`` when one came."""
        with self._cond:
            if self._moves_sent != move_seq or any(c.moves for c in self._queue):
                raise Superseded("a newer move came from elsewhere")
            fut = self.submit(kind, *args)
            self._queue[-1].unless_moved = move_seq   # checked again when it is taken off the queue
            return fut

    def run(self, kind: str, *args, owner: str | None = None, timeout: float = COMMAND_WAIT_S):
        """``submit`` and wait (for threads other than the event loop)."""
        fut = self.submit(kind, *args, owner=owner)
        try:
            return fut.result(timeout)
        except concurrent.futures.TimeoutError:
            raise CommandTimeout(f"head {self.id}: the command was not sent within {timeout:.0f} s") from None

    def halt(self, reason: str = "halt") -> None:
        """Stop now: drops pending moves and sends the halt ahead of anything waiting for the port.

        Every move queued before it (a calibration run's too) is cancelled, also one the worker
        has already picked up but not yet sent. A halt that can't reach the unit leaves a
        continuous move's dead-man armed, so the worker keeps trying to stop the head.
        """
        with self._cond:
            # told before the halt is counted, so whatever the count refuses from here on (a run's next move)
            # finds its run already ending; and even when the unit can't be reached
            for listener in list(self._halt_listeners):
                try:
                    listener(reason)
                except Exception:
                    log.exception("head %s: a halt listener failed", self.id)
            self._halts += 1
            keep = collections.deque()
            for c in self._queue:
                if c.moves:
                    _fail(c.future, Superseded("cancelled by a halt"))
                else:
                    keep.append(c)
            self._queue = keep
        unit = self.unit
        if unit is None or not self._unit_ready:
            raise UnavailableError(f"head {self.id} is not connected ({self.state().error or 'no link'})")
        t0 = time.perf_counter()
        try:
            unit.halt()
        except PanTiltError as e:
            self._count_error("halt", e)
            if self._deadline is not None:   # the head may still be spinning: the dead-man retries at once
                self._deadline = time.monotonic()
                with self._cond:
                    self._cond.notify_all()
            raise
        finally:
            self._observe("halt", t0)
        self._deadline = None
        self._fast_until = time.monotonic() + 2.0
        self._abort_move(reason)
        with self._cond:
            self._cond.notify_all()

    def halt_if_newest(self, move_seq: int | None, reason: str = "halt") -> bool:
        """``halt`` unless a newer move than the one ``move_seq`` names went out (or waits) since.

        For a client stopping its own continuous move (a jog socket closing): the newest move wins,
        so another client's move that replaced it is not stopped.
        """
        with self._cond:
            newer = move_seq is None or self._moves_sent != move_seq or any(c.moves for c in self._queue)
        if newer:
            return False
        self.halt(reason)
        return True

    # -- the thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception:   # a bug in one step must not kill the head's only thread
                log.exception("head %s worker step failed", self.id)
                time.sleep(0.2)

    def _step(self) -> None:
        if not self._unit_ready and time.monotonic() >= self._next_open:
            self._connect()
        now = time.monotonic()
        fast = self._move is not None or self._deadline is not None or now < self._fast_until \
            or self._resting is not None
        interval = POLL_VELOCITY_S if self._deadline is not None else POLL_MOVING_S if fast else POLL_IDLE_S
        wait = max(0.0, self._last_poll + interval - now)
        if self._deadline is not None:
            wait = min(wait, max(0.0, self._deadline - now))
        if not self._unit_ready:
            wait = min(wait, max(0.02, self._next_open - now))
        with self._cond:
            if not self._queue and not self._stop.is_set():
                self._cond.wait(wait)
            cmd = self._queue.popleft() if self._queue else None
        if self._stop.is_set():
            if cmd is not None:
                _fail(cmd.future, UnavailableError(f"head {self.id} is shutting down"))
            return
        if cmd is not None:
            self._execute(cmd)
        if self._deadline is not None and time.monotonic() >= self._deadline:
            self._deadman()
        if self._unit_ready and time.monotonic() >= self._last_poll + interval:
            self._poll()
            self._bring_up_check()

    def _connect(self) -> None:
        try:
            if self.unit is None:
                self.unit = (self._unit_factory or open_unit)(self.config)
            if not self.unit.health().connected:
                self.unit.open()
            lim = self.unit.limits()
            self._resolution = self.unit.resolution()
            self._speed_range = self.unit.speed_range()
            self._limits = guard.narrow_limits(lim, self.config.limits)
        except (PanTiltError, ImportError, OSError) as e:   # a protocol package that fails to import, a bad port
            if not isinstance(e, PanTiltError):
                e = UnavailableError(f"head {self.id}: the {self.config.protocol} driver can't be used: {e}")
            self._unit_ready = False
            self._next_open = time.monotonic() + self._open_backoff
            self._open_backoff = min(self._open_backoff * 2, OPEN_BACKOFF_S[1])
            self._set_state(connected=False, position_source="unknown", error=str(e))
            self._tried.set()
            return
        self._unit_ready = True
        self._open_backoff = OPEN_BACKOFF_S[0]
        self._poll()
        self._bring_up_check()
        self._tried.set()

    def _execute(self, cmd: _Cmd) -> None:
        if cmd.future.done():   # superseded while we were picking it up
            return
        if not cmd.future.set_running_or_notify_cancel():
            return
        t0 = time.perf_counter()
        try:
            self.check_lease(cmd.owner)
            self._cmd_epoch = cmd.epoch
            if cmd.moves:
                self._check_not_halted()
            if cmd.unless_moved is not None and cmd.unless_moved != self._moves_sent:
                # another move was taken off the queue before this one and went out: it is the newer
                raise Superseded("a newer move came from elsewhere")
            if not self._unit_ready:
                self._connect()
                if not self._unit_ready:
                    raise UnavailableError(f"head {self.id} is not connected ({self.state().error})")
            result = getattr(self, f"_do_{cmd.kind}")(*cmd.args)
        except BaseException as e:
            if isinstance(e, PanTiltError):
                self._count_error(cmd.kind, e)
                if isinstance(e, (UnavailableError, CommandTimeout)):
                    self._fault(e)
            else:
                log.exception("head %s: %s failed", self.id, cmd.kind)
            cmd.future.set_exception(e)
            return
        finally:
            self._observe(cmd.kind, t0)
        cmd.future.set_result(result)

    def _check_not_halted(self) -> None:
        """Just before a move goes on the wire: refuse it when a halt came after it was queued."""
        if self._cmd_epoch != self._halts:
            raise Superseded("cancelled by a halt")

    def _wire(self):
        """The unit's port, held from the last halt check until the move is on the wire.

        ``halt`` counts itself before it takes the port (with priority), so a halt either comes before
        the check (the move is refused) or after the move is sent (and stops it); without holding the
        port, one landing between the check and the send went out first and the move after it.
        """
        return self.unit.exchange()

    def _ensure_position(self, max_age_s: float | None = None) -> tuple[int, int]:
        """The position, re-read from the unit when a fault left it unknown (or it is older than ``max_age_s``)."""
        s = self.state()
        stale = max_age_s is not None and time.monotonic() - self._last_poll >= max_age_s
        if not s.position_known or stale:
            p, t = self.unit.position()
            self._set_state(pan_steps=p, tilt_steps=t, position_source=position_source(self.unit), connected=True,
                            error=None)
            return p, t
        return s.pan_steps, s.tilt_steps

    def check_target(self, pan, tilt) -> None:
        """LimitError for a position target outside the head's limits (the unit's within the configured)."""
        guard.check_target(self._limits, pan, tilt)

    def _stop_omitted_axes(self, pan, tilt) -> None:
        """Before a position move that leaves an axis out while a continuous move runs: stop it first.

        The position move ends the continuous one and its dead-man, and the omitted axis stays;
        but Pelco-D's position command for one axis leaves a speed move on the other running, which
        would then spin on, watched by nothing, to the hard stop.
        """
        if self._deadline is None or (pan is not None and tilt is not None):
            return
        self.unit.halt()
        self._deadline = None
        self._set_state(velocity=False)

    def _send_position_move(self, kind: str, pan, tilt, approach: guard.Approach | None = None) -> None:
        via = None if approach is None else approach.via
        with self._wire():
            self._check_not_halted()
            self._stop_omitted_axes(pan, tilt)
            self.unit.move_to(*(via or (pan, tilt)))
            # before a halt waiting for the port ends it
            self._started(kind, pan, tilt, via=via, rising=None if approach is None else approach.rising)

    def _do_move_to(self, pan, tilt):
        self.check_target(pan, tilt)
        if position_source(self.unit) != "unknown":   # a silent unit's first absolute move is what makes it known
            self._ensure_position()
        self._send_position_move("absolute", pan, tilt)
        return {"pan_steps": pan, "tilt_steps": tilt}

    def _do_approach_to(self, pan, tilt):
        """A position move that finishes from below on each axis (:func:`guard.approach_waypoint`): first to
        the waypoint, then, once a poll sees the head there at rest, to the target (``_finish_approach``)."""
        self.check_target(pan, tilt)
        here = None
        if position_source(self.unit) != "unknown":
            here = self._ensure_position()
        plan = guard.approach_waypoint(here, (pan, tilt), self.config.approach_steps, self._limits, self._rising)
        self._send_position_move("absolute", pan, tilt, plan)
        return {"pan_steps": pan, "tilt_steps": tilt, **plan.as_dict()}

    def _do_move_by(self, dpan, dtilt):
        # sent as the absolute target it means: checked against the limits, and safe to retry
        if position_source(self.unit) == "unknown":
            raise UnavailableError(f"head {self.id}'s position is unknown (a unit that never answers, before its "
                                   "first absolute move): move it to a position first")
        p, t = self.unit.position()
        self._set_state(pan_steps=p, tilt_steps=t, position_source=position_source(self.unit))
        src = self._move["target"] if self._move and self._move.get("target") else (p, t)
        pan = None if not dpan else int(src[0] if src[0] is not None else p) + int(dpan)
        tilt = None if not dtilt else int(src[1] if src[1] is not None else t) + int(dtilt)
        self.check_target(pan, tilt)
        if pan is None and tilt is None:   # nothing to do: the head goes on to where it was going
            return {"pan_steps": p if src[0] is None else src[0], "tilt_steps": t if src[1] is None else src[1]}
        self._send_position_move("relative", pan, tilt)
        return {"pan_steps": p if pan is None else pan, "tilt_steps": t if tilt is None else tilt}

    def _do_velocity(self, pan_sps, tilt_sps, timeout_s):
        if pan_sps == 0 and tilt_sps == 0:
            self.unit.halt()
            self._deadline = None
            self._end_move("move_completed", "stop")
            return {"stopped": True}
        p, t = self._ensure_position(max_age_s=0.25)   # the stop distance covers a poll's lag, not more
        guard.check_velocity(self._limits, self._resolution, pan_sps, tilt_sps, p, t, self.stop_lag())
        with self._wire():
            self._check_not_halted()
            self.unit.velocity(pan_sps, tilt_sps)
            # all before a halt waiting for the port clears the dead-man and ends the move
            self._deadline = time.monotonic() + float(timeout_s)
            if self._move is None or self._move["kind"] != "velocity":
                self._started("velocity", None, None, velocity=(pan_sps, tilt_sps))
            else:
                self._move["velocity"] = (pan_sps, tilt_sps)
                self._moves_sent += 1
            self._set_state(velocity=True)
            return {"stopped": False, "move_seq": self._moves_sent}

    def _do_speed(self, pan_sps, tilt_sps):
        try:
            self.unit.set_speed(pan_sps, tilt_sps)
        except ProtocolError as e:
            if self.unit.health().connected and not isinstance(e, CommandTimeout):
                raise Unsupported(f"head {self.id} ({self.config.protocol}) refused the speed: {e}") from None
            raise
        return {}

    def _do_call(self, name, *args):
        if name not in PROXY_METHODS:
            raise ConfigError(f"unit method {name!r} is not available through the worker", "method")
        if name == "move_to":
            self.check_target(*args)
        with self._wire() if name in MOVE_CALLS else contextlib.nullcontext():
            if name in MOVE_CALLS:
                self._check_not_halted()
            if name == "move_to":
                self._stop_omitted_axes(*args)
            result = getattr(self.unit, name)(*args)
            if name in ("move_to", "move_by", "velocity"):
                self._started("call", *(args if name == "move_to" else (None, None)))
        if name == "position":
            self._set_state(pan_steps=result[0], tilt_steps=result[1], position_source=position_source(self.unit),
                            connected=True)
        return result


def _fail(fut: concurrent.futures.Future, e: Exception) -> None:
    if not fut.done():
        try:
            fut.set_exception(e)
        except concurrent.futures.InvalidStateError:
            pass
