"""A FLIR / Directed Perception PTU (D46, E46, D48E, D300, PTU-5 ASCII protocol) as a ``PanTiltUnit``.

What this driver does about the complaints collected in
``shared/reference/protocols.md`` §4.1 and §4.4:

- known mode: on open (and after every reopen, or a banner that says the unit
  rebooted) it drains the banner and sends ``ED`` and ``FT``, but parses every
  reply as if echo and verbose could still be on (:func:`codec.decode`);
- one command on the wire at a time (``Transport.exchange``), input flushed
  before each, a deadline per command (``CommandTimeout`` naming it), banners
  and garbage skipped; except a round of reads (the poll's ``PO TO PP TP``),
  written at once and answered in order, replies kept in step when a halt
  comes in the middle of it (``queries.py``, ``link.py``);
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
import math
import threading

from . import settings as motor
from .bringup import FlirBringUp
from .link import FlirLink
from .motion import FlirMotion
from .queries import FlirQueries
from ..errors import ConfigError, UnavailableError
from ..unit import FrameLog, Health, Limits, Notice, PanTiltUnit, Resolution


class FlirPtuUnit(FlirBringUp, FlirMotion, FlirQueries, FlirLink, PanTiltUnit):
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
        #: a round's queries go out in one write (off after three rounds the unit didn't answer so)
        self.batching = True
        self._batch_failures = 0
        self._owed = 0                           # replies still to come for a round that gave way to a halt
        # health counters
        self.commands = self.errors = self.timeouts = 0
        self.retried = self.resyncs = self.async_codes = self.banners = self.noise_bytes = 0
        self.unit_errors = self.confirmed = self.relative_verified = self.limit_hits = 0
        self.batched_rounds = self.batch_fallbacks = self.owed_skipped = 0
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
        self._owed = 0
        self.batching, self._batch_failures = True, 0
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
                   "batching": self.batching, "batched_rounds": self.batched_rounds,
                   "batch_fallbacks": self.batch_fallbacks, "owed_skipped": self.owed_skipped,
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

    def speed_range(self) -> dict[str, tuple[float, float]]:
        return {axis: (float(lo), float(hi)) for axis, (lo, hi) in self.speed_bounds().items()}

    def _require_info(self) -> None:
        if self._limits is None:
            raise UnavailableError("the FLIR PTU has not been opened yet (limits and resolution are read on open)")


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
