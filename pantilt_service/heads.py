"""Heads behind the service: one worker thread per head, events, leases, calibration runs.

Each :class:`HeadWorker` owns its unit (``drivers.registry.open_unit``) and
camera. Commands from any number of clients go through its queue, one at a
time on the wire; a newer move replaces a pending one (ONVIF semantics);
``halt`` empties the pending moves and goes straight to ``unit.halt()``,
which takes the transport's priority lock, so it never waits behind the queue.
The worker polls the unit in the background (fast while moving, slow when
idle) and serves the state from memory. A continuous (velocity) move carries
a dead-man deadline that the worker enforces: a lost client never leaves a
head spinning. It is also stopped, from 20 Hz polls, while it can still stop
inside the head's limits (the unit's intersected with the configuration's
soft limits), and a continuous move into a limit the head is already at is
refused (``LimitError``, HTTP 422): Pelco-D speed moves otherwise run to the
unit's hard stops. The stop is conservative (see ``_stop_distance``): a head
stops short of the limit, by about lag * speed + speed^2 / (2 * 100 deg/s^2).

A calibration run leases its head: other owners' moves get :class:`BusyError`
(HTTP 409) while halt always works. Runs execute H6's
``pantilt_service.calibration_run.run_calibration`` in a background thread
through a :class:`LeasedUnit` proxy that routes every call through the worker.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import concurrent.futures
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from calibration.errors import CalibrationError, ConfigError, PanTiltError
from calibration.result import jsonable
from drivers.errors import CommandTimeout, LimitError, ProtocolError, UnavailableError
from drivers.unit import PanTiltUnit

from .config import Config, HeadConfig
from .core.errors import BusyError, CalibrationCancelled, NoCalibration, NotFound, Superseded, Unsupported
from .store import Store, now_iso

log = logging.getLogger("pantilt.heads")

POLL_MOVING_S = 0.12     # ~8 Hz while moving
POLL_VELOCITY_S = 0.05   # 20 Hz while a continuous move runs: it is stopped before a limit from these reads
#: Deceleration assumed when stopping a continuous move before a limit: low on purpose (a unit
#: that stops faster stops short of the limit, never past it). Pelco-D can't report its own.
STOP_DECEL_RAD_S2 = math.radians(100.0)
POLL_IDLE_S = 0.6        # ~1.7 Hz idle
OPEN_BACKOFF_S = (0.5, 10.0)
COMMAND_WAIT_S = 10.0    # how long a caller waits for its command to reach the wire


# -- events ------------------------------------------------------------------------------------

class EventBus:
    """Fan-out of event dicts from any thread to asyncio subscribers (SSE) and sync listeners.

    Every event gets an ``event_id``, increasing (a run's own ``seq`` stays its own), and the last ``keep`` are kept, so a client that
    reconnects (SSE ``Last-Event-ID``) gets what it missed. Numbers start from the boot time in
    milliseconds: a client whose last number is from before a restart is told of the gap.
    """

    def __init__(self, maxsize: int = 1000, keep: int = 1000):
        self._subs: set[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = set()
        self._listeners: list[Callable[[dict], None]] = []
        self._lock = threading.Lock()
        self.maxsize = maxsize
        self._seq = int(time.time() * 1000)
        self._recent: collections.deque[dict] = collections.deque(maxlen=keep)

    def subscribe(self, after: int | None = None, last: int = 0) -> "Subscription":
        """A live subscription; its ``backlog`` holds the kept events with ``event_id`` > ``after``
        (or the ``last`` newest), taken under the same lock as publishing, so none is lost or doubled."""
        loop = asyncio.get_running_loop()
        q: asyncio.Queue = asyncio.Queue(self.maxsize)
        with self._lock:
            self._subs.add((loop, q))
            if after is not None:
                backlog = [e for e in self._recent if e["event_id"] > after]
                oldest = self._recent[0]["event_id"] if self._recent else self._seq + 1
                if after + 1 < oldest or after > self._seq:   # fell out of the buffer, or from before a restart
                    backlog.insert(0, {"type": "gap", "after": after, "oldest": oldest, "time": now_iso(),
                                       "detail": "events were missed: re-read the state (GET /heads)"})
            else:
                # history for a log view, marked so that a client doesn't take it for the state now
                backlog = [{**e, "replayed": True} for e in list(self._recent)[-last:]] if last > 0 else []
        return Subscription(self, loop, q, backlog)

    def _unsubscribe(self, loop, q) -> None:
        with self._lock:
            self._subs.discard((loop, q))

    def listen(self, fn: Callable[[dict], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def publish(self, event: dict) -> None:
        event.setdefault("time", now_iso())
        with self._lock:
            self._seq += 1
            event["event_id"] = self._seq
            self._recent.append(event)
            subs, listeners = list(self._subs), list(self._listeners)
        for fn in listeners:
            try:
                fn(event)
            except Exception:   # a listener's bug must not stop the head's worker
                log.exception("event listener failed")
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_offer, q, event)
            except RuntimeError:   # the loop is closed: that subscriber is gone
                self._unsubscribe(loop, q)


def _offer(q: asyncio.Queue, event: dict) -> None:
    try:
        q.put_nowait(event)
    except asyncio.QueueFull:   # a slow client loses events rather than stalling everyone
        pass


class Subscription:
    def __init__(self, bus: EventBus, loop, q: asyncio.Queue, backlog: list[dict] | None = None):
        self.bus, self.loop, self.queue = bus, loop, q
        self.backlog = backlog or []

    async def get(self, timeout: float | None = None) -> dict | None:
        try:
            return await asyncio.wait_for(self.queue.get(), timeout)
        except asyncio.TimeoutError:
            return None

    def close(self) -> None:
        self.bus._unsubscribe(self.loop, self.queue)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# -- state -------------------------------------------------------------------------------------

@dataclass
class HeadState:
    """What the service knows of a head, served from memory."""
    connected: bool = False
    moving: bool = False
    pan_steps: int | None = None
    tilt_steps: int | None = None
    position_source: str = "unknown"     # "unit" (read from it) or "unknown" (after a fault, until re-read)
    error: str | None = None
    time: str = field(default_factory=now_iso)
    velocity: bool = False

    @property
    def move_status(self) -> str:
        if not self.connected or self.position_source != "unit":
            return "UNKNOWN"
        return "MOVING" if self.moving else "IDLE"

    def copy(self) -> "HeadState":
        return HeadState(**self.__dict__)


@dataclass
class _Cmd:
    kind: str
    args: tuple
    owner: str | None
    future: concurrent.futures.Future
    is_move: bool = False
    epoch: int = 0          # the worker's halt count when it was queued

    @property
    def moves(self) -> bool:
        """A command that makes the head move (a halt cancels it if it hasn't reached the wire)."""
        return self.is_move or (self.kind == "call" and bool(self.args) and self.args[0] in _MOVE_CALLS)


class HeadWorker:
    """The one thread that talks to a head's unit; see the module docstring."""

    def __init__(self, config: HeadConfig, bus: EventBus, *, metrics=None,
                 unit_factory: Callable | None = None, camera_factory: Callable | None = None):
        self.config = config
        self.id = config.id
        self.bus = bus
        self.metrics = metrics
        self._unit_factory = unit_factory
        self._camera_factory = camera_factory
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
        self._lease_lock = threading.Lock()
        self._limits = None        # drivers.unit.Limits, intersected with the config's soft limits
        self._resolution = None
        self._move: dict | None = None      # the move in flight: {"kind", "target", "t0", "seen_moving"}
        self._deadline: float | None = None  # dead-man of the velocity move in flight (monotonic)
        self._fast_until = 0.0
        self._last_poll = 0.0
        self._poll_s = 0.05                 # how long a poll takes (smoothed): the reads lag the head by it
        self._seen: tuple[float, int, int] | None = None   # (monotonic, pan, tilt) of the last poll
        self._camera = None
        self._camera_lock = threading.Lock()
        self.commands = 0
        self._halts = 0            # halts so far: a move queued before the latest one is never sent
        self._cmd_epoch = 0        # ... that of the command being executed
        self._moves_sent = 0       # moves put on the wire so far: which one is the newest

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
        with self._camera_lock:
            if self._camera is not None and hasattr(self._camera, "close"):
                try:
                    self._camera.close()
                except Exception:
                    pass

    # -- what clients see ---------------------------------------------------------------------------
    def state(self) -> HeadState:
        with self._state_lock:
            return self._state.copy()

    @property
    def limits(self):
        return self._limits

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

        kinds: move_to(pan, tilt), move_by(dpan, dtilt), velocity(pan_sps, tilt_sps, timeout_s),
        speed(pan_sps, tilt_sps), call(method_name, *args).
        """
        self.check_lease(owner)
        if self._stop.is_set():
            raise UnavailableError(f"head {self.id} is shutting down")
        is_move = kind in ("move_to", "move_by", "velocity")
        cmd = _Cmd(kind, args, owner, concurrent.futures.Future(), is_move)
        with self._cond:
            cmd.epoch = self._halts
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
        self._end_move("move_aborted", reason)
        self._fast_until = time.monotonic() + 2.0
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

    # -- camera ----------------------------------------------------------------------------------
    def snapshot(self) -> np.ndarray:
        if self.config.camera is None:
            # not an outage: there is no such image (404), so don't answer as if a server failed
            raise NotFound(f"head {self.id} has no camera configured (heads.camera)")
        with self._camera_lock:
            if self._camera is None:
                try:
                    factory = self._camera_factory
                    if factory is None:
                        from drivers.camera import open_camera as factory
                    self._camera = factory(self.config.camera)
                except PanTiltError:
                    raise
                except Exception as e:
                    raise UnavailableError(f"head {self.id}: camera {self.config.camera!r} can't be opened: {e}") \
                        from None
            try:
                return self._camera.snapshot()
            except PanTiltError:
                raise
            except Exception as e:
                raise UnavailableError(f"head {self.id}: camera snapshot failed: {e}") from None

    @property
    def camera(self):
        """An object with ``.snapshot()`` that goes through this worker's camera lock."""
        return _CameraProxy(self)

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
        fast = self._move is not None or self._deadline is not None or now < self._fast_until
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

    def _connect(self) -> None:
        try:
            if self.unit is None:
                factory = self._unit_factory
                if factory is None:
                    from drivers.registry import open_unit as factory
                self.unit = factory(self.config)
            if not self.unit.health().connected:
                self.unit.open()
            lim = self.unit.limits()
            self._resolution = self.unit.resolution()
            self._limits = _narrow(lim, self.config.limits)
        except (PanTiltError, ImportError, OSError) as e:
            if not isinstance(e, PanTiltError):
                e = UnavailableError(f"head {self.id}: the {self.config.protocol} driver can't be used: {e}")
            self._unit_ready = False
            self._next_open = time.monotonic() + self._open_backoff
            self._open_backoff = min(self._open_backoff * 2, OPEN_BACKOFF_S[1])
            self._set_state(connected=False, position_source="unknown", error=str(e))
            return
        self._unit_ready = True
        self._open_backoff = OPEN_BACKOFF_S[0]
        self._poll()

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
        if s.position_source != "unit" or s.pan_steps is None or stale:
            p, t = self.unit.position()
            self._set_state(pan_steps=p, tilt_steps=t, position_source="unit", connected=True, error=None)
            return p, t
        return s.pan_steps, s.tilt_steps

    def check_target(self, pan, tilt) -> None:
        lim = self._limits
        if lim is None:
            return
        for axis, v, (lo, hi) in (("pan", pan, lim.pan), ("tilt", tilt, lim.tilt)):
            if v is not None and not lo <= v <= hi:
                raise LimitError(f"{axis} target {v} steps is outside the {axis} limits [{lo}, {hi}]",
                                 axis, v, (lo, hi))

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

    def _send_position_move(self, kind: str, pan, tilt) -> None:
        with self._wire():
            self._check_not_halted()
            self._stop_omitted_axes(pan, tilt)
            self.unit.move_to(pan, tilt)
            self._started(kind, pan, tilt)   # before a halt waiting for the port ends it

    def _do_move_to(self, pan, tilt):
        self.check_target(pan, tilt)
        self._ensure_position()
        self._send_position_move("absolute", pan, tilt)
        return {"pan_steps": pan, "tilt_steps": tilt}

    def _do_move_by(self, dpan, dtilt):
        # sent as the absolute target it means: checked against the limits, and safe to retry
        p, t = self.unit.position()
        self._set_state(pan_steps=p, tilt_steps=t, position_source="unit")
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
        self._check_velocity(pan_sps, tilt_sps, p, t)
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

    # -- continuous moves and the limits ---------------------------------------------------------
    # A unit in velocity mode runs until told otherwise: Pelco-D knows no soft limits at all, and
    # the config's [heads.limits] are narrower than any unit's. So the worker stops a continuous
    # move itself, from its fast polls, while the head is still far enough from the limit to stop
    # before it: position + lag * speed + speed^2 / (2 * decel) must stay inside the limit, where
    # lag is two poll periods (the read is that old when the stop goes out) and decel is the low
    # STOP_DECEL_RAD_S2; the speed is the larger of the one asked for (+20%: Pelco-D's speed bytes
    # are coarse) and the one seen between polls.
    def _stop_distance(self, axis: str, speed: float) -> float:
        """Steps an axis at ``speed`` steps/s may still travel after a poll that saw it, until stopped."""
        speed = abs(speed)
        lag = 2.0 * (POLL_VELOCITY_S + self._poll_s)
        res = getattr(self._resolution, axis, None)
        decel = STOP_DECEL_RAD_S2 / res if res else None
        braking = speed * speed / (2.0 * decel) if decel else speed * lag
        return speed * lag + braking

    def _limit_ahead(self, axis: str, v: float, pos: float, seen_speed: float = 0.0):
        """(bound, distance needed) when a move at ``v`` from ``pos`` can't stop inside the limit, else None."""
        lim = self._limits
        if lim is None or not v:
            return None
        lo, hi = getattr(lim, axis)
        res = getattr(self._resolution, axis, None)
        if res and (hi - lo) * abs(res) >= 0.99 * 2 * math.pi:
            return None     # a full turn (Pelco-D's default pan): positions wrap, there is no limit to run into
        need = self._stop_distance(axis, max(abs(v) * 1.2, seen_speed))
        if v > 0 and pos + need >= hi:
            return hi, need
        if v < 0 and pos - need <= lo:
            return lo, need
        return None

    def _check_velocity(self, pan_sps, tilt_sps, p, t) -> None:
        """Refuse a continuous move that points into a limit the head is at (or can't stop before)."""
        for axis, v, pos in (("pan", pan_sps, p), ("tilt", tilt_sps, t)):
            hit = self._limit_ahead(axis, v, pos)
            if hit is not None:
                bound, need = hit
                lo_hi = getattr(self._limits, axis)
                side = "upper" if v > 0 else "lower"
                raise LimitError(f"{axis} velocity {v:+g} steps/s points into the {side} {axis} limit {bound} "
                                 f"(limits [{lo_hi[0]}, {lo_hi[1]}]): the head is at {pos} steps and needs "
                                 f"{need:.0f} steps to stop at that speed; turn the other way or go slower",
                                 axis, v, tuple(lo_hi))

    def _guard_limits(self, p: int, t: int, speeds: tuple[float, float]) -> None:
        """During a continuous move: stop each axis that could no longer stop inside its limit."""
        m = self._move
        if m is None or m["kind"] != "velocity" or self._deadline is None or not m.get("velocity"):
            return
        v = list(m["velocity"])
        stop = [self._limit_ahead(axis, v[i], (p, t)[i], speeds[i]) is not None for i, axis in enumerate(AXES)]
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

    def _do_speed(self, pan_sps, tilt_sps):
        try:
            self.unit.set_speed(pan_sps, tilt_sps)
        except ProtocolError as e:
            if self.unit.health().connected and not isinstance(e, CommandTimeout):
                raise Unsupported(f"head {self.id} ({self.config.protocol}) refused the speed: {e}") from None
            raise
        return {}

    def _do_call(self, name, *args):
        if name not in _PROXY_METHODS:
            raise ConfigError(f"unit method {name!r} is not available through the worker", "method")
        if name == "move_to":
            self.check_target(*args)
        with self._wire() if name in _MOVE_CALLS else contextlib.nullcontext():
            if name in _MOVE_CALLS:
                self._check_not_halted()
            if name == "move_to":
                self._stop_omitted_axes(*args)
            result = getattr(self.unit, name)(*args)
            if name in ("move_to", "move_by", "velocity"):
                self._started("call", *(args if name == "move_to" else (None, None)))
        if name == "position":
            self._set_state(pan_steps=result[0], tilt_steps=result[1], position_source="unit", connected=True)
        return result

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
    def _started(self, kind, pan, tilt, velocity=None) -> None:
        self._moves_sent += 1
        if self._move is not None:
            self._end_move("move_aborted", "superseded")
        if kind != "velocity" and self._deadline is not None:
            self._deadline = None   # a position move ends the continuous one
        self._move = {"kind": kind, "target": (pan, tilt), "t0": time.monotonic(), "seen_moving": False,
                      "velocity": velocity}
        self._set_state(moving=True)
        ev = {"type": "move_started", "head": self.id, "kind": kind}
        if kind == "velocity":
            ev["velocity_steps_s"] = list(velocity)
        else:
            ev["target_steps"] = [pan, tilt]
        self.bus.publish(ev)

    def _end_move(self, kind: str, reason: str) -> None:
        m, self._move = self._move, None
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
        self._last_poll = time.monotonic()
        t0 = time.perf_counter()
        try:
            # one round of reads: when it says stopped, its position is the final one
            moving, (p, t) = self.unit.motion()
            moving = bool(moving)
        except PanTiltError as e:
            self._count_error("poll", e)
            self._fault(e)
            return
        finally:
            self._observe("poll", t0)
        now = time.monotonic()
        self._poll_s = 0.7 * self._poll_s + 0.3 * (time.perf_counter() - t0)
        seen, self._seen = self._seen, (now, p, t)
        speeds = (0.0, 0.0)
        if seen is not None and now - seen[0] > 1e-3:
            speeds = (abs(p - seen[1]) / (now - seen[0]), abs(t - seen[2]) / (now - seen[0]))
        self._guard_limits(p, t, speeds)
        was = self.state()
        self._set_state(connected=True, pan_steps=p, tilt_steps=t, moving=moving, position_source="unit",
                        error=None, velocity=self._deadline is not None)
        if not was.connected or was.position_source != "unit":
            self.bus.publish({"type": "link_up", "head": self.id})
        if self.metrics is not None and self.unit is not None:
            self.metrics.reconnects.labels(self.id).set(self.unit.health().reconnects)
        m = self._move
        if m is not None:
            if moving:
                m["seen_moving"] = True
            elif m["kind"] != "velocity":
                target = m["target"]
                at_target = all(v is None or v == q for v, q in zip(target, (p, t)))
                if at_target or m["seen_moving"] or time.monotonic() - m["t0"] > 1.0:
                    self._end_move("move_completed", "arrived" if at_target else "stopped")
            elif m["seen_moving"] and self._deadline is None:
                self._end_move("move_completed", "stopped")
        if (p, t, moving) != (was.pan_steps, was.tilt_steps, was.moving) or not was.connected:
            self._publish_state()

    def _fault(self, e: Exception) -> None:
        was = self.state()
        self._set_state(connected=False if isinstance(e, (UnavailableError, CommandTimeout)) else was.connected,
                        position_source="unknown", error=str(e))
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


AXES = ("pan", "tilt")
_MOVE_CALLS = frozenset({"move_to", "move_by", "velocity"})
_PROXY_METHODS = frozenset({"position", "move_to", "move_by", "velocity", "halt", "set_speed", "set_acceleration",
                            "is_moving", "limits", "resolution", "health"})


def _fail(fut: concurrent.futures.Future, e: Exception) -> None:
    if not fut.done():
        try:
            fut.set_exception(e)
        except concurrent.futures.InvalidStateError:
            pass


def _narrow(lim, soft):
    """The unit's limits intersected with the configuration's soft limits."""
    if soft is None:
        return lim
    from drivers.unit import Limits

    def cut(unit_lim, cfg):
        if cfg is None:
            return tuple(unit_lim)
        return (max(unit_lim[0], cfg[0]), min(unit_lim[1], cfg[1]))
    return Limits(cut(lim.pan, soft.pan_steps), cut(lim.tilt, soft.tilt_steps))


class _CameraProxy:
    def __init__(self, worker: HeadWorker):
        self._w = worker

    def snapshot(self) -> np.ndarray:
        return self._w.snapshot()


class LeasedUnit:
    """A ``PanTiltUnit``-shaped proxy whose calls go through a head's worker under a lease.

    What a calibration run drives: every command is queued behind (and
    serialised with) the worker's own polling, and carries the run's lease.
    """

    protocol = "proxy"

    def __init__(self, worker: HeadWorker, owner: str, cancel: threading.Event | None = None):
        self._w, self._owner, self._cancel = worker, owner, cancel
        self._halts = worker._halts   # the worker's halt count when the run's last move was sent

    def _call(self, name, *args):
        if self._cancel is not None and self._cancel.is_set() and name not in ("halt",):
            raise CalibrationCancelled("the run was cancelled")
        return self._w.run("call", name, *args, owner=self._owner)

    def open(self):
        pass

    def close(self):
        pass

    def limits(self):
        return self._w.limits if self._w.limits is not None else self._call("limits")

    def resolution(self):
        return self._w.resolution if self._w.resolution is not None else self._call("resolution")

    def health(self):
        return self._w.unit.health()

    @property
    def frames(self):
        return self._w.unit.frames

    def position(self):
        return self._call("position")

    def move_to(self, pan=None, tilt=None):
        self._halts = self._w._halts
        return self._call("move_to", pan, tilt)

    def move_by(self, pan=0, tilt=0):
        self._halts = self._w._halts
        return self._call("move_by", pan, tilt)

    def wait(self, *args, **kwargs):
        """``PanTiltUnit.wait``; a halt (``POST /halt``) that stopped the move meanwhile ends the run."""
        pos = PanTiltUnit.wait(self, *args, **kwargs)
        if self._w._halts != self._halts and not (self._cancel is not None and self._cancel.is_set()):
            raise CalibrationError(f"the head was halted (POST /heads/{self._w.id}/halt) during the run's move, at "
                                   f"({pos[0]}, {pos[1]}) steps: the run stops there; start a new one")
        return pos

    def velocity(self, pan=0.0, tilt=0.0):
        return self._call("velocity", pan, tilt)

    def halt(self):
        return self._w.halt("run")

    def set_speed(self, pan=None, tilt=None):
        return self._call("set_speed", pan, tilt)

    def set_acceleration(self, pan=None, tilt=None):
        return self._call("set_acceleration", pan, tilt)

    def is_moving(self):
        return self._call("is_moving")

    # the device API's own polling and conversions work on any object with its methods
    move_to_angles = PanTiltUnit.move_to_angles
    position_angles = PanTiltUnit.position_angles


# -- the whole service's heads and runs -------------------------------------------------------------

class Service:
    """Heads, runs, store and events for one app."""

    def __init__(self, config: Config, store: Store, *, metrics=None, unit_factory=None, camera_factory=None):
        self.config = config
        self.store = store
        self.metrics = metrics
        self.bus = EventBus()
        self.workers: dict[str, HeadWorker] = {
            h.id: HeadWorker(h, self.bus, metrics=metrics, unit_factory=unit_factory, camera_factory=camera_factory)
            for h in config.heads}
        self.runs: dict[str, "RunJob"] = {}
        self._runs_lock = threading.Lock()
        self._active: dict[str, dict | None] = {}
        self._models: dict[str, Any] = {}

    def start(self) -> None:
        for w in self.workers.values():
            w.start()

    def stop(self) -> None:
        for job in list(self.runs.values()):
            job.shutdown = True     # recorded as interrupted, as a crash would leave it
            job.cancel.set()
        for job in list(self.runs.values()):
            if job.thread is not None:
                job.thread.join(5.0)
        for w in self.workers.values():
            w.stop()

    def worker(self, head_id: str) -> HeadWorker:
        try:
            return self.workers[head_id]
        except KeyError:
            known = ", ".join(self.workers) or "none"
            raise NotFound(f"no head {head_id!r} (known: {known})") from None

    # -- calibrations -----------------------------------------------------------------------------
    def active_calibration(self, head_id: str) -> dict | None:
        """The head's active calibration row ({"id", "result", ...}), cached in memory."""
        if head_id not in self._active:
            self._active[head_id] = self.store.active_calibration(head_id)
        return self._active[head_id]

    def activate(self, head_id: str, cid: str) -> dict:
        row = self.store.activate_calibration(head_id, cid)
        self._active[head_id] = row
        self._models.pop(head_id, None)
        self.bus.publish({"type": "calibration", "head": head_id, "event": "activated", "calibration": cid})
        return row

    def store_calibration(self, head_id: str, result: dict, *, source: str, activate: bool) -> str:
        cid = self.store.add_calibration(head_id, result, source=source, activate=activate)
        if activate:
            self._active.pop(head_id, None)
            self._models.pop(head_id, None)
            self.bus.publish({"type": "calibration", "head": head_id, "event": "activated", "calibration": cid})
        return cid

    def model(self, head_id: str):
        """The active calibration's ``HeadModel``; None without one."""
        row = self.active_calibration(head_id)
        if row is None:
            return None
        # cached with the calibration's id, so an activation racing this read can't leave a stale model
        cached = self._models.get(head_id)
        if cached is None or cached[0] != row["id"]:
            from calibration.result import model_from_result
            cached = self._models[head_id] = (row["id"], model_from_result(row["result"]))
        return cached[1]

    def scales(self, head_id: str) -> tuple[tuple[float, float], tuple[float, float], str]:
        """((pan_scale, pan_offset), (tilt_scale, tilt_offset)) radians, and where they come from."""
        row = self.active_calibration(head_id)
        if row is not None:
            r = row["result"]
            try:
                return ((float(r["pan"]["scale"]), float(r["pan"].get("offset", 0.0))),
                        (float(r["tilt"]["scale"]), float(r["tilt"].get("offset", 0.0))), "calibration")
            except (KeyError, TypeError, ValueError):
                pass
        res = self.worker(head_id).resolution
        if res is None:
            return (None, 0.0), (None, 0.0), "none"
        return (res.pan, 0.0), (res.tilt, 0.0), "nominal"

    # -- runs ---------------------------------------------------------------------------------------
    def start_run(self, head_id: str, params: dict, who: str, plan, *, activate: bool,
                  intrinsics: tuple[str, dict] | None = None, settle_s: float | None = None,
                  min_corners: int | None = None) -> str:
        """Start a run; ``intrinsics`` is (calibration id, its result) whose K and distortion the run keeps."""
        w = self.worker(head_id)
        with self._runs_lock:
            for job in self.runs.values():
                if job.head == head_id and job.thread is not None and job.thread.is_alive():
                    raise BusyError(f"head {head_id} already has calibration run {job.id} going")
            if w.leased_by is not None:
                raise BusyError(f"head {head_id} is in use by {w.leased_by}")
            if not w.state().connected:
                raise UnavailableError(f"head {head_id} is not connected ({w.state().error})")
            rid = self.store.create_run(head_id, params, who)
            w.lease(rid)
            job = RunJob(self, rid, head_id, plan, activate, intrinsics, settle_s=settle_s, min_corners=min_corners)
            self.runs[rid] = job
        job.start()
        return rid

    def cancel_run(self, rid: str) -> dict:
        run = self.store.get_run(rid)
        job = self.runs.get(rid)
        if job is None or run["state"] not in ("queued", "running"):
            raise BusyError(f"run {rid} is {run['state']}; only a queued or running run can be cancelled")
        job.cancel.set()
        try:
            self.worker(job.head).halt("cancel")
        except PanTiltError:
            pass
        return run


class RunJob:
    """One calibration run in a background thread."""

    def __init__(self, service: Service, rid: str, head: str, plan, activate: bool,
                 intrinsics: tuple[str, dict] | None = None, *, settle_s: float | None = None,
                 min_corners: int | None = None):
        self.service, self.id, self.head, self.plan, self.activate = service, rid, head, plan, activate
        self.intrinsics = intrinsics   # (calibration id, its result): keep its K and distortion
        self.options = {k: v for k, v in (("settle_s", settle_s), ("min_corners", min_corners)) if v is not None}
        self.cancel = threading.Event()
        self.shutdown = False
        self.thread: threading.Thread | None = None
        self.progress = 0.0

    def start(self) -> None:
        self.thread = threading.Thread(target=self._run, name=f"run-{self.id}", daemon=True)
        self.thread.start()

    def _emit(self, event: dict) -> None:
        store = self.service.store
        seq = store.add_run_event(self.id, event)
        if "progress" in event and isinstance(event["progress"], (int, float)):
            self.progress = float(event["progress"])
            store.update_run(self.id, progress=self.progress)
        self.service.bus.publish({"type": "calibration", "head": self.head, "run": self.id, "seq": seq,
                                  "event": event})

    def on_event(self, event: dict) -> None:
        clean = jsonable({k: v for k, v in event.items() if k not in ("image", "detection")})
        if event.get("type") == "station" and event.get("image") is not None:
            try:
                jpeg = station_thumbnail(event["image"], event.get("detection"), self.service.worker(self.head)
                                         .config.board)
                self.service.store.put_station_image(self.id, int(event.get("index", 0)), jpeg)
                clean["image_url"] = f"/api/v1/calibrations/{self.id}/stations/{int(event.get('index', 0))}/image"
            except Exception:
                log.exception("run %s: station thumbnail failed", self.id)
        self._emit(clean)

    def _run(self) -> None:
        svc, store = self.service, self.service.store
        w = svc.worker(self.head)
        store.update_run(self.id, state="running")
        self._emit({"type": "started", "progress": 0.0})
        try:
            from pantilt_service.calibration_run import run_calibration
            unit = LeasedUnit(w, self.id, self.cancel)
            result = run_calibration(unit, w.camera, w.config.board, self.plan, head_id=self.head,
                                     intrinsics=None if self.intrinsics is None else self.intrinsics[1],
                                     on_event=self.on_event, cancel=self.cancel, soft_limits=w.config.limits,
                                     **self.options)
            if self.cancel.is_set():
                raise CalibrationCancelled("cancelled")
            result = jsonable(result)
            if self.intrinsics is not None:   # where K and dist came from (spec section 4: an extra field)
                result["intrinsics_from"] = self.intrinsics[0]
            result.setdefault("head", self.head)
            cid = svc.store_calibration(self.head, result, source=self.id, activate=self.activate)
            store.update_run(self.id, state="succeeded", progress=1.0, calibration=cid)
            self._emit({"type": "finished", "state": "succeeded", "progress": 1.0, "calibration": cid,
                        "activated": self.activate})
        except BaseException as e:
            cancelled = self.cancel.is_set() or isinstance(e, CalibrationCancelled)
            if not cancelled and not isinstance(e, PanTiltError):
                log.exception("run %s failed", self.id)
            state = "interrupted" if self.shutdown else "cancelled" if cancelled else "failed"
            msg = ("the service stopped during the run" if self.shutdown else "cancelled" if cancelled
                   else (str(e) or type(e).__name__))
            store.update_run(self.id, state=state, error=msg)
            self._emit({"type": "finished", "state": state, "error": msg})
        finally:
            w.release(self.id)


def station_thumbnail(image: np.ndarray, detection, board, max_width: int = 640) -> bytes:
    """A JPEG of a station's image with its detection drawn (``calibration.board.draw_detection``)."""
    import cv2
    img = image
    if detection is not None:
        try:
            from calibration.board import draw_detection
            img = draw_detection(image, detection)
        except (ImportError, TypeError):
            img = image
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    if w > max_width:
        img = cv2.resize(img, (max_width, round(h * max_width / w)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise CalibrationError("could not encode the station image")
    return buf.tobytes()
