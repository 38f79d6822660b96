"""What a configuration sets on a FLIR PTU at bring-up: step mode, speeds, acceleration, user limits.

Factory accelerations make a loaded stepper skip, and the step mode decides the
resolution, so these are put on the unit every time the driver brings it up (a
unit that rebooted is back in its power-up settings) and read back, so that a
value the unit didn't take is an error at bring-up, not a skipped step later.

``[heads.options]`` keys (each a single value for both axes, or ``[pan, tilt]``):

- ``step_mode``: "full", "half", "quarter", "eighth" or "auto" (``WP``/``WT``);
- ``base_speed``, ``upper_speed`` (steps/s, ``PB``/``TB``, ``PU``/``TU``) and
  ``acceleration`` (steps/s², ``PA``/``TA``), in the counts of the configured
  step mode;
- ``continuous_pan``: true on a slip-ring unit (``PCE``: pan turns without
  limits, its count wraps within one turn and a move goes the short way round),
  false to send ``PCD``; absent leaves the unit as it is;
- ``user_limits = true``: the head's ``[heads.limits]`` become the unit's own
  soft limits (``PNU``/``PXU``/``TNU``/``TXU``, then ``LU``), so the unit refuses
  what the service would.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

from calibration.result import STEP_MODE_COUNTS

from ..errors import ConfigError
from ..unit import limit_pair

AXES = ("pan", "tilt")
#: The configuration's names of the step modes and the letters ``W`` takes.
STEP_MODES = {"full": "F", "half": "H", "quarter": "Q", "eighth": "E", "auto": "A"}
STEP_MODE_NAMES = {v: k for k, v in STEP_MODES.items()}
#: Counts per half step (the power-up mode) by step-mode letter: the calibration's table, which
#: rescales a calibration made in another mode by the same factors.
COUNTS_PER_HALF_STEP = {letter: STEP_MODE_COUNTS[name] for name, letter in STEP_MODES.items()}
#: The option keys this module reads (the unit's ``CONFIG_OPTIONS`` include them).
KEYS = ("step_mode", "base_speed", "upper_speed", "acceleration", "user_limits", "continuous_pan")


@dataclass(frozen=True)
class AxisSettings:
    """What bring-up sets on one axis; None leaves the unit's own value."""
    step_mode: str | None = None       # a letter of STEP_MODES
    base_speed: int | None = None
    upper_speed: int | None = None
    acceleration: int | None = None

    @property
    def any(self) -> bool:
        return any(v is not None for v in (self.step_mode, self.base_speed, self.upper_speed, self.acceleration))


def _per_axis(key: str, value) -> tuple:
    if isinstance(value, (list, tuple)):
        if len(value) != 2:
            raise ConfigError(f"{key} must be one value for both axes or [pan, tilt], not {value!r}", key)
        return tuple(value)
    return value, value


def _step_mode(key: str, value) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or value.lower() not in STEP_MODES:
        raise ConfigError(f"{key} must be one of {', '.join(STEP_MODES)}, not {value!r}", key)
    return STEP_MODES[value.lower()]


def _count(key: str, value, least: int) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not float(value).is_integer() \
            or value < least:
        raise ConfigError(f"{key} must be a whole number >= {least} (steps/s, or steps/s^2 for acceleration), "
                          f"not {value!r}", key)
    return int(value)


def parse(step_mode=None, base_speed=None, upper_speed=None, acceleration=None) -> dict[str, AxisSettings]:
    """``{"pan": AxisSettings, "tilt": AxisSettings}`` from the options; ``ConfigError`` naming the key."""
    modes = _per_axis("step_mode", step_mode)
    bases = _per_axis("base_speed", base_speed)
    uppers = _per_axis("upper_speed", upper_speed)
    accels = _per_axis("acceleration", acceleration)
    out = {}
    for i, axis in enumerate(AXES):
        s = AxisSettings(_step_mode("step_mode", modes[i]), _count("base_speed", bases[i], 0),
                         _count("upper_speed", uppers[i], 1), _count("acceleration", accels[i], 1))
        if s.base_speed is not None and s.upper_speed is not None and s.base_speed > s.upper_speed:
            raise ConfigError(f"base_speed {s.base_speed} is above upper_speed {s.upper_speed} on the {axis} "
                              f"axis: the unit starts a move at its base speed and never exceeds its upper one",
                              "base_speed")
        out[axis] = s
    return out


def parse_user_limits(value) -> dict[str, tuple[int, int]] | bool | None:
    """``user_limits``: true (the head's configured limits, filled in by the registry), false/absent,
    or ``{"pan": (lo, hi), "tilt": (lo, hi)}`` (either axis) in steps."""
    if value is None or value is False:
        return None
    if value is True:
        return True
    if not isinstance(value, dict) or not value or set(value) - set(AXES):
        raise ConfigError(f"user_limits must be true (the head's limits) or false, not {value!r}", "user_limits")
    return {axis: limit_pair(pair, f"user_limits.{axis}") for axis, pair in value.items()}


def parse_continuous(value) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise ConfigError(f"continuous_pan must be true (a slip-ring unit: PCE) or false (PCD), not {value!r}",
                          "continuous_pan")
    return value


def turn_limits(resolution_rad: float) -> tuple[int, int]:
    """The counts a continuous axis reports, [-turn/2, turn/2), at this resolution (radians per step)."""
    import math
    turn = int(round(2 * math.pi / resolution_rad))
    return -(turn // 2), turn - turn // 2 - 1


def step_mode_letter(text: str | None) -> str | None:
    """The step mode in a reply to ``WP``/``WT`` ("H" terse, "Pan in HALF step mode" verbose), or None."""
    t = (text or "").strip().upper()
    if len(t) == 1 and t in STEP_MODE_NAMES:
        return t
    for name, letter in STEP_MODES.items():
        if name.upper() in t:
            return letter
    return None
