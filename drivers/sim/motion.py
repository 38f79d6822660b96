"""Motion of a simulated head: two :class:`~drivers.profile.Axis` (trapezoidal profiles in closed form).

Positions are in (float) steps; the protocol engines round them to whole
steps when they report. Thread-safe: the protocol engine sets targets while
the camera reads the pose.
"""

from __future__ import annotations

import collections
import copy
import math
import threading
import time

from drivers.profile import Axis


class GearedAxis(Axis):
    """An axis whose output lags its motor by a dead band when it reverses (gear backlash).

    The output stays within ``backlash / 2`` steps of the motor's count either way and moves only
    when pushed (the play operator): approached from below it settles half the band under the
    count, from above half the band over it. The output at a segment's start is kept, so within
    a segment (which reverses at most once: braking from a motion the other way) it follows in
    closed form like the rest of the profile.

    The axis remembers its last :data:`HISTORY` segments (a frozen copy of itself as each one ended),
    so a camera with latency can render the pose of a moment that is past (:meth:`at`).
    """

    HISTORY = 256     # segments: some 10 s of a tracker's velocity commands, far more than a camera's latency

    def __init__(self, speed, accel, limits, clock=time.monotonic, backlash: float = 0.0):
        super().__init__(speed, accel, limits, clock)
        self.backlash = float(backlash)
        self._out0 = 0.0
        self._past: collections.deque = collections.deque(maxlen=self.HISTORY)

    def at(self, t: float | None) -> "GearedAxis":
        """The axis as it was at time ``t``: itself from its current segment's start on, else the frozen
        copy whose segment ran then (the oldest one kept for anything older)."""
        if t is None or t >= self._seg.t0 or not self._past:
            return self
        for past in reversed(self._past):
            if past._seg.t0 <= t:
                return past
        return self._past[0]

    def _remember(self) -> None:
        frozen = copy.copy(self)           # segments are replaced, never changed: a shallow copy is the past
        frozen._past = None
        self._past.append(frozen)

    def output(self, t: float | None = None) -> float:
        """Where the axis's output really is at time ``t``, in motor steps."""
        t = self._clock() if t is None else t
        p = self.position(t)
        if not self.backlash:
            return p
        half = 0.5 * self.backlash
        out = self._out0
        turn = self._turn()
        if turn is not None and t > self._seg.t0 + turn[0]:
            out = min(max(out, turn[1] - half), turn[1] + half)
        return min(max(out, p - half), p + half)

    def _turn(self) -> tuple[float, float] | None:
        """(seconds into the segment, position) where it reverses, or None when it doesn't."""
        s = self._seg
        v0, a = s.v0, self.accel
        if not v0:
            return None
        stop = v0 * v0 / (2 * a)
        if s.target is None:
            reverses = s.velocity * v0 < 0
        else:
            d = s.target - s.p0
            reverses = math.copysign(1, v0) != math.copysign(1, d) or abs(d) < stop - 1e-12
        if not reverses:
            return None
        lo, hi = self.limits
        return abs(v0) / a, min(max(s.p0 + math.copysign(stop, v0), lo), hi)

    def _new_segment(self) -> None:
        self._remember()
        self._out0 = self.output()

    def move_to(self, target: float) -> None:
        self._new_segment()
        super().move_to(target)

    def set_velocity(self, velocity: float) -> None:
        self._new_segment()
        super().set_velocity(velocity)

    def halt(self) -> None:
        self._new_segment()
        super().halt()

    def set_position(self, p: float) -> None:
        self._remember()
        super().set_position(p)
        self._out0 = float(p)        # re-homing finds the output where it is: no play in the count

    def rescale(self, factor: float) -> None:
        self._past.clear()                 # its steps no longer count the same: the past in old steps is gone
        out = self.output()
        super().rescale(factor)
        self._out0, self.backlash = out * factor, self.backlash * factor


class SimHead:
    """The mechanical state of a simulated head, shared by protocol engine and camera.

    Built from the rig's ``[head]``: limits, speed and acceleration in steps.
    """

    def __init__(self, head_rig, clock=time.monotonic):
        self.rig = head_rig
        self.lock = threading.RLock()
        self.clock = clock
        pan_play, tilt_play = getattr(head_rig, "backlash", (0.0, 0.0))
        self.pan = GearedAxis(head_rig.max_speed, head_rig.acceleration, head_rig.pan_limits, clock, pan_play)
        self.tilt = GearedAxis(head_rig.max_speed, head_rig.acceleration, head_rig.tilt_limits, clock, tilt_play)
        self.last_motion_end = clock()
        # counts per rig step, per axis: 1 at the rig's own resolution; a FLIR step mode changes it
        self.counts = {"pan": 1.0, "tilt": 1.0}

    def axis(self, name: str) -> Axis:
        return self.pan if name == "pan" else self.tilt

    def rescale(self, name: str, factor: float) -> None:
        """The axis counts ``factor`` times as many steps per turn from now on; its true angle is kept."""
        with self.lock:
            self.axis(name).rescale(factor)
            self.counts[name] *= factor

    def steps(self, t: float | None = None) -> tuple[float, float]:
        """True (pan, tilt) in float steps at time ``t``."""
        with self.lock:
            return self.pan.at(t).position(t), self.tilt.at(t).position(t)

    def moving(self, t: float | None = None) -> bool:
        with self.lock:
            return self.pan.at(t).moving(t) or self.tilt.at(t).moving(t)

    def angles(self, t: float | None = None) -> tuple[float, float]:
        """True joint angles (radians) at time ``t``: what the camera sees (after the gears' backlash)."""
        with self.lock:
            return self.true_angles(self.pan.at(t).output(t), self.tilt.at(t).output(t))

    def true_angles(self, pan_steps, tilt_steps) -> tuple[float, float]:
        """The true joint angles (radians) where the axes are when they count these steps.

        The rig's scales and offsets (eq. 8) applied to the count plus the steps each axis has lost,
        in rig steps (a finer step mode counts more steps per rig step).
        """
        h = self.rig
        return (h.pan_scale * (pan_steps + self.pan.slip) / self.counts["pan"] + h.pan_offset,
                h.tilt_scale * (tilt_steps + self.tilt.slip) / self.counts["tilt"] + h.tilt_offset)

    def idle_for(self, t: float | None = None) -> float:
        """Seconds both axes have been at rest at time ``t`` (0.0 while moving); the camera's settle model.

        Within one motion segment an axis moves and then rests for good, so the
        end of its motion is found by bisection on :meth:`Axis.moving`.
        """
        with self.lock:
            t = self.clock() if t is None else t
            end = -math.inf
            for ax in (self.pan.at(t), self.tilt.at(t)):
                if ax.moving(t):
                    return 0.0
                lo, hi = ax._seg.t0, t
                if lo >= hi or not ax.moving(lo):
                    end = max(end, min(lo, hi))
                    continue
                for _ in range(48):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if ax.moving(mid) else (lo, mid)
                end = max(end, hi)
            return max(0.0, t - end)

    def wait_idle(self, timeout: float | None = None, poll: float = 0.005) -> bool:
        """Block until both axes are at rest; False on timeout."""
        end = None if timeout is None else self.clock() + timeout
        while self.moving():
            if end is not None and self.clock() > end:
                return False
            time.sleep(poll)
        return True
