"""What makes a FLIR PTU move or stop: absolute, relative and velocity moves checked against the
limits in force before anything is sent, halt, speeds, acceleration, reset and home (a mixin of
:class:`~drivers.flir_ptu.unit.FlirPtuUnit`)."""

from __future__ import annotations

import math
import numbers

from . import codec
from .codec import AXES
from .link import _BadReply
from ..errors import CommandTimeout, LimitError, PanTiltError, ProtocolError, UnavailableError, UnitError
from ..unit import whole_steps

class FlirMotion:
    """Motion commands."""

    def _check_position(self, axis: str, value) -> int:
        steps = whole_steps(value, f"{axis} target", axis)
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
        deltas = {a: whole_steps(v, f"{a} offset", a) for a, v in (("pan", pan), ("tilt", tilt))}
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
