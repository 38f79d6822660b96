"""Motion of a simulated head: two :class:`~drivers.profile.Axis` (trapezoidal profiles in closed form).

Positions are in (float) steps; the protocol engines round them to whole
steps when they report. Thread-safe: the protocol engine sets targets while
the camera reads the pose.
"""

from __future__ import annotations

import math
import threading
import time

from drivers.profile import Axis


class SimHead:
    """The mechanical state of a simulated head, shared by protocol engine and camera.

    Built from the rig's ``[head]``: limits, speed and acceleration in steps.
    """

    def __init__(self, head_rig, clock=time.monotonic):
        self.rig = head_rig
        self.lock = threading.RLock()
        self.clock = clock
        self.pan = Axis(head_rig.max_speed, head_rig.acceleration, head_rig.pan_limits, clock)
        self.tilt = Axis(head_rig.max_speed, head_rig.acceleration, head_rig.tilt_limits, clock)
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
            return self.pan.position(t), self.tilt.position(t)

    def moving(self, t: float | None = None) -> bool:
        with self.lock:
            return self.pan.moving(t) or self.tilt.moving(t)

    def angles(self, t: float | None = None) -> tuple[float, float]:
        """True joint angles (radians) at time ``t``: what the camera sees."""
        with self.lock:
            p, q = self.steps(t)
            return self.true_angles(p, q)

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
            for ax in (self.pan, self.tilt):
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
