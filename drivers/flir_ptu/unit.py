"""A FLIR / Directed Perception PTU (D46, E46, D48E, D300, PTU-5 ASCII protocol) as a ``PanTiltUnit``.

What this driver does about the complaints collected in
``shared/reference/protocols.md`` §4.1 and §4.4:

- known mode: on open (and after every reopen, or a banner that says the unit
  rebooted) it drains the banner and sends ``ED`` and ``FT``, but parses every
  reply as if echo and verbose could still be on (:func:`codec.decode`);
- one command on the wire at a time (``Transport.exchange``), input flushed
  before each, a deadline per command (``CommandTimeout`` naming it), banners
  and garbage skipped;
- the unit's unsolicited codes (``!P``/``!T`` limit hit, ``!D`` cable, ``#``/``$``
  triggers) are picked out wherever they land (between replies, in the bytes a
  flush discards, in the middle of a reply line) and kept as :class:`~drivers.unit.Notice`
  records: :meth:`FlirPtuUnit.notices` hands them over, ``on_notice`` is called
  with each. A limit hit says which side when the driver knows which way it sent
  the axis (the code itself doesn't); the codes of a reset's limit search are its
  reply, not notices;
- retries after a resync (bare delimiter, drain) for queries and for
  idempotent commands (``PP``/``TP``, speeds, modes, halt); a relative ``PO``/``TO``
  is never resent: when its reply is lost the target is read back to tell
  whether it happened;
- limits, resolution (``PR``/``TR``) and speed bounds (``PU``/``PL``) read from
  the unit; requests outside them are refused before anything is sent (a
  two-axis move checks both axes first, so neither starts when one is refused).
  The limits in force follow the unit's limit mode (``L``, read at every
  bring-up): factory (``PN``/``PX``/``TN``/``TX``) when enabled (``LE``), the
  user limits (``PNU``/``PXU``/``TNU``/``TXU``) when ``LU``, and still the factory
  range when disabled (``LD``): the unit then stops at nothing but its hard
  stops, so the driver keeps the factory range as the range it will drive to,
  and refuses a velocity toward a factory limit the head is already at or past;
  a velocity move away from them still runs until stopped (the service's
  worker stops it before the limit);
- ``A`` (await) is never used: it blocks the line, and halt with it; motion is
  polled from positions and targets instead;
- when the line shows signs of corruption (noise, bad replies, timeouts) numeric
  replies are confirmed by a second read, because the protocol has no checksum
  and a dropped digit is otherwise invisible.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import numbers
import threading
import time

from . import codec, settings as motor
from .codec import Async, Banner, Error, Ok
from ..errors import CommandTimeout, ConfigError, LimitError, PanTiltError, ProtocolError, UnavailableError, UnitError
from ..unit import FrameLog, Health, Limits, Notice, PanTiltUnit, Resolution

AXES = ("pan", "tilt")
_NOTICE_KINDS = {"!P": "limit_hit", "!T": "limit_hit", "!D": "cable_disconnect", "#P": "position_trigger",
                 "#T": "position_trigger", "$P": "speed_trigger", "$T": "speed_trigger"}


class _BadReply(ProtocolError):
    """A reply that can't be the answer (no number for a numeric query, stale echo, corrupted line)."""


class FlirPtuUnit(PanTiltUnit):
    """A FLIR PTU over a :class:`drivers.transport.Transport`.

    Parameters
    ----------
    transport : Transport
        The port (opened by :meth:`open`, closed by :meth:`close`).
    address : int, optional
        RS-485 unit ID (1..127): every command is preceded by ``_<id>`` to select
        the unit. None (default) for a point-to-point link.
    timeout : float, optional
        Seconds to wait for a reply (default: the transport's timeout).
    retries : int
        Extra attempts for queries and idempotent commands (default 2).
    confirm : bool or None
        Confirm numeric replies by reading twice: True always, False never,
        None (default) adaptively, while the line has recently shown corruption.
    banner_wait : float
        Longest time :meth:`open` spends draining a power-up banner (default 1.0 s).
    reset_timeout : float
        Deadline of :meth:`reset` (the unit runs to each limit and back; default 90 s).
    """

    protocol = "flir-ptu"
    #: What a service configuration's ``[heads.options]`` may set (``unit_id``: the RS-485 unit ID,
    #: the constructor's ``address``; the configuration's own ``address`` is Pelco-D's).
    CONFIG_OPTIONS = ("unit_id", "retries", "confirm", "reset_timeout") + motor.KEYS

    @classmethod
    def _config_kwargs(cls, table: dict) -> dict:
        kw = dict(table)
        if "unit_id" in kw:
            unit_id = kw.pop("unit_id")
            if isinstance(unit_id, bool) or not isinstance(unit_id, int) or not 1 <= unit_id <= 127:
                raise ConfigError(f"unit_id must be the unit's RS-485 ID, 1..127, not {unit_id!r}", "unit_id")
            kw["address"] = unit_id
        _check_settings(kw.get("retries", 2), kw.get("confirm"), kw.get("reset_timeout", 90.0))
        motor.parse(**{k: kw.get(k) for k in motor.KEYS if k not in ("user_limits", "continuous_pan")})
        motor.parse_user_limits(kw.get("user_limits"))
        motor.parse_continuous(kw.get("continuous_pan"))
        return kw

    def __init__(self, transport, *, address: int | None = None, timeout: float | None = None, retries: int = 2,
                 confirm: bool | None = None, banner_wait: float = 1.0, reset_timeout: float = 90.0,
                 step_mode=None, base_speed=None, upper_speed=None, acceleration=None, user_limits=None,
                 continuous_pan: bool | None = None, **options):
        if options:
            raise ConfigError(f"unknown option(s) for a FLIR PTU: {', '.join(sorted(options))}", sorted(options)[0])
        if address is not None and (isinstance(address, bool) or not isinstance(address, int) or not 1 <= address <= 127):
            raise ConfigError(f"a FLIR PTU unit ID (address) must be 1..127 or absent, not {address!r}", "address")
        if timeout is not None and not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ConfigError(f"timeout must be a positive number of seconds, not {timeout!r}", "timeout")
        _check_settings(retries, confirm, reset_timeout)
        #: set on the unit at every bring-up and read back (see drivers/flir_ptu/settings.py)
        self._settings = motor.parse(step_mode, base_speed, upper_speed, acceleration)
        self._user_limits = motor.parse_user_limits(user_limits)
        self.continuous_pan = motor.parse_continuous(continuous_pan)
        if self._user_limits is True:
            raise ConfigError("user_limits = true sets the unit's own limits from the head's [heads.limits], "
                              "and this head has none: give pan_steps/tilt_steps there", "user_limits")
        self._motor: dict[str, dict] | None = None   # what the unit reported back at the last bring-up
        self.t = self.transport = transport
        self.address = address
        self._timeout = timeout
        self.retries = retries
        self.confirm = confirm
        self.banner_wait = banner_wait
        self.reset_timeout = reset_timeout
        self._open = False
        self._need_init = False
        self._initializing = False
        self._limits: Limits | None = None       # the limits in force (per the unit's limit mode)
        self._factory_limits: Limits | None = None
        self.limit_mode: str | None = None       # "E" factory, "U" user, "D" disabled (from ``L``)
        self._resolution: Resolution | None = None
        self._speed_bounds: dict[str, tuple[int, int]] = {}
        self._speeds: dict[str, int] = {}         # what the caller set: re-applied after a reopen
        self._accels: dict[str, int] = {}
        self._velocity_mode = False
        self._last_position: tuple[int, int] | None = None
        self._stall: dict[str, tuple[int, float]] = {}
        self._maybe_moving_flag = True           # until a motion check has seen the head at rest
        self._rest_values: dict[str, float] = {}  # last values read at rest (a prior against corruption)
        self._suspect_left = 0                   # commands still confirmed after a sign of corruption
        self._heading = {"pan": 0, "tilt": 0}    # sign of the last motion sent per axis (a limit hit's side)
        self._in_reset = False                   # R's limit search: its !P/!T are its reply
        self._notices: collections.deque[Notice] = collections.deque(maxlen=256)
        self._notices_lock = threading.Lock()
        self.on_notice = None
        # health counters
        self.commands = self.errors = self.timeouts = 0
        self.retried = self.resyncs = self.async_codes = self.banners = self.noise_bytes = 0
        self.unit_errors = self.confirmed = self.relative_verified = self.limit_hits = 0
        self.last_error: str | None = None
        self.last_ok: float | None = None

    def __repr__(self) -> str:
        return f"FlirPtuUnit({self.t!r}, address={self.address})"

    # ================================================================== link
    @property
    def reply_timeout(self) -> float:
        return self._timeout if self._timeout is not None else self.t.timeout

    def open(self) -> None:
        if self._open:
            self.close()        # a re-open: one reference on a shared port, not one per call
        self.t.open()
        self._open = True
        try:
            with self.t.exchange():
                self._init_link(full=True)
        except BaseException:
            self._open = False
            self.t.close()
            raise

    def close(self) -> None:
        if self._open:
            self._open = False
            self.t.close()

    def health(self) -> Health:
        return Health(
            connected=self._open and self.t.connected, reconnects=self.t.reconnects, commands=self.commands,
            errors=self.errors, timeouts=self.timeouts, last_error=self.last_error, last_ok=self.last_ok,
            extra={"retries": self.retried, "resyncs": self.resyncs, "async_codes": self.async_codes,
                   "banners": self.banners, "noise_bytes": self.noise_bytes, "unit_errors": self.unit_errors,
                   "limit_hits": self.limit_hits,
                   "confirmed_reads": self.confirmed, "relative_verified": self.relative_verified,
                   "confirming": self._confirming(), "velocity_mode": self._velocity_mode,
                   "speed_bounds": dict(self._speed_bounds), "address": self.address,
                   "limit_mode": self.limit_mode, "motor": self._motor,
                   "factory_limits": None if self._factory_limits is None else
                   {"pan": self._factory_limits.pan, "tilt": self._factory_limits.tilt}})

    @property
    def frames(self) -> FrameLog:
        return self.t.frames

    def limits(self) -> Limits:
        """The limits in force: the user limits in user-limit mode (``LU``), else the factory ones.

        With limits disabled (``LD``) this is still the factory range: the unit would
        drive on to its hard stops, the driver refuses targets outside that range.
        """
        self._require_info()
        return self._limits

    def resolution(self) -> Resolution:
        self._require_info()
        return self._resolution

    def speed_bounds(self) -> dict[str, tuple[int, int]]:
        """``{"pan": (PL, PU), "tilt": (TL, TU)}`` in steps/s, as the unit reported them."""
        self._require_info()
        return dict(self._speed_bounds)

    def _require_info(self) -> None:
        if self._limits is None:
            raise UnavailableError("the FLIR PTU has not been opened yet (limits and resolution are read on open)")

    # ================================================================== bring-up
    def _init_link(self, full: bool) -> None:
        """Put the unit in a known mode (terse, no echo) and read what we must know. Port held by the caller."""
        self._initializing = True
        try:
            self._bring_up(full)
        except BaseException:
            self._need_init = True               # unfinished: the next command must redo it first
            raise
        finally:
            self._initializing = False

    def _bring_up(self, full: bool) -> None:
        self._drain(self.banner_wait if full else 0.3)
        self._need_init = False
        for name in ("ED", "FT"):
            self._run(name, retry=True)
        changed_mode = self._apply_settings()
        if self._velocity_mode:
            self._run("CV", retry=True)
        for axis, v in self._speeds.items():
            self._run(codec.axis_letter(axis) + "S", v, retry=True)
        for axis, v in self._accels.items():
            self._run(codec.axis_letter(axis) + "A", v, retry=True)
        if full or self._limits is None or changed_mode:
            # (a new step mode is a new resolution: its counts, limits and speed bounds are read again)
            res = {a: self._number(codec.axis_letter(a) + "R", confirm=True, integer=False) for a in AXES}
            lim = {a: (self._number(codec.axis_letter(a) + "N", confirm=True),
                       self._number(codec.axis_letter(a) + "X", confirm=True)) for a in AXES}
            for a in AXES:
                if not (res[a] > 0 and lim[a][0] < lim[a][1]):
                    raise ProtocolError(f"the unit reported a nonsensical {a} axis: {res[a]} arc-seconds per "
                                        f"step, limits {lim[a]}")
                lo = self._number(codec.axis_letter(a) + "L", confirm=True)
                hi = self._number(codec.axis_letter(a) + "U", confirm=True)
                self._speed_bounds[a] = (lo, hi)
            self._resolution = Resolution.from_arcsec(res["pan"], res["tilt"])
            self._factory_limits = Limits(pan=lim["pan"], tilt=lim["tilt"])
        if self._user_limits:
            self._set_user_limits(self._user_limits)
        if self.continuous_pan is not None:
            self._run("PCE" if self.continuous_pan else "PCD", retry=True)
        # the limit mode every time: a unit that rebooted or was reconfigured may be in another one
        self._limits = self._limits_in_force()
        if self.continuous_pan:
            # a slip ring: pan has no limits, its count wraps within one turn (the tilt's stay)
            self._limits = Limits(pan=motor.turn_limits(self._resolution.pan), tilt=self._limits.tilt)
        if self._user_limits:
            self._check_user_limits(self._user_limits)
        if any(s.any for s in self._settings.values()):
            self._motor = self._read_back_settings()
        self._stall.clear()
        self._motion()                           # position, and whether the head is at rest

    # ------------------------------------------------------------------ configured settings
    def _apply_settings(self) -> bool:
        """Put the configured step mode, upper and base speed and acceleration on the unit (port held
        by the caller); True when a step mode changed, so the resolution must be read again."""
        changed = False
        for axis, s in self._settings.items():
            letter = codec.axis_letter(axis)
            if s.step_mode is not None and self._step_mode(axis) != s.step_mode:
                self._run("W" + letter + s.step_mode, retry=True)
                changed = True
            # upper bound first: a base speed must fit under it
            for op, value in (("U", s.upper_speed), ("B", s.base_speed), ("A", s.acceleration)):
                if value is not None:
                    self._run(letter + op, value, retry=True)
        return changed

    def _step_mode(self, axis: str) -> str:
        ok = self._run("W" + codec.axis_letter(axis), retry=True)
        mode = motor.step_mode_letter(ok.value)
        if mode is None:
            raise ProtocolError(f"FLIR PTU: can't tell the {axis} step mode from the reply to "
                                f"W{codec.axis_letter(axis)}: {ok.text!r}")
        return mode

    def _read_back_settings(self) -> dict[str, dict]:
        """The unit's step mode, base and upper speed and acceleration per axis; a configured value it
        doesn't report is a ``ProtocolError`` naming it (the unit would run on its own values)."""
        out = {}
        for axis, s in self._settings.items():
            letter = codec.axis_letter(axis)
            got = {"step_mode": motor.STEP_MODE_NAMES[self._step_mode(axis)],
                   "base_speed": self._number(letter + "B", confirm=True),
                   "upper_speed": self._number(letter + "U", confirm=True),
                   "acceleration": self._number(letter + "A", confirm=True)}
            wanted = {"step_mode": None if s.step_mode is None else motor.STEP_MODE_NAMES[s.step_mode],
                      "base_speed": s.base_speed, "upper_speed": s.upper_speed, "acceleration": s.acceleration}
            for key, value in wanted.items():
                if value is not None and got[key] != value:
                    raise ProtocolError(f"FLIR PTU: the {axis} {key} was set to {value} but the unit reports "
                                        f"{got[key]}", key)
            out[axis] = got
        return out

    def motor_settings(self) -> dict[str, dict]:
        """Per axis, read from the unit now: ``step_mode`` ("full".."auto"), ``base_speed``,
        ``upper_speed`` (steps/s) and ``acceleration`` (steps/s^2)."""
        with self.t.exchange():
            self._ensure_ready()
            return {axis: {"step_mode": motor.STEP_MODE_NAMES[self._step_mode(axis)],
                           "base_speed": self._number(codec.axis_letter(axis) + "B"),
                           "upper_speed": self._number(codec.axis_letter(axis) + "U"),
                           "acceleration": self._number(codec.axis_letter(axis) + "A")} for axis in AXES}

    def _set_user_limits(self, wanted: dict[str, tuple[int, int]]) -> None:
        """The configured limits as the unit's own (``PNU``.. then ``LU``); port held by the caller."""
        for axis, (lo, hi) in wanted.items():
            f_lo, f_hi = getattr(self._factory_limits, axis)
            if not f_lo <= lo < hi <= f_hi:
                raise ConfigError(f"user_limits: the {axis} limits [{lo}, {hi}] are outside the unit's factory "
                                  f"{axis} range [{f_lo}, {f_hi}] (in its current step mode)", "user_limits")
            letter = codec.axis_letter(axis)
            self._run(letter + "NU", lo, retry=True)
            self._run(letter + "XU", hi, retry=True)
        self._run("LU", retry=True)

    def _check_user_limits(self, wanted: dict[str, tuple[int, int]]) -> None:
        if self.limit_mode != "U":
            raise ProtocolError(f"FLIR PTU: LU was sent but the unit reports limit mode {self.limit_mode!r}")
        for axis, pair in wanted.items():
            if getattr(self._limits, axis) != pair:
                raise ProtocolError(f"FLIR PTU: the {axis} user limits were set to {list(pair)} but the unit "
                                    f"reports {list(getattr(self._limits, axis))}", "user_limits")

    def set_step_mode(self, pan: str | None = None, tilt: str | None = None) -> None:
        """Change the step mode ("full", "half", "quarter", "eighth", "auto") of either axis; the
        resolution, limits and speed bounds are read again, and a reconnect keeps the new mode."""
        modes = motor.parse(step_mode=[pan, tilt])
        with self.t.exchange():
            self._ensure_ready()
            for axis in AXES:
                if modes[axis].step_mode is not None:
                    self._settings[axis] = dataclasses.replace(self._settings[axis], step_mode=modes[axis].step_mode,
                                                               base_speed=None, upper_speed=None, acceleration=None)
            self._init_link(full=True)

    def _limits_in_force(self) -> Limits:
        """Read the limit mode (``L``) and, in user-limit mode, the user limits. Port held by the caller."""
        try:
            ok = self._run("L", retry=True)
        except UnitError:
            # firmware without the L query: its only limits are the factory ones it enforces
            self.limit_mode = "E"
            return self._factory_limits
        mode = _limit_mode(ok.value or "")
        if mode is None:
            raise ProtocolError(f"FLIR PTU: can't tell the limit mode from the reply to L: {ok.text!r}")
        self.limit_mode = mode
        if mode != "U":
            return self._factory_limits
        user = {}
        for a in AXES:
            letter = codec.axis_letter(a)
            lo, hi = (self._number(letter + "NU", confirm=True), self._number(letter + "XU", confirm=True))
            f_lo, f_hi = getattr(self._factory_limits, a)
            lo, hi = max(lo, f_lo), min(hi, f_hi)      # the unit never goes past its factory range
            if not lo <= hi:
                raise ProtocolError(f"the unit reported empty {a} user limits [{lo}, {hi}]")
            user[a] = (lo, hi)
        return Limits(pan=user["pan"], tilt=user["tilt"])

    def _limits_name(self) -> str:
        return {"U": "user limits", "D": "factory range (unit limits disabled)"}.get(self.limit_mode,
                                                                                   "unit's limits")

    def _drain(self, max_wait: float, quiet: float = 0.12) -> None:
        """Read and drop whatever the unit sends (banner, stale replies) until it is quiet."""
        end = time.monotonic() + max_wait
        buf = b""
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            chunk = self.t.read(4096, min(quiet, left))
            if not chunk:
                break
            buf += chunk
            if b"Initializing" in buf and buf.endswith((b"\r", b"\n")):
                break
        buf += self.t.reset_input()
        if buf:
            frames = self._scan(buf)
            self.banners += sum(isinstance(f, Banner) for f in frames)
            self.noise_bytes += len(buf)

    # ================================================================== one command
    def _confirming(self) -> bool:
        return self.confirm if self.confirm is not None else self._suspect_left > 0

    def _suspect(self) -> None:
        """A sign that the line corrupts data: confirm numeric replies for a while."""
        self._suspect_left = 400

    def _ensure_ready(self, init_first: bool = True) -> None:
        if not self._open:
            raise UnavailableError(f"the FLIR PTU on {self.t.url} is closed")
        reopened = self.t.ensure_open(self.reply_timeout)
        if self._initializing or not init_first:
            # (a halt goes out before the bring-up: stopping comes first, the modes after)
            self._need_init = self._need_init or reopened     # finish this bring-up; redo it after
            return
        if reopened or self._need_init:
            # a new link, or the unit rebooted: its modes may be the power-up ones; re-read before anything else
            self._init_link(full=False)

    def _run(self, command: str, argument=None, *, retry: bool, timeout: float | None = None,
             priority: bool = False, init_first: bool = True) -> Ok:
        """Send one command and return its ``Ok``; unit refusals become ``UnitError``/``LimitError``.

        ``retry`` allows resending after a resync (queries and idempotent commands only).
        """
        wire = codec.encode(command, argument)
        name = wire.decode("ascii").strip()
        if self.address is not None:
            wire = f"_{self.address} ".encode() + wire
        attempts = 1 + (self.retries if retry else 0)
        with self.t.exchange(priority=priority):
            for attempt in range(attempts):
                last = attempt == attempts - 1
                try:
                    self._ensure_ready(init_first)
                    self.commands += 1
                    if self._suspect_left > 0:
                        self._suspect_left -= 1
                    frame = self._transact(wire, name, timeout or self.reply_timeout)
                except (CommandTimeout, _BadReply) as e:
                    self._note(e)
                    self._suspect()
                    if last or self._halt_waiting(priority):
                        raise
                    self.retried += 1
                    self._resync()
                    continue
                except UnavailableError as e:
                    self._note(e)
                    if last or not self._open or self._halt_waiting(priority):
                        raise
                    self.retried += 1
                    continue
                if isinstance(frame, Error):
                    if frame.kind in ("illegal_command", "other") and retry and not last:
                        # a valid command called illegal, or an error text we don't know: either
                        # direction of the line garbled it (no checksum); an idempotent command may go again
                        self._suspect()
                        self.retried += 1
                        self._resync()
                        continue
                    self.unit_errors += 1
                    raise self._refusal(name, frame)
                self.last_ok = time.time()
                return frame
        raise AssertionError("unreachable")  # pragma: no cover

    def _halt_waiting(self, priority: bool) -> bool:
        # a halt queued for the port goes before our retries (and their resync drains)
        return not priority and self.t.priority_waiting

    def _transact(self, wire: bytes, name: str, timeout: float):
        """Flush, write, and read until a reply frame (Ok or Error) or the deadline."""
        self._scan(self.t.reset_input())         # stale bytes may hold a limit hit that came between replies
        self.t.write(wire)
        start = time.monotonic()
        deadline = start + timeout
        buf = b""
        while True:
            used, frame = codec.decode(buf)
            if used == 0:
                left = deadline - time.monotonic()
                if left <= 0:
                    used, frame = codec.decode(buf, final=True) if buf else (0, None)
                    if isinstance(frame, (Ok, Error)) and self._is_ours(frame, name):
                        return frame
                    got = f"; got {buf[:60]!r}" if buf else self.t.silence_hint()
                    raise CommandTimeout(f"FLIR PTU: no reply to {name} within {timeout:.2f} s{got}")
                buf += self.t.read(4096, left)
                continue
            chunk, buf = buf[:used], buf[used:]
            if frame is None:
                if chunk.strip(b"\r\n \t\x00"):
                    # a whole line that isn't a frame, after our command: most likely our reply,
                    # corrupted. Give a real reply a short grace, then call it bad.
                    self.noise_bytes += len(chunk)
                    self._suspect()
                    deadline = min(deadline, time.monotonic() + self._grace())
                continue
            if isinstance(frame, Async):
                self._async(frame.code)
                continue
            if isinstance(frame, Banner):
                self.banners += 1
                self._need_init = True             # the unit has rebooted: its modes are the power-up ones
                continue
            for code in frame.asyncs:
                self._async(code)
            if not self._is_ours(frame, name):
                self.noise_bytes += len(chunk)
                self._suspect()
                deadline = min(deadline, time.monotonic() + self._grace())
                continue
            return frame

    # ------------------------------------------------------------------ unsolicited codes
    def _scan(self, buf: bytes) -> list:
        """The frames in bytes we are about to drop, their async codes noted."""
        if not buf:
            return []
        frames, _ = codec.decode_all(buf, final=True)
        for f in frames:
            if isinstance(f, Async):
                self._async(f.code)
            else:
                for code in getattr(f, "asyncs", ()):
                    self._async(code)
        return frames

    def _async(self, code: str) -> None:
        self.async_codes += 1
        if self._in_reset:
            return
        axis = {"P": "pan", "T": "tilt"}.get(code[1:])
        kind = _NOTICE_KINDS.get(code, "other")
        position = None
        if axis is not None and self._last_position is not None:
            position = self._last_position[AXES.index(axis)]
        side = self._side(axis, position) if kind == "limit_hit" else None
        if kind == "limit_hit":
            self.limit_hits += 1
        notice = Notice(kind, axis, side, code, time.time(), position)
        with self._notices_lock:
            self._notices.append(notice)
        callback = self.on_notice
        if callback is not None:
            try:
                callback(notice)
            except Exception:    # a listener's bug must not break the command that read the code
                pass

    def _side(self, axis: str | None, position: int | None) -> str | None:
        """Which limit an axis hit: the way it was last sent, else the nearer factory limit."""
        if axis is None:
            return None
        heading = self._heading.get(axis, 0)
        if heading:
            return "max" if heading > 0 else "min"
        if position is not None and self._factory_limits is not None:
            lo, hi = getattr(self._factory_limits, axis)
            return "max" if hi - position <= position - lo else "min"
        return None

    def notices(self) -> list[Notice]:
        """What the unit said by itself since the last call (limit hits first of all), oldest first."""
        with self._notices_lock:
            out = list(self._notices)
            self._notices.clear()
        return out

    def _grace(self) -> float:
        # long enough for a verbose reply line at the link's baud rate
        return 0.05 + 120 * 10 / max(self.t.baudrate, 300)

    def _is_ours(self, frame, name: str) -> bool:
        """A reply with echoed text must echo our command (else it's stale or corrupted)."""
        if not frame.echo:
            return True
        if not any(c.isalnum() for c in frame.echo):
            self._suspect()                      # line noise in front of the reply, not an echo
            return True
        echoed = frame.echo.split()[-1].upper() if frame.echo.split() else ""
        if echoed == name.upper():
            self._need_init = self._need_init or name not in ("ED",)   # echo is on: the unit lost our modes
            return True
        return False

    def _resync(self) -> None:
        """After a timeout or a bad reply: a bare delimiter ends any half-received token, then drain."""
        self.resyncs += 1
        try:
            self.t.write(codec.DELIM)
            self._drain(0.5, quiet=0.08)
        except UnavailableError:
            pass                                 # the next attempt reopens

    def _note(self, e: Exception) -> None:
        self.errors += 1
        if isinstance(e, CommandTimeout):
            self.timeouts += 1
        self.last_error = str(e)

    def _refusal(self, name: str, frame: Error) -> PanTiltError:
        self.errors += 1
        self.last_error = f"{name}: {frame.message}"
        if frame.kind in ("max_position", "min_position", "speed"):
            cmd = codec.parse_command(name)
            requested = codec.parse_int(cmd.argument) if cmd is not None else None
            limit = None if frame.limit is None else int(frame.limit)
            axis = frame.axis or (cmd.axis if cmd is not None else None)
            known = getattr(self._limits, axis, None) if axis and self._limits else None
            if frame.kind == "max_position":
                limits = (known[0] if known else None, limit)
            elif frame.kind == "min_position":
                limits = (limit, known[1] if known else None)
            else:
                limits = self._speed_bounds.get(axis)
            return LimitError(f"the FLIR PTU refused {name}: {frame.message}", axis, requested, limits)
        return UnitError(f"the FLIR PTU refused {name}: {frame.message}")

    # ------------------------------------------------------------------ numeric queries
    def _number(self, command: str, *, confirm: bool | None = None, integer: bool = True, rate: float = 0.0):
        """A numeric query; confirmed by agreeing re-reads when asked or when the line is suspect.

        ``rate`` (steps/s) is how fast the value may legitimately change between reads
        (a moving axis): then two consecutive reads must agree within what the axis
        could have moved; a value at rest must come back the same twice.
        """
        def read():
            for attempt in range(1 + self.retries):
                ok = self._run(command, retry=True)
                bad = _implausible(ok)
                if bad is None:
                    return ok.number, time.monotonic()
                self._suspect()
                if attempt == self.retries:
                    raise _BadReply(f"FLIR PTU: the reply to {command} {bad}: {ok.text!r}")
                self.retried += 1

        v, t = read()
        if not (confirm or (confirm is None and self._confirming())):
            return self._settle(command, v, integer, rate)
        eps = 0.5 if integer else 1e-9 * max(1.0, abs(v))
        seen = [v]
        prior = self._rest_values.get(command) if rate == 0 else None
        for _ in range(5):
            v2, t2 = read()
            self.confirmed += 1
            if rate > 0:
                # dt is capped so that a slow (retried) read can't widen the window to any value
                if abs(v2 - v) <= rate * min(t2 - t, 0.06) + eps:
                    return self._settle(command, v2, integer, rate)
            else:
                agree = sum(abs(v2 - x) <= eps for x in seen) + 1
                # at rest, a value that contradicts the last one read needs a third witness
                need = 3 if prior is not None and abs(v2 - prior) > eps else 2
                if agree >= need:
                    return self._settle(command, v2, integer, rate)
            seen.append(v2)
            v, t = v2, t2
        raise ProtocolError(f"FLIR PTU: replies to {command} keep disagreeing ({', '.join(f'{x:g}' for x in seen)}); "
                            f"the line corrupts data")

    def _settle(self, command: str, v: float, integer: bool, rate: float):
        if rate == 0:
            self._rest_values[command] = v
        return int(round(v)) if integer else v

    @property
    def _maybe_moving(self) -> bool:
        return self._maybe_moving_flag

    @_maybe_moving.setter
    def _maybe_moving(self, value: bool) -> None:
        if value:
            self._rest_values.clear()            # a motion command: old positions are no prior
        self._maybe_moving_flag = value

    def _rate(self, axis: str) -> float:
        """How fast a read of ``axis`` may change: 0 when the head is known to be at rest."""
        return self._max_rate(axis) if self._maybe_moving else 0.0

    def _max_rate(self, axis: str) -> float:
        return float(self._speed_bounds.get(axis, (0, 0))[1]) * 1.2

    # ================================================================== motion
    def _round(self, *commands: str) -> list:
        """The numeric queries ``commands`` read in one hold of the port.

        A halt waiting for the port goes between two of them rather than after all (four queries
        are ~40 ms at 9600 baud, the halt frame 2 ms); a round a halt came into is read again from
        its start, since what it read before the halt says nothing of the head after it.
        """
        rates = {"PP": "pan", "TP": "tilt"}
        with self.t.exchange():
            for _ in range(3):
                values = []
                for command in commands:
                    if self.t.yield_to_priority() and values:
                        break
                    axis = rates.get(command)
                    values.append(self._number(command, rate=0.0 if axis is None else self._rate(axis)))
                else:
                    return values
            # halts one after another: the round is read once more, to its end (the halts went first)
            return [self._number(c, rate=0.0 if rates.get(c) is None else self._rate(rates[c])) for c in commands]

    def position(self) -> tuple[int, int]:
        p, t = self._round("PP", "TP")
        self._last_position = (p, t)
        return p, t

    def targets(self) -> tuple[int, int]:
        """The unit's desired (target) position per axis (the ``PO``/``TO`` query)."""
        po, to = self._round("PO", "TO")
        return po, to

    def _check_position(self, axis: str, value) -> int:
        steps = _whole(value, f"{axis} target")
        lo, hi = getattr(self.limits(), axis)
        if not lo <= steps <= hi:
            raise LimitError(f"{axis} target {steps} steps is outside the {self._limits_name()} [{lo}, {hi}]",
                             axis, steps, (lo, hi))
        return steps

    def _head_towards(self, axis: str, target: int) -> None:
        if self._last_position is not None:
            here = self._last_position[AXES.index(axis)]
            if target != here:
                self._heading[axis] = 1 if target > here else -1

    def _leave_velocity_mode(self) -> None:
        if self._velocity_mode:
            self._run("CI", retry=True)
            self._velocity_mode = False
            for axis, v in self._speeds.items():
                self._run(codec.axis_letter(axis) + "S", v, retry=True)

    def move_to(self, pan: int | None = None, tilt: int | None = None) -> None:
        targets = {a: self._check_position(a, v) for a, v in (("pan", pan), ("tilt", tilt)) if v is not None}
        if not targets:
            return
        with self.t.exchange():
            self._leave_velocity_mode()
            started = []
            for axis, steps in targets.items():
                self._maybe_moving = True
                self._head_towards(axis, steps)
                try:
                    self._run(codec.axis_letter(axis) + "P", steps, retry=True)    # absolute: idempotent
                except (LimitError, UnitError):
                    # the unit refused an axis the driver thought in range (its limits changed under us):
                    # the request as a whole is refused, so an axis it already started must not go on
                    for a in started:
                        try:
                            self._run("H" + codec.axis_letter(a), retry=True)
                        except PanTiltError:
                            pass
                    raise
                started.append(axis)
        self._stall.clear()

    def move_by(self, pan: int = 0, tilt: int = 0) -> None:
        deltas = {a: _whole(v, f"{a} offset") for a, v in (("pan", pan), ("tilt", tilt))}
        deltas = {a: d for a, d in deltas.items() if d}
        if not deltas:
            return
        lim = self.limits()
        with self.t.exchange():
            self._leave_velocity_mode()
            plan = {}
            for axis, d in deltas.items():
                base = self._number(codec.axis_letter(axis) + "O")     # the target the offset adds to
                new = base + d
                lo, hi = getattr(lim, axis)
                if axis == "pan" and self.continuous_pan:
                    new = (new - lo) % (hi - lo + 1) + lo               # any offset turns; the count wraps
                elif not lo <= new <= hi:
                    raise LimitError(f"{axis} offset {d:+d} steps from {base} would reach {new}, outside the "
                                     f"{self._limits_name()} [{lo}, {hi}]", axis, new, (lo, hi))
                plan[axis] = (base, d, new)
            for axis, (base, d, new) in plan.items():
                self._maybe_moving = True
                self._heading[axis] = 1 if d > 0 else -1
                self._relative(axis, base, d, new)
        self._stall.clear()

    def _relative(self, axis: str, base: int, d: int, new: int) -> None:
        """Send ``PO``/``TO`` once. If the reply is lost, read the target back instead of resending."""
        cmd = codec.axis_letter(axis) + "O"
        try:
            self._run(cmd, d, retry=False)
            return
        except (CommandTimeout, _BadReply, UnavailableError, UnitError) as e:
            # (an error line may be a garbled "*": no checksum; the target tells whether it happened)
            failure = e
        try:
            now = self._number(cmd, confirm=True)
        except PanTiltError:
            raise type(failure)(f"{failure}; {cmd}{d:+d} was not resent (a relative move is not idempotent) "
                                f"and the {axis} target could not be read back") from failure
        if now == new:
            self.relative_verified += 1
            return
        if now == base:
            if isinstance(failure, UnitError):
                raise failure                    # the unit did refuse it
            raise type(failure)(f"{failure}; {cmd}{d:+d} was not resent (a relative move is not idempotent): "
                                f"the {axis} target is still {base}") from failure
        raise ProtocolError(f"{cmd}{d:+d}: the {axis} target is {now}, neither {base} nor {new}; "
                            f"not resent") from failure

    def velocity(self, pan: float = 0.0, tilt: float = 0.0) -> None:
        speeds = {}
        for axis, v in (("pan", pan), ("tilt", tilt)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise LimitError(f"{axis} velocity must be a finite number of steps/s, not {v!r}", axis, v, None)
            n = int(round(v))
            lo, hi = self.speed_bounds()[axis]
            if abs(n) > hi or 0 < abs(n) < lo:
                raise LimitError(f"{axis} velocity {v:g} steps/s is outside the unit's speed bounds: "
                                 f"0 or {lo}..{hi} in either direction", axis, v, (lo, hi))
            speeds[axis] = n
        with self.t.exchange():
            if self.limit_mode == "D" and any(speeds.values()):
                self._refuse_past_hard_range(speeds)
            if not self._velocity_mode:
                if not any(speeds.values()):
                    # already stopped in position mode: stopping needs no mode change
                    self._run("H", retry=True)
                    return
                self._run("CV", retry=True)
                self._velocity_mode = True
            self._maybe_moving = True
            for axis, n in speeds.items():
                if n:
                    self._heading[axis] = 1 if n > 0 else -1
                self._run(codec.axis_letter(axis) + "S", n, retry=True)
        self._stall.clear()

    def _refuse_past_hard_range(self, speeds: dict[str, int]) -> None:
        """Limits disabled: the unit would run on into its hard stop. Refuse a velocity that points
        further out of the factory range from where the head is now (port held by the caller)."""
        pos = {"pan": self._number("PP", rate=self._rate("pan")), "tilt": self._number("TP", rate=self._rate("tilt"))}
        for axis, n in speeds.items():
            lo, hi = getattr(self._factory_limits, axis)
            if (n > 0 and pos[axis] >= hi) or (n < 0 and pos[axis] <= lo):
                bound = hi if n > 0 else lo
                raise LimitError(f"{axis} velocity {n:+d} steps/s points past the factory {axis} limit {bound} "
                                 f"(the head is at {pos[axis]}; unit limits are disabled, so only its hard "
                                 f"stop would end the move)", axis, n, (lo, hi))

    def halt(self) -> None:
        with self.t.exchange(priority=True):
            self._run("H", retry=True, priority=True, init_first=False)

    def set_speed(self, pan: float | None = None, tilt: float | None = None) -> None:
        values = {}
        for axis, v in (("pan", pan), ("tilt", tilt)):
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise LimitError(f"{axis} speed must be a finite number of steps/s, not {v!r}", axis, v, None)
            n = int(round(v))
            lo, hi = self.speed_bounds()[axis]
            if not max(lo, 1) <= n <= hi:
                raise LimitError(f"{axis} speed {v:g} steps/s is outside the unit's speed bounds "
                                 f"[{max(lo, 1)}, {hi}]", axis, v, (max(lo, 1), hi))
            values[axis] = n
        with self.t.exchange():
            for axis, n in values.items():
                self._speeds[axis] = n
                if not self._velocity_mode:      # in velocity mode PS is a velocity: applied on leaving it
                    self._run(codec.axis_letter(axis) + "S", n, retry=True)

    def set_acceleration(self, pan: float | None = None, tilt: float | None = None) -> None:
        values = {}
        for axis, v in (("pan", pan), ("tilt", tilt)):
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or round(v) < 1:
                raise LimitError(f"{axis} acceleration must be at least 1 step/s^2, not {v!r}", axis, v, (1, None))
            values[axis] = int(round(v))
        with self.t.exchange():
            for axis, n in values.items():
                self._run(codec.axis_letter(axis) + "A", n, retry=True)
                self._accels[axis] = n

    def speeds(self) -> dict[str, int]:
        """Desired speeds (``PS``/``TS`` queries): steps/s, signed in velocity mode."""
        with self.t.exchange():
            return {a: self._number(codec.axis_letter(a) + "S") for a in AXES}

    # ------------------------------------------------------------------ moving or not
    def _motion(self) -> tuple[bool, tuple[int, int]]:
        """(moving, position) from one round of reads, holding the port once.

        Speeds or targets are read before the positions: a head that has stopped (or arrived) by then
        is reported stopped with its final position, never with one read just before it stopped.
        """
        with self.t.exchange():
            if self._velocity_mode:
                # in velocity mode the target means nothing: the current speed (PD/TD query) says it
                pd, td, pp, tp = self._round("PD", "TD", "PP", "TP")
                pos = (pp, tp)
                moving = bool(pd or td)
            else:
                po, to, pp, tp = self._round("PO", "TO", "PP", "TP")
                tgt, pos = (po, to), (pp, tp)
                moving = False
                now = time.monotonic()
                for axis, p, t in zip(AXES, pos, tgt):
                    if p == t:
                        self._stall.pop(axis, None)
                        continue
                    # not at its target: moving, unless it hasn't budged for a second (stalled, blocked)
                    seen = self._stall.get(axis)
                    if seen is None or seen[0] != p:
                        self._stall[axis] = (p, now)
                        moving = True
                    elif now - seen[1] < 1.0:
                        moving = True
            self._maybe_moving = moving
        self._last_position = pos
        return moving, pos

    def is_moving(self) -> bool:
        return self._motion()[0]

    def motion(self) -> tuple[bool, tuple[int, int]]:
        return self._motion()

    def wait(self, timeout: float = 60.0, poll: float = 0.05) -> tuple[int, int]:
        end = time.monotonic() + timeout
        while True:
            moving, pos = self._motion()
            if not moving:
                return pos
            if time.monotonic() > end:
                raise CommandTimeout(f"the head was still moving after {timeout:.1f} s (at {pos[0]}, {pos[1]})")
            time.sleep(poll)

    # ------------------------------------------------------------------ reset / home
    def reset(self) -> tuple[int, int]:
        """Recalibrate (``R``): the unit runs to each limit and homes to 0; blocks until it answers.

        The line is busy (and halt waits) for as long as that takes.
        """
        with self.t.exchange():
            self._maybe_moving = True
            self._in_reset = True
            try:
                self._run("R", retry=False, timeout=self.reset_timeout)
            finally:
                self._in_reset = False
            self._velocity_mode = False
            self._heading = {"pan": 0, "tilt": 0}
            return self.position()

    def home(self) -> None:
        """Move to (0, 0), the unit's home after reset."""
        self.move_to(0, 0)


def _check_settings(retries, confirm, reset_timeout) -> None:
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ConfigError(f"retries must be a whole number >= 0, not {retries!r}", "retries")
    if confirm not in (None, True, False):
        raise ConfigError(f"confirm must be true (always re-read numbers), false (never) or absent "
                          f"(while the line looks corrupt), not {confirm!r}", "confirm")
    if isinstance(reset_timeout, bool) or not isinstance(reset_timeout, (int, float)) \
            or not math.isfinite(reset_timeout) or reset_timeout <= 0:
        raise ConfigError(f"reset_timeout must be a positive number of seconds, not {reset_timeout!r}",
                          "reset_timeout")


def _implausible(ok: Ok) -> str | None:
    """Why a numeric reply can't be trusted (a line without checksum corrupts silently), or None."""
    if ok.number is None:
        return "has no number"
    if any(not 32 <= ord(c) < 127 for c in ok.value or ""):
        return "has corrupted characters"
    if not any(c.isalpha() for c in ok.value) and not codec.is_number(ok.value):
        return "is not a number"          # terse replies are the number alone
    return None


def _whole(value, what: str) -> int:
    """A whole number of steps from an int or an integral float; a clear refusal otherwise
    (a fraction is not rounded into a move nobody asked for)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):     # numpy ints and floats are numbers
        raise LimitError(f"{what} must be a whole number of steps, not {value!r}", what.split()[0], value, None)
    if not isinstance(value, numbers.Integral):
        if not math.isfinite(value):
            raise LimitError(f"{what} must be finite, not {value!r}", what.split()[0], value, None)
        if not float(value).is_integer():
            raise LimitError(f"{what} must be a whole number of steps, not {value!r}", what.split()[0], value, None)
    return int(value)


def _limit_mode(text: str) -> str | None:
    """"E", "U" or "D" from the reply to ``L`` ("Limit bounds are ENABLED ..."), or None."""
    low = text.lower()
    if "user" in low:
        return "U"
    if "disabled" in low:
        return "D"
    if "enabled" in low:
        return "E"
    return None
