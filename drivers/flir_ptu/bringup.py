"""A FLIR PTU brought into a known mode: terse, no echo, the configured motor settings, step mode,
user limits and continuous pan, and what the unit then reports (resolution, limits, speed bounds)
read back (a mixin of :class:`~drivers.flir_ptu.unit.FlirPtuUnit`)."""

from __future__ import annotations

import dataclasses

from . import codec, settings as motor
from .codec import AXES
from ..errors import ConfigError, ProtocolError, UnitError
from ..unit import Limits, Resolution

class FlirBringUp:
    """Bring-up and the modes it sets."""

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
