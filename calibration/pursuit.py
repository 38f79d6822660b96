"""Smooth pursuit of a moving target: pure functions and a small filter, no I/O, no threads.

A tracker that knows the geometry turns each detection into where the head *should* be, in the
head's own steps: the pan and tilt that bring the target, seen at pixel ``p`` in a frame exposed
with the head at ``s_e``, to the hold pixel (:func:`required_steps`, through the calibration's
repositioning). Those required steps move smoothly as the target moves, whatever the head does
meanwhile, because the head's own motion is taken out at the frame's pose. A constant-velocity
Kalman filter per axis (:class:`AxisFilter`) estimates where they are and how fast they change;
the command is that rate (feed-forward) plus a bounded correction of what is left, both
predicted over the latency to the moment the command acts (:func:`pursuit_rate`).

Stop-and-go trackers (one relative move to the detection, wait for the head to stop, repeat)
lag by a whole move and a frame each cycle; the filter's feed-forward removes the lag of a
steady target and the correction only has the residual to chase.

Shapes: steps are floats (the continuous optimum, not rounded); times are seconds on one clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import HeadModel
from .reposition import solve
from .sight import center_target


def required_steps(model: HeadModel, pixel, steps_at_exposure, hold_pixel=None, *, depth_m: float = math.inf,
                   limits=None) -> tuple[float, float]:
    """(pan, tilt) steps, unrounded, that put what was seen at ``pixel`` onto ``hold_pixel``.

    Parameters
    ----------
    model : the calibrated head.
    pixel : (2,) where the target was in the frame.
    steps_at_exposure : (pan_steps, tilt_steps) of the head when that frame was exposed.
    hold_pixel : (2,) where to keep it; None for the principal point.
    depth_m : the target's distance along its ray (inf: only its direction counts; a near target
        shifts with the lever arm between the axes and the camera).
    limits : the unit's limits in steps, as :func:`calibration.reposition.solve` takes them.
    """
    point = center_target(model, pixel, steps_at_exposure[0], steps_at_exposure[1], depth=depth_m)
    sol = solve(model, point, hold_pixel, current_steps=steps_at_exposure, limits=limits)
    return float(sol.exact_steps[0]), float(sol.exact_steps[1])


def steps_at(times, pan, tilt, t: float) -> tuple[float, float]:
    """The head's steps at time ``t`` from its poll history (``times`` increasing, (N,) each).

    Linear between polls; past the last one, the last poll's rate for at most one poll interval
    (a frame exposed just after a poll), then held.
    """
    times, pan, tilt = (np.asarray(a, float) for a in (times, pan, tilt))
    if len(times) == 1 or t <= times[0]:
        return float(pan[0]), float(tilt[0])
    if t <= times[-1]:
        return float(np.interp(t, times, pan)), float(np.interp(t, times, tilt))
    dt_poll = times[-1] - times[-2]
    ahead = min(t - times[-1], dt_poll)
    rate = ((pan[-1] - pan[-2]) / dt_poll, (tilt[-1] - tilt[-2]) / dt_poll) if dt_poll > 0 else (0.0, 0.0)
    return float(pan[-1] + rate[0] * ahead), float(tilt[-1] + rate[1] * ahead)


@dataclass
class AxisFilter:
    """A Kalman filter of one axis's required steps: constant velocity (``order=2``, driven by white
    acceleration of ``noise_sigma`` steps/s^2) or constant acceleration (``order=3``, white jerk of
    ``noise_sigma`` steps/s^3), which follows a manoeuvring target without the lag a constant-velocity
    model has while it turns. ``meas_sigma``: a detection's noise, steps.
    """
    noise_sigma: float
    meas_sigma: float
    order: int = 2
    t: float | None = None
    x: np.ndarray | None = None
    P: np.ndarray | None = None

    def _F(self, dt: float) -> np.ndarray:
        if self.order == 2:
            return np.array([[1.0, dt], [0.0, 1.0]])
        return np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])

    def _Q(self, dt: float) -> np.ndarray:
        q = self.noise_sigma ** 2
        if self.order == 2:
            return q * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        g = np.array([dt ** 3 / 6, dt ** 2 / 2, dt])
        return q * np.outer(g, g)

    def _predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        dt = max(0.0, t - self.t)
        F = self._F(dt)
        return F @ self.x, F @ self.P @ F.T + self._Q(dt)

    def update(self, t: float, z: float) -> None:
        """Take the measurement ``z`` (steps) made at time ``t`` (a frame's exposure)."""
        if self.order not in (2, 3):
            raise ValueError(f"order is 2 (constant velocity) or 3 (constant acceleration), not {self.order!r}")
        if self.t is None:
            self.t = t
            self.x = np.zeros(self.order)
            self.x[0] = z
            self.P = np.diag([self.meas_sigma ** 2] + [1e8] * (self.order - 1))
            return
        if t < self.t:            # a detection older than the newest one: its news is already in
            return
        x, P = self._predicted(t)
        S = P[0, 0] + self.meas_sigma ** 2
        K = P[:, 0] / S
        self.x = x + K * (z - x[0])
        self.P = P - np.outer(K, P[0, :])
        self.t = t

    def state_at(self, t: float) -> tuple[float, float]:
        """(position, rate) predicted at ``t``, without taking any measurement."""
        if self.t is None:
            raise ValueError("the filter has no measurement yet")
        x, _ = self._predicted(t)
        return float(x[0]), float(x[1])

    @property
    def started(self) -> bool:
        return self.t is not None


def pursuit_rate(target: float, target_rate: float, head: float, *, gain: float, max_rate: float,
                 max_correction: float) -> float:
    """The velocity to command one axis (steps/s): the target's rate, plus ``gain`` (1/s) times what
    is left between it and the head, that correction bounded by ``max_correction``, and the whole
    by ``max_rate``. The arguments are predicted at the moment the command takes effect."""
    correction = max(-max_correction, min(max_correction, gain * (target - head)))
    return max(-max_rate, min(max_rate, target_rate + correction))
