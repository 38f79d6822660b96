"""A trapezoidal move profile per axis, evaluated in closed form: no I/O, no threads of its own.

The simulated head's mechanics (:mod:`drivers.sim.motion`) and a silent unit's
position estimate (:class:`drivers.pelco_d.unit.PelcoDUnit` with ``replies`` off)
are the same model: position moves that accelerate, cruise and brake, speed moves
that ramp and hold, both stopped by the axis's hard limits.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass


@dataclass
class _Segment:
    """A motion that started at ``t0`` from ``p0`` with velocity ``v0``."""
    t0: float
    p0: float
    v0: float
    target: float | None      # position mode when set
    velocity: float = 0.0     # velocity mode when target is None


class Axis:
    """One joint: position control with a trapezoidal profile, or velocity control.

    ``speed`` (steps/s) and ``accel`` (steps/s^2) shape the moves; ``limits``
    are the hard stops (steps, inclusive) that the axis never passes.
    """

    def __init__(self, speed: float, accel: float, limits: tuple[float, float], clock=time.monotonic):
        self.speed, self.accel, self.limits = float(speed), float(accel), limits
        self._clock = clock
        self._seg = _Segment(clock(), 0.0, 0.0, 0.0)
        # steps the motor lost: the true position minus the count (a simulated fault, see
        # Simulator.disturb); re-homing (set_position) finds the true home again
        self.slip = 0.0

    # -- state at time t -----------------------------------------------------------------
    def state(self, t: float | None = None) -> tuple[float, float]:
        """(position, velocity) at time ``t`` (now by default)."""
        t = self._clock() if t is None else t
        s = self._seg
        dt = max(0.0, t - s.t0)
        if s.target is None:
            p, v = self._velocity_state(s, dt)
        else:
            p, v = self._position_state(s, dt)
        lo, hi = self.limits
        if p <= lo and v < 0 or p >= hi and v > 0:
            return min(max(p, lo), hi), 0.0
        return p, v

    def position(self, t: float | None = None) -> float:
        return self.state(t)[0]

    def moving(self, t: float | None = None) -> bool:
        p, v = self.state(t)
        s = self._seg
        if s.target is None:
            return abs(v) > 1e-9
        return abs(v) > 1e-9 or abs(p - s.target) > 1e-9

    @property
    def target(self) -> float | None:
        return self._seg.target

    # -- commands ------------------------------------------------------------------------
    def move_to(self, target: float) -> None:
        """Start (or retarget on the fly) a position move."""
        t = self._clock()
        p, v = self.state(t)
        lo, hi = self.limits
        self._seg = _Segment(t, p, v, min(max(float(target), lo), hi))

    def set_velocity(self, velocity: float) -> None:
        """Velocity mode: ramp to ``velocity`` steps/s (signed) and hold it until the hard stop."""
        t = self._clock()
        p, v = self.state(t)
        self._seg = _Segment(t, p, v, None, max(-self.speed, min(self.speed, float(velocity))))

    def halt(self) -> None:
        """Decelerate to a stop as fast as the acceleration allows."""
        t = self._clock()
        p, v = self.state(t)
        stop = p + math.copysign(v * v / (2 * self.accel), v) if v else p
        self._seg = _Segment(t, p, v, min(max(stop, self.limits[0]), self.limits[1]))

    def set_position(self, p: float) -> None:
        """Teleport (reset / re-home): the axis is at ``p`` and idle, and no longer off by lost steps."""
        self._seg = _Segment(self._clock(), float(p), 0.0, float(p))
        self.slip = 0.0

    def rescale(self, factor: float) -> None:
        """Count ``factor`` times as many steps per turn from now on (a FLIR step-mode change): the same
        physical motion goes on, so position, velocity, target, limits, speed, acceleration and lost
        steps all scale by ``factor``."""
        f = float(factor)
        t = self._clock()
        p, v = self.state(t)
        s = self._seg
        self._seg = _Segment(t, p * f, v * f, None if s.target is None else s.target * f, s.velocity * f)
        self.limits = (self.limits[0] * f, self.limits[1] * f)
        self.speed, self.accel, self.slip = self.speed * f, self.accel * f, self.slip * f

    def rest_time(self) -> float | None:
        """When the current position move (or halt) comes to rest; None for a speed move, which
        holds its speed until the hard stop. Within a segment an axis moves and then rests for
        good, so bisection on :meth:`moving` finds it."""
        s = self._seg
        if s.target is None:
            return None
        # an upper bound: brake from v0, then a rest-to-rest move over the whole way back
        lo = s.t0
        hi = s.t0 + abs(s.v0) / self.accel + self.duration(abs(s.target - s.p0) + s.v0 * s.v0 / self.accel) + 1e-3
        if not self.moving(lo):
            return lo
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.moving(mid) else (lo, mid)
        return hi

    def duration(self, distance: float) -> float:
        """Time a rest-to-rest move of ``distance`` steps takes."""
        d, a, vm = abs(distance), self.accel, self.speed
        if d <= vm * vm / a:
            return 2.0 * math.sqrt(d / a)
        return d / vm + vm / a

    # -- profiles ------------------------------------------------------------------------
    def _velocity_state(self, s: _Segment, dt: float) -> tuple[float, float]:
        a = self.accel
        dv = s.velocity - s.v0
        t_ramp = abs(dv) / a
        if dt < t_ramp:
            acc = math.copysign(a, dv)
            return s.p0 + s.v0 * dt + 0.5 * acc * dt * dt, s.v0 + acc * dt
        p_ramp = s.p0 + 0.5 * (s.v0 + s.velocity) * t_ramp
        return p_ramp + s.velocity * (dt - t_ramp), s.velocity

    def _position_state(self, s: _Segment, dt: float) -> tuple[float, float]:
        """Closed-form time-optimal move from (p0, v0) to rest at target, |v| <= speed, |a| <= accel."""
        a, vm = self.accel, self.speed
        p0, v0, x = s.p0, s.v0, s.target
        d = x - p0
        # First, if the current velocity carries us past the target even braking hard, or
        # points away from it, brake to rest; then do a rest-to-rest move.
        stop_dist = v0 * v0 / (2 * a)
        if v0 != 0 and (math.copysign(1, v0) != math.copysign(1, d) or abs(d) < stop_dist - 1e-12):
            t_b = abs(v0) / a
            if dt <= t_b:
                acc = -math.copysign(a, v0)
                return p0 + v0 * dt + 0.5 * acc * dt * dt, v0 + acc * dt
            sub = _Segment(0.0, p0 + math.copysign(stop_dist, v0), 0.0, x)
            return self._position_state(sub, dt - t_b)
        sign = 1.0 if d >= 0 else -1.0
        D, u = abs(d), abs(v0)
        u = min(u, vm)
        # accelerate from u to peak vp, cruise, decelerate to 0, covering D
        vp_sq = a * D + 0.5 * u * u
        vp = min(math.sqrt(vp_sq), vm)
        t1 = (vp - u) / a
        d1 = (u + vp) / 2 * t1
        d3 = vp * vp / (2 * a)
        d2 = max(0.0, D - d1 - d3)
        t2 = d2 / vp if vp > 0 else 0.0
        t3 = vp / a
        if dt < t1:
            p = u * dt + 0.5 * a * dt * dt
            v = u + a * dt
        elif dt < t1 + t2:
            p = d1 + vp * (dt - t1)
            v = vp
        elif dt < t1 + t2 + t3:
            tt = dt - t1 - t2
            p = d1 + d2 + vp * tt - 0.5 * a * tt * tt
            v = vp - a * tt
        else:
            return x, 0.0
        return p0 + sign * p, sign * v
