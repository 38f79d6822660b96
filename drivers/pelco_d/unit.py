"""A Pelco-D head as a :class:`~drivers.unit.PanTiltUnit`, over a :class:`~drivers.transport.Transport`.

Steps are hundredths of a degree (36 arc-seconds), the unit of Pelco-D's
absolute position commands 0x4B/0x4D and queries 0x51/0x53. Pan is signed
steps in the configured limits (the wire's 0..35999 is read back as the
value inside them); tilt follows ``tilt_convention`` (see
:mod:`drivers.pelco_d.codec`). Steps keep the sense of the speed commands
(+ is right and up); a unit that counts an axis the other way is told with
``pan_direction`` / ``tilt_direction`` = -1 (:mod:`drivers.pelco_d.options`).

What Pelco-D can't do, and what this driver does instead:

- **Limits** can't be read from the unit: they come from ``limits`` (default
  pan [-18000, 17999], a full turn; tilt [-9000, 9000]). Every absolute and
  relative target is checked against them before anything is sent. Speed moves
  run until the unit's own hard stops.
- **Speed for position moves and acceleration** can't be set: ``set_speed`` and
  ``set_acceleration`` raise ``ProtocolError``; the unit moves at its own rate.
- **Speed moves** take a speed byte: ``velocity`` sends the byte nearest the
  requested steps/s on the codec's linear curve (``max_speed`` steps/s = 0x40,
  turbo, pan only; tilt tops out at 0x3F). ``max_speed`` defaults to 10000
  steps/s (100 deg/s); give the head's real top speed.
- **Relative moves** are a position query and then an absolute command; the
  absolute command of a relative move is never resent on a missing reply.
  Queries, absolute moves, speed moves and stop are idempotent and retried.
- **Silent units** (TX-only RS-485, many cameras): ``replies=False`` (or
  ``"none"``) sends everything without waiting for an answer, and the position
  is *estimated* from the commands sent (:mod:`drivers.pelco_d.estimate`, with
  ``max_speed`` and ``acceleration``): ``position_source`` says "estimated"
  (or "unknown" before an axis's first absolute move, when ``position`` refuses);
  ``wait`` sleeps out the estimated move, and times out as any wait does.
  ``"extended-only"`` is for units that answer queries but not commands; the
  default ``"general"`` (``True``) expects the 4-byte general reply to every command.
- **Motion state** isn't reported: ``is_moving`` compares successive position
  queries with the last command (target reached, or no progress for
  ``stall_s``); a silent unit's comes from the estimate.
- **Alarms**: a nonzero alarm byte in a general reply (our simulator sets 0x01
  when it refuses a position beyond its limits; on real units it is the alarm
  inputs) is kept in ``health().extra["alarm"]``, not raised.

Extras beyond ``PanTiltUnit``: ``set_preset``, ``clear_preset``, ``goto_preset``
(the unit's own presets, 1..255).

Several units with different addresses may share one transport (RS-485
multi-drop, :func:`drivers.transport.shared_transport`): each command holds
``transport.exchange()`` for its whole request/reply, and replies from other
addresses are skipped by the decoder.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import threading
import time
from calibration.errors import reject_unknown_keys

from ..errors import CommandTimeout, ConfigError, LimitError, ProtocolError, UnavailableError
from ..unit import FrameLog, Health, Limits, PanTiltUnit, Resolution, whole_steps
from . import codec as c
from . import options as o
from .estimate import Estimate

_OPTIONS = {"tilt_offset", "pan_direction", "tilt_direction", "replies", "acceleration", "retries", "timeout",
            "stall_s"}


class PelcoDUnit(PanTiltUnit):
    """A Pelco-D receiver at ``address`` on ``transport`` (see the module docstring).

    Parameters
    ----------
    transport : drivers.transport.Transport
        The port (possibly shared with other addresses on the same bus).
    address : int
        1..255, the unit's DIP-switch address.
    tilt_convention : {"wrap", "offset"} or AxisConvention
        How signed tilt appears on the wire; ``tilt_offset`` (default 9000) for "offset".
    pan_direction, tilt_direction : {1, -1}
        -1 for a unit that counts that axis the other way (its wire value is that of -steps).
    limits : Limits or {"pan": [lo, hi], "tilt": [lo, hi]}, optional
        Position limits in steps (Pelco-D can't report them).
    max_speed : float, optional
        The head's top speed in steps/s, which speed byte 0x40 means (default 10000).
    acceleration : float, optional
        The head's acceleration in steps/s^2 (only a silent unit's estimate uses it).
    replies : bool or {"general", "extended-only", "none"}
        What the unit answers (True: "general", False: "none").
    retries : int
        Extra attempts for idempotent commands and queries (default 2).
    timeout : float, optional
        Seconds to wait for a reply (default: the transport's timeout).
    stall_s : float
        How long a position may stay unchanged before a move counts as ended (default 0.3).
    """

    protocol = "pelco-d"
    CONFIG_OPTIONS = o.CONFIG_KEYS

    @classmethod
    def _config_kwargs(cls, table: dict) -> dict:
        o.behaviour(**{k: v for k, v in table.items() if k in o.UNIT_KEYS})      # refuse bad values now
        for key, what in (("max_speed", "steps/s"), ("acceleration", "steps/s^2")):
            if key in table:
                o.positive(table[key], key, what)
        return dict(table)

    def __init__(self, transport, *, address: int = 1, tilt_convention="wrap", limits=None,
                 max_speed: float | None = None, **options):
        reject_unknown_keys(options, _OPTIONS | {"address", "tilt_convention", "limits", "max_speed"}, "")
        if isinstance(address, bool) or not isinstance(address, int) or not 1 <= address <= 255:
            raise ConfigError(f"Pelco-D address must be 1..255, not {address!r}", "address")
        ways = o.behaviour(tilt_convention, options.get("tilt_offset"), options.get("pan_direction", 1),
                           options.get("tilt_direction", 1), options.get("replies", "general"))
        self._pan, self._tilt, self.replies = ways.pan, ways.tilt, ways.replies
        self.transport = transport
        self.address = address
        self._limits = o.limits_from(limits, self._tilt)
        self.max_speed = o.positive(o.DEFAULT_MAX_SPEED if max_speed is None else max_speed, "max_speed",
                                    "steps/s")
        accel = options.get("acceleration")
        self.acceleration = None if accel is None else o.positive(accel, "acceleration", "steps/s^2")
        self.retries = options.get("retries", 2)
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            raise ConfigError(f"retries must be a whole number >= 0, not {self.retries!r}", "retries")
        self.timeout = options.get("timeout")
        if self.timeout is not None and (not isinstance(self.timeout, (int, float)) or not self.timeout > 0):
            raise ConfigError(f"timeout must be a positive number of seconds, not {self.timeout!r}", "timeout")
        self.stall_s = float(options.get("stall_s", 0.3))
        self._opened = False
        self._stale = True               # position must be (re)read before the next command
        self._reconnects_seen = transport.reconnects
        self._state = threading.RLock()
        self._pos: tuple[int, int] | None = None       # last position the unit reported
        self._pos_t = 0.0
        self._last_change = 0.0
        self._target: list[int | None] | None = None   # absolute target in progress, per axis
        self._velocity = (0.0, 0.0)
        self._free_move = False          # a move to a target only the unit knows (go to preset)
        self._cmd_t = 0.0
        self._est = Estimate(self._limits, self.max_speed, self.acceleration)    # a silent unit's position
        self._health = Health(connected=False, extra={
            "address": address, "replies": self.replies, "tilt_convention": self._tilt.kind,
            "tilt_offset": self._tilt.offset if self._tilt.kind == "offset" else None,
            "pan_direction": self._pan.direction, "tilt_direction": self._tilt.direction, "alarm": 0})

    def __repr__(self) -> str:
        return f"PelcoDUnit({self.transport!r}, address={self.address})"

    # -- link ----------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port and, unless the unit is silent, read its position (``CommandTimeout`` if it never answers)."""
        if not self._opened:
            self.transport.open()
            self._opened = True
        self._stale = True
        if self.replies != "none":
            try:
                self.position()
            except (CommandTimeout, UnavailableError) as e:
                self.close()
                hint = " (if it never answers, configure replies = false)" \
                    if isinstance(e, CommandTimeout) else ""
                raise type(e)(f"Pelco-D unit at address {self.address} on {self.transport.url}: {e}{hint}") from e

    def close(self) -> None:
        if self._opened:
            self._opened = False
            self.transport.close()

    def health(self) -> Health:
        h = self._health
        h.connected = bool(self._opened and self.transport.connected)
        h.reconnects = self.transport.reconnects
        return dataclasses.replace(h, extra={**h.extra, "position_source": self.position_source})

    @property
    def position_source(self) -> str:
        if self.replies != "none":
            return "unit"
        with self._state:
            return "estimated" if all(self._est.known.values()) else "unknown"

    @property
    def frames(self) -> FrameLog:
        return self.transport.frames

    def limits(self) -> Limits:
        return self._limits

    def resolution(self) -> Resolution:
        return Resolution.from_arcsec(36.0, 36.0)

    # -- the wire ------------------------------------------------------------------------
    def _reply_timeout(self) -> float:
        return float(self.timeout if self.timeout is not None else self.transport.timeout)

    def _wants_reply(self, frame: bytes) -> bool:
        is_query = frame[3] in c.REPLY_TO and frame[2] == 0
        return self.replies == "general" or (self.replies == "extended-only" and is_query)

    def _send(self, frame: bytes, *, retries: int, what: str, priority: bool = False, reread: bool = True):
        """One command: the port for its whole exchange, reply awaited when the unit gives one.

        Returns the decoded reply (or None when none is expected). Retries
        (``retries`` extra attempts) go out only for idempotent commands; a
        lost link is reopened and, with ``reread``, the position re-read first.
        """
        if not self._opened:
            raise UnavailableError(f"Pelco-D unit at address {self.address} is not open")
        with self.transport.exchange(priority=priority):
            attempt = 0
            while True:
                try:
                    # the bus may have been reopened by another address's command: count, don't ask
                    if self.transport.ensure_open() or self.transport.reconnects != self._reconnects_seen:
                        self._stale = True
                        self._reconnects_seen = self.transport.reconnects
                    if self._stale and reread and self.replies != "none":
                        self._stale = False
                        try:
                            self._read_position()
                        except BaseException:
                            self._stale = True
                            raise
                    return self._once(frame, what)
                except (CommandTimeout, UnavailableError) as e:
                    self._note_error(e)
                    if attempt >= retries or (not priority and self.transport.priority_waiting):
                        raise                    # (a halt waiting for the port goes before our retries)
                    attempt += 1

    def _once(self, frame: bytes, what: str):
        t = self.transport
        t.reset_input()
        t.write(frame)
        self._health.commands += 1
        if not self._wants_reply(frame):
            return None
        buf = bytearray()
        end = time.monotonic() + self._reply_timeout()
        # a held-back general reply (it could be the start of a late position reply) is ours
        # once the line stays quiet for longer than the 3 bytes that would tell them apart
        grace = 0.05 + 3 * 10 / max(t.baudrate, 300)
        final = False
        while True:
            used, reply = c.decode_reply(buf, frame, final)
            del buf[:used]
            if reply is not None:
                self._health.last_ok = time.time()
                if isinstance(reply, c.GeneralReply):
                    self._health.extra["alarm"] = reply.alarm
                return reply
            left = end - time.monotonic()
            if left <= 0:
                self._health.timeouts += 1
                got = f" (got {bytes(buf).hex(' ')})" if buf else t.silence_hint()
                raise CommandTimeout(f"Pelco-D unit at address {self.address} gave no reply to {what} "
                                     f"within {self._reply_timeout():.2f} s{got}")
            chunk = t.read(64, min(left, grace) if buf else left)
            final = not chunk and bool(buf)
            buf += chunk

    def _note_error(self, e: Exception) -> None:
        self._health.errors += 1
        self._health.last_error = str(e)

    # -- position --------------------------------------------------------------------------
    def _read_position(self) -> tuple[int, int]:
        """Pan then tilt, the port held for both; a halt waiting for it goes between the two queries,
        and the pan is then read again (where it was before the halt is not where it is)."""
        near = self._pos
        lim = self._limits
        self.transport.yield_to_priority()
        for _ in range(3):
            r = self._send(c.query_pan(self.address), retries=self.retries, what="the pan query", reread=False)
            pan = self._pan.steps_from_wire(r.value, lim.pan, None if near is None else near[0])
            if not self.transport.yield_to_priority():
                break
        r = self._send(c.query_tilt(self.address), retries=self.retries, what="the tilt query", reread=False)
        tilt = self._tilt.steps_from_wire(r.value, lim.tilt, None if near is None else near[1])
        now = time.monotonic()
        with self._state:
            if self._pos != (pan, tilt):
                self._last_change = now
            self._pos, self._pos_t = (pan, tilt), now
        return pan, tilt

    def position(self) -> tuple[int, int]:
        if self.replies == "none":
            return self._estimated_position()
        with self.transport.exchange():
            if not self._opened:
                raise UnavailableError(f"Pelco-D unit at address {self.address} is not open")
            self.transport.ensure_open()
            pos = self._read_position()
            self._stale = False
            return pos

    # -- motion ----------------------------------------------------------------------------
    def _estimated_position(self) -> tuple[int, int]:
        if not self._opened:
            raise UnavailableError(f"Pelco-D unit at address {self.address} is not open")
        with self._state:
            pos = tuple(self._est.position(a) for a in ("pan", "tilt"))
        unknown = [a for a, p in zip(("pan", "tilt"), pos) if p is None]
        if unknown:
            raise ProtocolError(f"Pelco-D unit at address {self.address} never answers (replies off) and its "
                                f"{' and '.join(unknown)} position is unknown until an absolute move is sent "
                                f"on {'that axis' if len(unknown) == 1 else 'each axis'}")
        return pos

    def _check(self, axis: str, value) -> int:
        lo, hi = getattr(self._limits, axis)
        whole_steps(value, axis, axis, (lo, hi))
        if not lo <= value <= hi:
            raise LimitError(f"{axis} {value} steps is outside the limits [{lo}, {hi}]", axis, value, (lo, hi))
        return int(value)

    def _absolute(self, pan: int | None, tilt: int | None, retries: int) -> None:
        with self.transport.exchange():
            if pan is not None:
                self._send(c.set_pan_position(self.address, self._pan.wire_from_steps(pan)), retries=retries,
                           what=f"set pan {pan}")
            if tilt is not None:
                self._send(c.set_tilt_position(self.address, self._tilt.wire_from_steps(tilt)), retries=retries,
                           what=f"set tilt {tilt}")
            with self._state:
                now = time.monotonic()
                # an axis not given keeps the target it may still be moving to
                prev = self._target or [None, None]
                self._target = [pan if pan is not None else prev[0], tilt if tilt is not None else prev[1]]
                for axis, v in (("pan", pan), ("tilt", tilt)):
                    if v is not None:
                        self._est.move_to(axis, v)     # (the other axis's speed move, if any, goes on)
                self._velocity = (0.0, 0.0)
                self._free_move = False
                self._cmd_t = now

    def move_to(self, pan: int | None = None, tilt: int | None = None) -> None:
        p = None if pan is None else self._check("pan", pan)
        t = None if tilt is None else self._check("tilt", tilt)
        if p is None and t is None:
            return
        self._absolute(p, t, self.retries)

    def move_by(self, pan: int = 0, tilt: int = 0) -> None:
        for axis, d in (("pan", pan), ("tilt", tilt)):
            whole_steps(d, f"{axis} offset", axis, getattr(self._limits, axis))
        if not pan and not tilt:
            return
        with self.transport.exchange():
            if self.replies == "none":
                # from where the unit was last sent (the target of a move in progress)
                with self._state:
                    base = (self._est.target("pan"), self._est.target("tilt"))
                if (pan and base[0] is None) or (tilt and base[1] is None):
                    raise ProtocolError(f"Pelco-D unit at address {self.address} never answers (replies off) and "
                                        f"no absolute move has been sent on that axis yet: a relative move has "
                                        f"nothing to start from")
                start = (base[0] or 0, base[1] or 0)
            else:
                start = self.position()
            p = self._check("pan", start[0] + pan) if pan else None
            t = self._check("tilt", start[1] + tilt) if tilt else None
            try:
                self._absolute(p, t, retries=0)
            except CommandTimeout as e:
                raise CommandTimeout(f"{e}; a relative move is not resent, it may or may not have started") from e

    def velocity(self, pan: float = 0.0, tilt: float = 0.0) -> None:
        for axis, v in (("pan", pan), ("tilt", tilt)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
                    or abs(v) > self.max_speed * (1 + 1e-9):
                raise LimitError(f"{axis} speed {v!r} steps/s is beyond the head's {self.max_speed:g} steps/s",
                                 axis, v, (-self.max_speed, self.max_speed))
        pb = c.byte_from_speed(pan, self.max_speed, turbo=True)
        tb = c.byte_from_speed(tilt, self.max_speed, turbo=False)
        frame = c.pan_tilt(self.address, int(math.copysign(pb, pan)) if pb else 0,
                           int(math.copysign(tb, tilt)) if tb else 0)
        self._send(frame, retries=self.retries, what="the speed move")
        with self._state:
            self._target = None
            self._free_move = False
            self._velocity = (float(pan), float(tilt)) if (pb or tb) else (0.0, 0.0)
            self._cmd_t = time.monotonic()
            # the unit runs at the speed its byte means, not the one asked for
            self._est.velocity("pan", math.copysign(c.speed_from_byte(pb, self.max_speed), pan))
            self._est.velocity("tilt", math.copysign(c.speed_from_byte(tb, self.max_speed), tilt))

    def halt(self) -> None:
        """Stop frame ahead of anything queued for the port (retried: stopping twice is harmless)."""
        self._send(c.stop(self.address), retries=self.retries, what="stop", priority=True, reread=False)
        with self._state:
            self._target = None
            self._velocity = (0.0, 0.0)
            self._free_move = False
            self._cmd_t = time.monotonic()
            self._est.halt("pan")
            self._est.halt("tilt")

    # -- the unit's own presets (Pelco-D extras, not in PanTiltUnit) ------------------------
    def _preset(self, preset) -> int:
        if isinstance(preset, bool) or not isinstance(preset, int) or not 1 <= preset <= 255:
            raise ConfigError(f"Pelco-D preset must be 1..255, not {preset!r}", "preset")
        return preset

    def set_preset(self, preset: int) -> None:
        """Store the current position in the unit's preset ``preset`` (1..255; old units 1..32)."""
        self._send(c.set_preset(self.address, self._preset(preset)), retries=self.retries, what="set preset")

    def clear_preset(self, preset: int) -> None:
        self._send(c.clear_preset(self.address, self._preset(preset)), retries=self.retries, what="clear preset")

    def goto_preset(self, preset: int) -> None:
        """Move to a preset stored in the unit (0x21: flip 180 degrees, 0x22: pan zero, on units that have them).

        The target is the unit's secret, so limits can't be checked here, and
        ``is_moving`` follows the position until it stops changing.
        """
        self._send(c.goto_preset(self.address, self._preset(preset)), retries=self.retries, what="go to preset")
        with self._state:
            self._target = None
            self._velocity = (0.0, 0.0)
            self._free_move = True
            self._cmd_t = time.monotonic()
            # wherever the preset is: unknown to a silent unit's host, moving as long as the longest move
            self._est.lose(1.2 * max(self._limits.pan[1] - self._limits.pan[0],
                                     self._limits.tilt[1] - self._limits.tilt[0]) / self.max_speed + 0.5)

    def set_speed(self, pan: float | None = None, tilt: float | None = None) -> None:
        raise ProtocolError("Pelco-D has no speed setting for position moves: the unit moves at its own rate "
                            "(speed moves take a speed with velocity())")

    def set_acceleration(self, pan: float | None = None, tilt: float | None = None) -> None:
        raise ProtocolError("Pelco-D has no acceleration command")

    def motion(self) -> tuple[bool, tuple[int, int]]:
        if self.replies == "none":
            with self._state:
                moving = self._est.moving()
            return moving, self._estimated_position()
        with self.transport.exchange():
            moving = self.is_moving()       # its last read is the position (the final one when it says stopped)
            with self._state:
                return moving, self._pos

    def is_moving(self) -> bool:
        now = time.monotonic()
        if self.replies == "none":
            with self._state:
                return self._est.moving()
        with self.transport.exchange():
            with self._state:
                old = self._pos is None or now - self._pos_t > self.stall_s
            if old:
                self.position()
            with self._state:
                prev = self._pos
            pos = self.position()
            with self._state:
                changed = pos != prev
                since = time.monotonic() - max(self._last_change, self._cmd_t)
                if self._target is not None:
                    if all(v is None or v == p for v, p in zip(self._target, pos)):
                        self._target = None
                        return False
                    if changed or since < self.stall_s:
                        return True
                    self._target = None        # no progress: the unit won't get there (its own limits)
                    return False
                if any(self._velocity):
                    return changed or since < self.stall_s
                if self._free_move:
                    self._free_move = changed or since < self.stall_s
                    return self._free_move
                return changed

    def wait(self, timeout: float = 60.0, poll: float = 0.05) -> tuple[int, int]:
        if self.replies != "none":
            return super().wait(timeout, poll)
        # nothing to ask: sleep out the estimated move (never longer than the timeout)
        with self._state:
            if self._est.speed_move():
                raise ProtocolError(f"Pelco-D unit at address {self.address} never answers and is in a speed "
                                    f"move: it won't end by itself; halt() it")
            left = self._est.busy_until() - time.monotonic()
        if left > timeout:
            time.sleep(max(0.0, timeout))
            raise CommandTimeout(f"the head was still moving after {timeout:.1f} s (estimated: the unit never "
                                 f"answers; about {left - timeout:.1f} s more)")
        if left > 0:
            time.sleep(left)
        return self._estimated_position()
