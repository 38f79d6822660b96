"""The device API every protocol offers, whatever the wire.

A unit speaks in its own step counts; ``Limits`` and ``Resolution`` tell how
they map to angles (nominally: the unit's own word; a calibration refines it).
Implementations: ``drivers.flir_ptu.unit.FlirPtuUnit``, ``drivers.pelco_d.unit.PelcoDUnit``;
``drivers.registry.open_unit`` builds one from a head's configuration.

Every method is thread-safe (one command on the wire at a time per port);
``halt`` goes ahead of anything waiting for the port.
"""

from __future__ import annotations

import abc
import collections
import math
import numbers
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from calibration.errors import ConfigError, reject_unknown_keys

from .errors import LimitError


@dataclass(frozen=True)
class Limits:
    """Inclusive position limits in steps."""
    pan: tuple[int, int]
    tilt: tuple[int, int]


def whole_steps(value, what: str, axis: str, limits: tuple | None = None) -> int:
    """``value`` as a whole number of steps: an int (numpy's too) or a float holding one. Anything else
    (a fraction, NaN, inf, a bool, text) is a ``LimitError`` naming ``what``: a fraction is refused,
    never rounded into a move nobody asked for."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or (
            not isinstance(value, numbers.Integral) and not (math.isfinite(value) and float(value).is_integer())):
        raise LimitError(f"{what} must be a whole number of steps, not {value!r}", axis, value, limits)
    return int(value)


def limit_pair(value, key: str) -> tuple[int, int]:
    """One axis's ``[min, max]`` in whole steps, min below max; ``ConfigError`` naming ``key`` otherwise."""
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ConfigError(f"{key} must be [min, max] in steps, not {value!r}", key) from None
    if any(isinstance(x, bool) or not isinstance(x, numbers.Integral) for x in (lo, hi)):
        raise ConfigError(f"{key} must be whole step counts [min, max], not {value!r}", key)
    if lo >= hi:
        raise ConfigError(f"{key} is inverted or empty: {lo} is not below {hi}", key)
    return int(lo), int(hi)


def parse_limits(value, default: "Limits", key: str = "limits") -> "Limits":
    """A head's limits from ``Limits``, ``{"pan": [min, max], "tilt": [min, max]}`` (an axis left out
    keeps ``default``'s) or ``(pan, tilt)``, each axis checked by :func:`limit_pair`; ``None`` is
    ``default``. What a protocol can't count (a turn on Pelco-D, 16 bits on VISCA) its driver adds."""
    if value is None:
        return default
    if isinstance(value, Mapping):
        reject_unknown_keys(dict(value), {"pan", "tilt"}, key)
        pan, tilt = value.get("pan", default.pan), value.get("tilt", default.tilt)
    elif isinstance(value, Limits):
        pan, tilt = value.pan, value.tilt
    else:
        try:
            pan, tilt = value
        except (TypeError, ValueError):
            raise ConfigError(f"{key} must be {{'pan': [min, max], 'tilt': [min, max]}}, not {value!r}",
                              key) from None
    return Limits(pan=limit_pair(pan, f"{key}.pan"), tilt=limit_pair(tilt, f"{key}.tilt"))


@dataclass(frozen=True)
class Resolution:
    """The unit's nominal radians per step, per axis (FLIR PR/TR; Pelco-D 0.01 degree)."""
    pan: float
    tilt: float

    @classmethod
    def from_arcsec(cls, pan_arcsec: float, tilt_arcsec: float) -> "Resolution":
        return cls(math.radians(pan_arcsec / 3600.0), math.radians(tilt_arcsec / 3600.0))


@dataclass(frozen=True)
class Frame:
    """One raw chunk on the wire, for diagnostics: ``direction`` is "tx" or "rx"."""
    time: float          # time.time()
    direction: str
    data: bytes

    def as_dict(self) -> dict:
        return {"time": self.time, "dir": self.direction, "hex": self.data.hex(" "),
                "text": self.data.decode("ascii", "backslashreplace")}


class FrameLog:
    """A ring buffer of recent raw frames (tx/rx with time), shared by a transport."""

    def __init__(self, maxlen: int = 200):
        self._frames: collections.deque[Frame] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()

    def add(self, direction: str, data: bytes) -> None:
        if data:
            with self._lock:
                self._frames.append(Frame(time.time(), direction, bytes(data)))

    def recent(self, n: int | None = None) -> list[Frame]:
        with self._lock:
            frames = list(self._frames)
        return frames if n is None else frames[-n:]


@dataclass(frozen=True)
class Notice:
    """Something the unit said by itself, between or inside replies (FLIR ``!P``, ``!T``, ``!D``...).

    ``kind`` is "limit_hit", "cable_disconnect", "position_trigger" or "speed_trigger";
    ``axis`` "pan"/"tilt" (None for the cable); ``side`` "min"/"max" for a limit hit when the
    driver can tell from the motion it commanded (else None); ``code`` as on the wire; ``time``
    is ``time.time()`` when the driver read it; ``position`` the axis's last known steps then.
    """
    kind: str
    axis: str | None
    side: str | None
    code: str
    time: float
    position: int | None = None

    def as_dict(self) -> dict:
        return {"kind": self.kind, "axis": self.axis, "side": self.side, "code": self.code, "time": self.time,
                "position": self.position}


@dataclass
class Health:
    """What a unit knows about its link."""
    connected: bool
    reconnects: int = 0
    commands: int = 0
    errors: int = 0
    timeouts: int = 0
    last_error: str | None = None
    last_ok: float | None = None          # time.time() of the last good reply
    extra: dict = field(default_factory=dict)


def check_option_keys(table, allowed, where: str, protocol: str) -> dict:
    """An options table as a dict; an unknown key is refused naming it and the keys ``protocol`` takes."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"[{where}] must be a table (a {protocol} unit takes {', '.join(allowed) or 'none'})",
                          where)
    for key in sorted(table):
        if key not in allowed:
            takes = f"takes {', '.join(allowed)}" if allowed else "takes no options"
            raise ConfigError(f"unknown key '{where}.{key}': a {protocol} unit {takes}", f"{where}.{key}")
    return dict(table)


def under(e: ConfigError, where: str) -> ConfigError:
    """The same refusal with its key under ``where`` (``tilt_offset`` -> ``heads[0].options.tilt_offset``)."""
    if not e.key:
        return ConfigError(f"{where}: {e}", where)
    key = f"{where}.{e.key}"
    text = str(e)
    return ConfigError(text.replace(e.key, key, 1) if text.startswith(e.key) else f"{key}: {text}", key)


class PanTiltUnit(abc.ABC):
    """A pan-tilt unit reached over a transport. Positions are in the unit's steps."""

    protocol: str = "?"

    #: The keys a service configuration's ``[heads.options]`` may give this protocol's units.
    CONFIG_OPTIONS: tuple[str, ...] = ()

    @classmethod
    def parse_options(cls, table, where: str = "options") -> dict:
        """Constructor keywords from a configuration's options table, checked now: ``ConfigError``
        naming ``where.key`` for an unknown key (with the keys this protocol takes) or a bad value."""
        table = check_option_keys(table, cls.CONFIG_OPTIONS, where, cls.protocol)
        try:
            return cls._config_kwargs(table)
        except ConfigError as e:
            raise under(e, where) from None

    @classmethod
    def _config_kwargs(cls, table: dict) -> dict:
        """The options table (known keys only) as constructor keywords; refuse bad values."""
        return table

    # -- link ----------------------------------------------------------------------------
    @abc.abstractmethod
    def open(self) -> None:
        """Open the link and bring the unit into a known mode (reads limits and resolution)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the port; safe to call twice."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    @abc.abstractmethod
    def health(self) -> Health:
        """Link health and counters."""

    @property
    @abc.abstractmethod
    def frames(self) -> FrameLog:
        """Recent raw frames on this unit's port."""

    #: the unit's ``drivers.transport.Transport`` (set by every subclass)
    transport = None

    #: Called with each :class:`Notice` as the driver reads it, on the reading thread and with the
    #: port held: hand it on (a queue, an event bus), don't call the unit from it.
    on_notice: Callable[[Notice], None] | None = None

    def notices(self) -> list[Notice]:
        """The notices read since the last call, oldest first (and forgotten here). Units whose
        protocol has no unsolicited messages always return []."""
        return []

    @property
    def position_source(self) -> str:
        """Where :meth:`position` comes from: "unit" (read from it), "estimated" (a unit that never
        answers: worked out from the commands sent) or "unknown" (such a unit before its first
        absolute move)."""
        return "unit"

    def exchange(self):
        """Hold this unit's port across several commands (reentrant): a halt from another thread goes
        out after them, never between them."""
        return self.transport.exchange()

    # -- what the unit is ------------------------------------------------------------------
    def speed_range(self) -> dict[str, tuple[float, float]] | None:
        """``{"pan": (slowest, fastest), "tilt": ...}``: the speeds (steps/s) the unit moves at, where it
        says (a FLIR's base and upper speeds: a velocity below the slowest is refused); None where it doesn't."""
        return None

    @abc.abstractmethod
    def limits(self) -> Limits:
        """Position limits in steps (read from the unit where it reports them)."""

    @abc.abstractmethod
    def resolution(self) -> Resolution:
        """Nominal radians per step (read from the unit where it reports them)."""

    # -- motion ----------------------------------------------------------------------------
    @abc.abstractmethod
    def position(self) -> tuple[int, int]:
        """Current (pan, tilt) in steps, read from the unit."""

    @abc.abstractmethod
    def move_to(self, pan: int | None = None, tilt: int | None = None) -> None:
        """Start an absolute move (steps); an axis given as None stays. Returns at once.

        Raises ``LimitError`` before anything is sent when a target is outside the limits.
        """

    @abc.abstractmethod
    def move_by(self, pan: int = 0, tilt: int = 0) -> None:
        """Start a relative move (steps). Never retried blindly (not idempotent)."""

    @abc.abstractmethod
    def velocity(self, pan: float = 0.0, tilt: float = 0.0) -> None:
        """Continuous move at signed speeds in steps/s (0 stops that axis)."""

    @abc.abstractmethod
    def halt(self) -> None:
        """Stop both axes now, ahead of anything queued for the port."""

    @abc.abstractmethod
    def set_speed(self, pan: float | None = None, tilt: float | None = None) -> None:
        """Top speed for position moves, steps/s."""

    @abc.abstractmethod
    def set_acceleration(self, pan: float | None = None, tilt: float | None = None) -> None:
        """Acceleration for moves, steps/s^2 (units that can't set it raise ``ProtocolError``)."""

    @abc.abstractmethod
    def is_moving(self) -> bool:
        """Whether either axis is moving (as the unit reports or as inferred from positions)."""

    def motion(self) -> tuple[bool, tuple[int, int]]:
        """(moving, (pan, tilt) steps) in one round of reads; when it says stopped, the position is the final
        one. Units whose motion check reads the position anyway override it, so a poll costs no second read."""
        moving = self.is_moving()
        return moving, self.position()

    def wait(self, timeout: float = 60.0, poll: float = 0.05) -> tuple[int, int]:
        """Block until the head has stopped; return the final position. ``CommandTimeout`` after ``timeout``."""
        from .errors import CommandTimeout
        end = time.monotonic() + timeout
        while True:
            if not self.is_moving():
                return self.position()
            if time.monotonic() > end:
                raise CommandTimeout(f"the head was still moving after {timeout:.1f} s")
            time.sleep(poll)

    # -- radians through the nominal step model ----------------------------------------------
    def move_to_angles(self, pan: float | None = None, tilt: float | None = None) -> None:
        """Absolute move to joint angles (radians) through the unit's nominal resolution."""
        from .errors import LimitError
        for axis, v in (("pan", pan), ("tilt", tilt)):
            # bool is an int (True would be a 1 rad move); NaN/inf would fail in round() with no axis named
            if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v)):
                raise LimitError(f"{axis} angle must be a finite number of radians, not {v!r}", axis, v, None)
        r = self.resolution()
        self.move_to(None if pan is None else round(pan / r.pan), None if tilt is None else round(tilt / r.tilt))

    def position_angles(self) -> tuple[float, float]:
        """Current (pan, tilt) radians through the nominal resolution."""
        r = self.resolution()
        p, t = self.position()
        return p * r.pan, t * r.tilt
