"""How a Pelco-D unit behaves, which the protocol can't tell: how it counts, what it answers, its limits.

Units differ (``shared/reference/protocols.md`` 2.2, 2.3, 4.4): tilt zero and
sign are vendor-specific, some count pan or tilt the other way, many never
answer. One validator serves the driver's constructor, a service
configuration's ``[heads.options]`` (through ``PelcoDUnit.parse_options``) and
a simulator rig's ``[head.options]`` (the unit itself behaving so), so the
three accept the same keys and values and refuse the same mistakes, naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ConfigError
from ..unit import Limits, check_option_keys, parse_limits, under
from . import codec as c

DEFAULT_LIMITS = Limits(pan=(-18000, 17999), tilt=(-9000, 9000))
REPLY_MODES = ("general", "extended-only", "none")
DEFAULT_MAX_SPEED = 10000.0          # steps/s (100 deg/s) at 0x40 turbo: a typical dome's top pan speed

#: What a unit is like (the rig of a simulated one takes these).
UNIT_KEYS = ("tilt_convention", "tilt_offset", "pan_direction", "tilt_direction", "replies")
#: What a configuration may tell the driver about its unit: the above, and how fast it moves
#: (speed bytes, and a silent unit's position estimate).
CONFIG_KEYS = UNIT_KEYS + ("max_speed", "acceleration")


@dataclass(frozen=True)
class Behaviour:
    """The wire conventions of one unit: pan and tilt steps <-> wire, and what it answers."""
    pan: c.AxisConvention = c.AxisConvention()
    tilt: c.AxisConvention = c.AxisConvention()
    replies: str = "general"

    @property
    def silent(self) -> bool:
        return self.replies == "none"


def behaviour(tilt_convention="wrap", tilt_offset=None, pan_direction=1, tilt_direction=1,
              replies="general") -> Behaviour:
    """Validate the unit keys; ``ConfigError`` naming the key (undotted) on a bad value."""
    pan_d = direction(pan_direction, "pan_direction")
    tilt_d = direction(tilt_direction, "tilt_direction")
    if isinstance(tilt_convention, c.AxisConvention):
        if tilt_offset is not None:
            raise ConfigError("tilt_offset is given twice: in the tilt_convention and beside it", "tilt_offset")
        tilt = c.AxisConvention(tilt_convention.kind, tilt_convention.offset, tilt_d * tilt_convention.direction)
    else:
        if tilt_convention not in ("wrap", "offset"):
            raise ConfigError(f"tilt_convention must be 'wrap' (negative tilt is 36000 - x on the wire) or "
                              f"'offset' (wire = tilt + tilt_offset), not {tilt_convention!r}", "tilt_convention")
        if tilt_offset is not None and tilt_convention != "offset":
            raise ConfigError(f"tilt_offset {tilt_offset!r} is only used with tilt_convention = 'offset' "
                              f"(this unit's is {tilt_convention!r})", "tilt_offset")
        offset = 9000 if tilt_offset is None else tilt_offset
        if isinstance(offset, bool) or not isinstance(offset, int) or not 0 <= offset < c.WIRE_TURN:
            raise ConfigError(f"tilt_offset must be the wire value (0..35999, hundredths of a degree) of "
                              f"tilt 0, not {offset!r}", "tilt_offset")
        tilt = c.AxisConvention(tilt_convention, offset, tilt_d)
    return Behaviour(c.AxisConvention("wrap", direction=pan_d), tilt, replies_mode(replies))


def direction(value, key: str) -> int:
    if isinstance(value, bool) or value not in (1, -1):
        raise ConfigError(f"{key} must be 1 or -1 (-1: the unit counts this axis the other way), "
                          f"not {value!r}", key)
    return int(value)


def replies_mode(value) -> str:
    """``True`` / ``False`` (a unit that answers, or never does) or one of :data:`REPLY_MODES`."""
    if value is True:
        return "general"
    if value is False:
        return "none"
    if value not in REPLY_MODES:
        raise ConfigError(f"replies must be true, false or one of {', '.join(REPLY_MODES)}, not {value!r}",
                          "replies")
    return value


def positive(value, key: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{key} must be a positive number of {what}, not {value!r}", key)
    return float(value)


def unit_behaviour(table, where: str) -> Behaviour:
    """A rig's ``[head.options]``: the unit keys only, validated, keys named under ``where``."""
    table = check_option_keys(table, UNIT_KEYS, where, "pelco-d")
    try:
        return behaviour(**table)
    except ConfigError as e:
        raise under(e, where) from None


def limits_from(value, tilt: c.AxisConvention) -> Limits:
    """The head's limits (Pelco-D can't report them) from ``Limits``, ``{"pan": [lo, hi], "tilt": ...}``
    or ``(pan, tilt)``; refused when inverted, a turn or wider, or not writable in ``tilt``'s convention."""
    lim = parse_limits(value, DEFAULT_LIMITS)
    out = {}
    for axis in ("pan", "tilt"):
        lo, hi = getattr(lim, axis)
        if hi - lo >= c.WIRE_TURN:
            raise ConfigError(f"limits.{axis} [{lo}, {hi}] spans a turn or more: Pelco-D positions "
                              f"(0..35999 hundredths of a degree) could not be told apart", f"limits.{axis}")
        out[axis] = (lo, hi)
    sendable = tilt.sendable()
    if sendable is not None:
        lo, hi = out["tilt"]
        if lo < sendable[0] or hi > sendable[1]:
            raise ConfigError(f"limits.tilt [{lo}, {hi}] can't be sent with tilt_offset {tilt.offset}"
                              f"{' and tilt_direction -1' if tilt.direction == -1 else ''} "
                              f"(wire 0..35999 is {sendable[0]}..{sendable[1]})", "limits.tilt")
    return Limits(**out)
