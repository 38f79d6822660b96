"""A VISCA camera's pan-tilt as a :class:`~drivers.unit.PanTiltUnit`: serial (RS-232/422, or raw TCP as
PTZOptics' port 5678) or VISCA over IP (``visca-udp://HOST:52381``), over a :class:`~drivers.transport.Transport`.

Steps are the camera's own counts (EVI-D70: 0.075 degree; ``nominal_resolution_arcsec``
says how big, 270 by default). What VISCA can't say, and what this driver does:

- **Limits** can't be read: they come from ``limits`` (default the EVI-D70's, pan
  -2267..2267, tilt -400..1200); every target is checked before anything is sent.
- **Speed** travels with each move (bytes 01..18 pan, 01..14 tilt; 0 is refused by
  real cameras): ``set_speed`` keeps the bytes for later moves, ``velocity`` sends
  the nearest; ``max_speed`` is the counts/s that byte 0x18 means (linear, as the
  simulator). There is no acceleration command (``set_acceleration`` raises).
- **Motion state**: a move command's Completion (``z0 5y FF``, on the socket its
  ACK named) says the move ended; the driver reads it whenever it reads the
  port. A Completion lost on a lossy link is covered by the position: a move
  has also ended when the count has read its target for ``stall_s``, or hasn't
  changed for 1 s (stopped short).
  After a jog or a halt, the head has stopped once its position holds for ``stall_s``.
- **Two sockets**: with both busy the camera answers "buffer full" and executes
  nothing; the driver then cancels both (the head stops) and sends the command
  again, so a move or a halt is never lost to a busy buffer.
- **Retries**: inquiries, absolute moves, drives, stop, IF_Clear and cancel are
  idempotent and retried on serial; a relative move is never resent there
  (``CommandTimeout`` says it may have started). Over IP every command is
  retransmitted with **its own sequence number**, which the camera executes
  once (Sony's VISCA over IP); an inquiry is asked again under a new number, so
  its answer is fresh. A control reply "abnormal sequence number" (the camera
  lost our session) is answered with a RESET and the command goes again: the
  camera executed nothing.
- **No checksum** on serial: while the line has shown damage lately, every
  position read is confirmed by a second one that agrees.
- **Bring-up** (``open`` and after a lost link): over IP a RESET of the sequence
  number; then IF_Clear to this camera (an error reply is tolerated, as the
  Birddog P100 of misterhay issue #25 rejects it), then the position.
  ``address_set = true`` first numbers the whole daisy chain from 1 (off by
  default: it renumbers every camera on the chain).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import threading
import time

from calibration.errors import reject_unknown_keys

from ..errors import CommandTimeout, ConfigError, LimitError, ProtocolError, UnavailableError, UnitError
from ..unit import FrameLog, Health, Limits, PanTiltUnit, Resolution, parse_limits, whole_steps
from . import codec as c
from .wire import Wire

DEFAULT_LIMITS = Limits(pan=(-2267, 2267), tilt=(-400, 1200))       # EVI-D70: F725..08DB, FE70..04B0
DEFAULT_RESOLUTION_ARCSEC = 270.0                                    # EVI-D70: 0.075 degree a count
DEFAULT_MAX_SPEED = 4800.0                                           # counts/s at speed byte 0x18
_OPTIONS = ("nominal_resolution_arcsec", "max_speed", "retries", "retransmit_ms", "address_set", "stall_s")
_STALLED_S = 1.0
_CONFIRM_FOR = 400          # commands after a sign of line damage during which position reads are confirmed
_CONFIRM_WINDOW_S = 0.06    # two reads of a moving head may differ by what it moves in this long


class _BufferFull(Exception):
    pass


def _positive(v, key: str, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(f"{key} must be a positive number of {what}, not {v!r}", key)
    return float(v)


class ViscaUnit(PanTiltUnit):
    """A VISCA camera at ``address`` (1..7; 1 over IP) on ``transport`` (see the module docstring).

    Options: ``limits``, ``nominal_resolution_arcsec``, ``max_speed`` (counts/s at byte 0x18),
    ``retries`` (extra attempts, default 2 on serial, 8 retransmissions over IP), ``retransmit_ms``
    (over IP, default 60), ``timeout`` (reply timeout, default the transport's), ``address_set``
    (number the chain at bring-up), ``stall_s`` (0.15).
    """

    protocol = "visca"
    CONFIG_OPTIONS = _OPTIONS
    ADDRESSES = c.ADDRESSES             # a daisy chain: 1..7 (checked when a configuration is loaded)

    @classmethod
    def _config_kwargs(cls, table: dict) -> dict:
        cls._check(dict(table))
        return dict(table)

    @staticmethod
    def _check(o: dict) -> dict:
        if "nominal_resolution_arcsec" in o:
            _positive(o["nominal_resolution_arcsec"], "nominal_resolution_arcsec", "arc-seconds a count")
        if "max_speed" in o:
            _positive(o["max_speed"], "max_speed", "counts/s")
        if "retransmit_ms" in o:
            _positive(o["retransmit_ms"], "retransmit_ms", "milliseconds")
        if "stall_s" in o:
            _positive(o["stall_s"], "stall_s", "seconds")
        r = o.get("retries")
        if r is not None and (isinstance(r, bool) or not isinstance(r, int) or r < 0):
            raise ConfigError(f"retries must be a whole number >= 0, not {r!r}", "retries")
        if "address_set" in o and not isinstance(o["address_set"], bool):
            raise ConfigError(f"address_set must be true or false, not {o['address_set']!r}", "address_set")
        return o

    def __init__(self, transport, *, address: int = 1, limits=None, timeout: float | None = None, **options):
        reject_unknown_keys(options, set(_OPTIONS), "")
        self._check(options)
        self.transport = transport
        self.ip = str(transport.url).lower().startswith("visca-udp://")
        if isinstance(address, bool) or not isinstance(address, int) or address not in self.ADDRESSES:
            raise ConfigError(f"a VISCA camera's address is 1..7 (a daisy chain), not {address!r}", "address")
        self.address = 1 if self.ip else address          # VISCA over IP fixes it at 1
        self._limits = _limits_from(limits)
        arcsec = float(options.get("nominal_resolution_arcsec", DEFAULT_RESOLUTION_ARCSEC))
        self._resolution = Resolution.from_arcsec(arcsec, arcsec)
        self.max_speed = float(options.get("max_speed", DEFAULT_MAX_SPEED))
        self.retries = int(options.get("retries", 8 if self.ip else 2))
        self.retransmit_s = float(options.get("retransmit_ms", 60)) / 1000.0
        self.stall_s = float(options.get("stall_s", 0.15))
        self.address_set = bool(options.get("address_set", False))
        if timeout is not None:
            _positive(timeout, "timeout", "seconds")
        self.timeout = timeout
        self._opened = False
        self._fresh = True                            # bring-up due before the next command
        self._speed_bytes = (c.PAN_SPEED_MAX, c.TILT_SPEED_MAX)
        self._state = threading.RLock()
        self._busy: set[int] = set()                  # sockets holding our move commands (ACKed, not completed)
        self._move_socket: int | None = None          # the socket of the move in progress
        self._target: tuple[int, int] | None = None
        self._jog = False
        self._settling = False                        # stopped by a drive/halt: moving until the position holds
        self._at_target_since: float | None = None    # when the count first read the move's target
        self._confirm_until = 0                       # confirm position reads until this many commands
        self._pos: tuple[int, int] | None = None
        self._last_change = 0.0
        self._health = Health(connected=False, extra={
            "address": self.address, "transport": "ip" if self.ip else "serial", "retransmissions": 0,
            "retries": 0, "resets": 0, "buffer_full": 0, "completions": 0, "stale_replies": 0,
            "unit_errors": 0, "network_changes": 0, "noise": 0, "confirmed_reads": 0})
        self.wire = Wire(transport, self.address, ip=self.ip, retransmit_s=self.retransmit_s, busy=self._busy,
                         stats=self._health.extra, reply_timeout=self._reply_timeout, on_async=self._async)

    def __repr__(self) -> str:
        return f"ViscaUnit({self.transport!r}, address={self.address})"

    # -- link ----------------------------------------------------------------------------
    def open(self) -> None:
        if not self._opened:
            self.transport.open()
            self._opened = True
        self._fresh = True
        try:
            self.position()
        except (CommandTimeout, UnavailableError, ProtocolError) as e:
            self.close()
            raise type(e)(f"VISCA camera {self.address} on {self.transport.url}: {e}") from e

    def close(self) -> None:
        if self._opened:
            self._opened = False
            self.transport.close()

    def health(self) -> Health:
        h = self._health
        h.connected = bool(self._opened and self.transport.connected)
        h.reconnects = self.transport.reconnects
        return dataclasses.replace(h, extra=dict(h.extra))

    @property
    def frames(self) -> FrameLog:
        return self.transport.frames

    def limits(self) -> Limits:
        return self._limits

    def resolution(self) -> Resolution:
        return self._resolution

    # -- the wire ------------------------------------------------------------------------
    def _reply_timeout(self) -> float:
        return float(self.timeout if self.timeout is not None else self.transport.timeout)

    def _bring_up(self) -> None:
        with self._state:
            self._busy.clear()
            self._move_socket, self._jog = None, False
        self.wire.rxbuf.clear()
        if self.ip:
            self.wire.ip_reset()
        if self.address_set and not self.ip:
            self._once(c.address_set(), "address set", "address_set", c.IP_SETTING, retries=self.retries)
        try:
            self._once(c.if_clear(self.address), "IF_Clear", "clear", c.IP_COMMAND, retries=self.retries)
        except UnitError:
            pass                           # some cameras refuse IF_Clear (misterhay issue #25); carry on

    def _send(self, packet: bytes, what: str, expect: str, *, retries: int | None = None,
              ip_type: int = c.IP_COMMAND, priority: bool = False) -> c.Reply:
        """One command with the port held: bring-up first when due, then ``_once``."""
        if not self._opened:
            raise UnavailableError(f"VISCA camera {self.address} is not open")
        retries = self.retries if retries is None else retries
        with self.transport.exchange(priority=priority):
            try:
                if self.transport.ensure_open():
                    self._fresh = True
                if self._fresh:
                    self._bring_up()
                    self._fresh = False
                return self._once(packet, what, expect, ip_type, retries=retries)
            except (CommandTimeout, UnavailableError, ProtocolError) as e:
                self._health.errors += 1
                self._health.last_error = str(e)
                if isinstance(e, UnavailableError):
                    self._fresh = True
                raise

    def _once(self, packet: bytes, what: str, expect: str, ip_type: int, *, retries: int) -> c.Reply:
        attempt = 0
        while True:
            try:
                if self.ip:
                    reply = self.wire.exchange_ip(packet, what, expect, ip_type, retries)
                else:
                    reply = self.wire.exchange_serial(packet, what, expect)
                return self._judge(reply, what)
            except CommandTimeout:
                self._health.timeouts += 1
                if self.ip or attempt >= retries or self.transport.priority_waiting:
                    raise
                attempt += 1
                self._health.extra["retries"] += 1

    def _judge(self, reply: c.Reply, what: str) -> c.Reply:
        self._health.commands += 1
        self._health.last_ok = time.time()
        if reply.kind == "error" and reply.code == c.ERR_BUFFER_FULL:
            self._health.extra["buffer_full"] += 1
            raise _BufferFull()
        if reply.kind == "error" and reply.code not in (c.ERR_CANCELLED, c.ERR_NO_SOCKET):
            self._health.extra["unit_errors"] += 1
            raise UnitError(f"VISCA camera {self.address} refused {what}: {reply.error_name}")
        return reply

    def _async(self, r: c.Reply) -> None:
        """A reply to nothing in flight: the Completion of an earlier move, or the camera restarting."""
        if r.sender != self.address:
            return
        with self._state:
            if r.kind == "completion" and r.socket in self._busy:
                self._busy.discard(r.socket)
                self._health.extra["completions"] += 1
                if r.socket == self._move_socket:
                    self._move_socket = None
            elif r.kind == "error" and r.code == c.ERR_CANCELLED:
                self._busy.discard(r.socket)
            elif r.kind == "network_change":
                self._health.extra["network_changes"] += 1
                self._busy.clear()
                self._move_socket = None
                self._fresh = True

    # -- commands that move ------------------------------------------------------------------
    def _move_command(self, packet: bytes, what: str, expect: str = "move", *, retries: int | None = None,
                      priority: bool = False, again: bytes | None = None) -> c.Reply:
        """A command that takes a socket; on "buffer full" cancel both sockets (the head stops) and send
        ``again`` (default: the same packet) once more."""
        with self.transport.exchange(priority=priority):
            try:
                return self._send(packet, what, expect, retries=retries, priority=priority)
            except _BufferFull:
                self._cancel_all()
                try:
                    return self._send(again or packet, what, expect, retries=retries, priority=priority)
                except _BufferFull:
                    raise UnitError(f"VISCA camera {self.address}: command buffer still full after cancelling "
                                    f"both sockets; {what} was not executed") from None

    def _cancel_all(self) -> None:
        for y in c.SOCKETS:
            self._send(c.cancel(self.address, y), f"cancel socket {y}", "cancel")
        with self._state:
            self._busy.clear()
            self._move_socket = None

    def _started(self, reply: c.Reply, target: tuple[int, int] | None, jog: bool = False) -> None:
        with self._state:
            self._jog = jog
            self._target = target
            if target is not None and reply.kind == "ack":
                self._busy.add(reply.socket)
                self._move_socket = reply.socket
            else:
                self._move_socket = None
            self._settling = target is None and not jog
            self._at_target_since = None
            # a stop brakes, a move sets off: either way "hasn't moved for a while" counts from now (_moving)
            self._last_change = time.monotonic()

    def _check_target(self, axis: str, value) -> int:
        lo, hi = getattr(self._limits, axis)
        whole_steps(value, axis, axis, (lo, hi))
        if not lo <= value <= hi:
            raise LimitError(f"{axis} {value} steps is outside the limits [{lo}, {hi}]", axis, value, (lo, hi))
        return int(value)

    def move_to(self, pan: int | None = None, tilt: int | None = None) -> None:
        p = None if pan is None else self._check_target("pan", pan)
        q = None if tilt is None else self._check_target("tilt", tilt)
        if p is None and q is None:
            return
        with self.transport.exchange():
            if p is None or q is None:
                here = self._where_bound()
                p, q = (here[0] if p is None else p), (here[1] if q is None else q)
            reply = self._move_command(c.absolute(self.address, p, q, *self._speed_bytes), f"the move to {p}, {q}")
            self._started(reply, (p, q))

    def _where_bound(self) -> tuple[int, int]:
        """Where the head is going (the target of a move in progress) or else where it is."""
        with self._state:
            if self._move_socket is not None and self._target is not None:
                return self._target
        return self._read_position()

    def move_by(self, pan: int = 0, tilt: int = 0) -> None:
        with self.transport.exchange():
            base = self._where_bound()
            target = (base[0] + pan, base[1] + tilt)
            for axis, v, d in (("pan", target[0], pan), ("tilt", target[1], tilt)):
                try:
                    self._check_target(axis, v)
                except LimitError as e:
                    raise LimitError(f"{axis} {d:+} steps from {v - d} would end outside the limits "
                                     f"{e.limits}", axis, v, e.limits) from None
            packet = c.relative(self.address, int(pan), int(tilt), *self._speed_bytes)
            try:
                # on serial a lost reply leaves the camera's state unknown: never resent there; over IP
                # it goes again under its own sequence number, which the camera executes once
                # after a buffer full, the cancel stopped the move this one was to add to: go to the target
                reply = self._move_command(packet, f"the move by {pan}, {tilt}", retries=None if self.ip else 0,
                                           again=c.absolute(self.address, *target, *self._speed_bytes))
            except CommandTimeout as e:
                raise CommandTimeout(f"{e}; the relative move was not resent (it may have started)") from None
            self._started(reply, (int(target[0]), int(target[1])))

    def velocity(self, pan: float = 0.0, tilt: float = 0.0) -> None:
        vv = self._speed_byte("pan", pan, c.PAN_SPEED_MAX)
        ww = self._speed_byte("tilt", tilt, c.TILT_SPEED_MAX)
        sp = int(math.copysign(vv, pan)) if vv else 0
        st = int(math.copysign(ww, tilt)) if ww else 0
        with self.transport.exchange():
            reply = self._move_command(c.drive(self.address, sp, st), f"the drive at {pan}, {tilt} steps/s", "drive")
            self._started(reply, None, jog=bool(sp or st))

    def halt(self) -> None:
        with self.transport.exchange(priority=True):
            reply = self._move_command(c.stop(self.address), "the stop", "drive", priority=True)
            self._started(reply, None)

    def _speed_byte(self, axis: str, speed, top: int) -> int:
        if isinstance(speed, bool) or not isinstance(speed, numbers.Real) or not math.isfinite(speed):
            raise LimitError(f"{axis} speed must be a number of steps/s, not {speed!r}", axis, speed, None)
        fastest = self.max_speed * top / c.PAN_SPEED_MAX
        if abs(speed) > fastest * (1 + 1e-9):
            raise LimitError(f"{axis} speed {abs(speed):g} steps/s is beyond the camera's {fastest:g}", axis,
                             speed, (0, fastest))
        if speed == 0:
            return 0
        return max(1, min(top, round(abs(speed) / self.max_speed * c.PAN_SPEED_MAX)))

    def set_speed(self, pan: float | None = None, tilt: float | None = None) -> None:
        vv, ww = self._speed_bytes
        if pan is not None:
            if not pan > 0:
                raise LimitError(f"pan speed must be positive, not {pan!r}", "pan", pan, None)
            vv = self._speed_byte("pan", pan, c.PAN_SPEED_MAX)
        if tilt is not None:
            if not tilt > 0:
                raise LimitError(f"tilt speed must be positive, not {tilt!r}", "tilt", tilt, None)
            ww = self._speed_byte("tilt", tilt, c.TILT_SPEED_MAX)
        self._speed_bytes = (vv, ww)       # VISCA sends the speed with each move

    def set_acceleration(self, pan: float | None = None, tilt: float | None = None) -> None:
        raise ProtocolError("VISCA has no acceleration command: the camera ramps by itself")

    def speeds(self) -> tuple[float, float]:
        """The speeds position moves go at, steps/s (what the bytes kept by ``set_speed`` mean)."""
        vv, ww = self._speed_bytes
        return self.max_speed * vv / c.PAN_SPEED_MAX, self.max_speed * ww / c.PAN_SPEED_MAX

    def home(self) -> None:
        with self.transport.exchange():
            self._started(self._move_command(c.home(self.address), "home"), (0, 0))

    def reset(self) -> None:
        """The camera's pan-tilt reset (it re-initialises and ends at home)."""
        with self.transport.exchange():
            self._started(self._move_command(c.reset(self.address), "the reset"), (0, 0))

    # -- reading -------------------------------------------------------------------------
    def _read_position(self) -> tuple[int, int]:
        """The position; while the line has shown damage lately, confirmed by a second read that agrees
        (VISCA has no checksum: a corrupted nibble is a wrong position that looks right)."""
        with self.transport.exchange():
            pos = self._read_once()
            if not self.ip and self._health.commands < self._confirm_until:     # (UDP has its checksum)
                slack = 0 if self._at_rest() else self.max_speed * _CONFIRM_WINDOW_S
                for _ in range(3):
                    again = self._read_once()
                    if max(abs(again[0] - pos[0]), abs(again[1] - pos[1])) <= slack:
                        pos = again
                        break
                    pos = again
                else:
                    raise ProtocolError(f"VISCA camera {self.address}: position reads disagree on a damaged line")
                self._health.extra["confirmed_reads"] += 1
        with self._state:
            if pos != self._pos:
                self._last_change = time.monotonic()
            self._pos = pos
        return pos

    def _read_once(self) -> tuple[int, int]:
        seen = self._damage_seen()
        try:
            for attempt in range(self.retries + 1):
                r = self._send(c.position_inquiry(self.address), "the position inquiry", "inquiry")
                try:
                    return c.position_from(r)
                except ValueError as e:     # a byte lost on the line: no checksum says so, the length does
                    self._health.errors += 1
                    self._health.last_error = f"bad position reply: {e}"
                    if attempt == self.retries:
                        raise ProtocolError(f"VISCA camera {self.address}: bad position reply: {e}") from None
        finally:
            if self._damage_seen() != seen:
                self._confirm_until = self._health.commands + _CONFIRM_FOR

    def _damage_seen(self) -> int:
        x = self._health.extra
        return self._health.errors + self._health.timeouts + x["retries"] + x["noise"]

    def _at_rest(self) -> bool:
        with self._state:
            return not (self._jog or self._move_socket is not None or self._settling)

    def position(self) -> tuple[int, int]:
        return self._read_position()

    def max_speed_bytes(self) -> tuple[int, int]:
        """The camera's own top speed bytes (Pan-tiltMaxSpeedInq), e.g. (0x18, 0x14)."""
        r = self._send(c.max_speed_inquiry(self.address), "the max speed inquiry", "inquiry")
        if len(r.data) != 2:
            raise ProtocolError(f"VISCA camera {self.address}: bad max speed reply {r.data.hex(' ')}")
        return r.data[0], r.data[1]

    def motion(self) -> tuple[bool, tuple[int, int]]:
        with self.transport.exchange():
            pos = self._read_position()
            return self._moving(pos), pos

    def is_moving(self) -> bool:
        return self.motion()[0]

    def _moving(self, pos: tuple[int, int]) -> bool:
        now = time.monotonic()
        with self._state:
            if self._jog:
                return True
            if self._move_socket is not None:
                if pos == self._target:
                    # the count rounds to the target a little before the head stops: the Completion
                    # says when; only when it doesn't come (lost on a lossy link) does the count, held
                    if self._at_target_since is None:
                        self._at_target_since = now
                    if now - self._at_target_since < self.stall_s:
                        return True
                elif now - self._last_change <= _STALLED_S:
                    self._at_target_since = None
                    return True
                self._move_socket = None               # at the target, or stopped short of it
                return False
            if self._settling and now - self._last_change < self.stall_s:
                return True
            self._settling = False
            return False


def _limits_from(limits) -> Limits:
    lim = parse_limits(limits, DEFAULT_LIMITS)
    for axis in ("pan", "tilt"):
        lo, hi = getattr(lim, axis)
        if not (-0x8000 <= lo and hi <= 0x7FFF):
            raise ConfigError(f"limits.{axis} {[lo, hi]} is beyond VISCA's signed 16-bit positions", f"limits.{axis}")
    return lim
