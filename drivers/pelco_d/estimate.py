"""Where a Pelco-D unit that never answers is, worked out from the commands sent to it.

A silent unit (``replies = false``: TX-only RS-485, cameras that never ACK,
``shared/reference/protocols.md`` 2.3, 4.4) can't be asked. Each axis is
followed with the trapezoid the simulator moves by (:class:`drivers.profile.Axis`)
at the configured top speed and acceleration: an absolute move runs to its
target, a speed move holds its (byte-quantised) speed until halted or the
limits, a halt brakes. Without a configured acceleration a ramp of
:data:`DEFAULT_RAMP_S` to top speed is assumed.

The estimate is exact at rest after an absolute move (the unit went where it
was told) and approximate during moves and after a halted speed move. An axis
is *unknown* until its first absolute move (or again after a go-to-preset, whose
target only the unit knows); moving lasts a little longer than the profile
(:data:`MARGIN_S` plus 10%), so a caller that waits never acts on a head still
in motion.
"""

from __future__ import annotations

import time

from ..profile import Axis
from ..unit import Limits

AXES = ("pan", "tilt")
DEFAULT_RAMP_S = 0.5        # assumed time to reach top speed when the acceleration isn't configured
MARGIN_S = 0.2              # beyond the profile's end: command latency, the unit's own settling


class Estimate:
    """Two axes followed from commands. Not thread-safe: the unit calls it under its state lock."""

    def __init__(self, limits: Limits, max_speed: float, acceleration: float | None = None, clock=time.monotonic):
        accel = acceleration if acceleration else max_speed / DEFAULT_RAMP_S
        self._clock = clock
        self.axes = {a: Axis(max_speed, accel, getattr(limits, a), clock) for a in AXES}
        self.known = {a: False for a in AXES}
        self._busy_until = {a: 0.0 for a in AXES}    # the profile's end plus the margin
        self._speed_move = {a: False for a in AXES}

    def _settle(self, axis: str, started: float) -> None:
        end = self.axes[axis].rest_time()
        if end is not None:
            self._busy_until[axis] = end + MARGIN_S + 0.1 * max(0.0, end - started)

    def move_to(self, axis: str, target: int) -> None:
        now = self._clock()
        ax = self.axes[axis]
        self._speed_move[axis] = False
        if self.known[axis]:
            ax.move_to(target)
            self._settle(axis, now)
            return
        # from an unknown start: at the target as far as anyone can say, moving for as long as the
        # longest move there (from the far end of the range) could take
        lo, hi = ax.limits
        ax.set_position(target)
        self.known[axis] = True
        self._busy_until[axis] = now + 1.1 * ax.duration(max(target - lo, hi - target)) + MARGIN_S

    def velocity(self, axis: str, v: float) -> None:
        """A speed move at ``v`` steps/s (0 stops the axis, braking)."""
        now = self._clock()
        ax = self.axes[axis]
        if v:
            ax.set_velocity(v)
            self._speed_move[axis] = True
        else:
            self.halt(axis)
        self._busy_until[axis] = max(self._busy_until[axis], now + MARGIN_S)

    def halt(self, axis: str) -> None:
        now = self._clock()
        self._speed_move[axis] = False
        self.axes[axis].halt()
        self._settle(axis, now)
        self._busy_until[axis] = max(self._busy_until[axis], now + MARGIN_S)

    def lose(self, worst_s: float) -> None:
        """The unit goes where only it knows (a preset): both axes unknown, busy for ``worst_s``."""
        now = self._clock()
        for a in AXES:
            self.known[a] = False
            self._speed_move[a] = False
            self.axes[a].set_position(self.axes[a].position(now))
            self._busy_until[a] = now + worst_s

    # -- reading ---------------------------------------------------------------------------
    def moving(self) -> bool:
        now = self._clock()
        return any(self._speed_move[a] or self.axes[a].moving(now) or now < self._busy_until[a] for a in AXES)

    def speed_move(self) -> bool:
        return any(self._speed_move.values())

    def busy_until(self) -> float:
        """When the slower axis is at rest (with the margin); now or earlier when both are."""
        return max(self._busy_until.values())

    def position(self, axis: str) -> int | None:
        """Estimated steps, None while unknown."""
        if not self.known[axis]:
            return None
        return int(round(self.axes[axis].position()))

    def target(self, axis: str) -> int | None:
        """Where the axis is going (a position move's target), else where it is; None while unknown."""
        if not self.known[axis]:
            return None
        t = self.axes[axis].target
        return int(round(t)) if t is not None else self.position(axis)
