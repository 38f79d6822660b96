"""A moving point in the world, filtered: where it is, how fast it goes, and how well both are known.

Several heads following one target triangulate it each time two or more of them see it; each fix
comes with its covariance (pixel noise and the calibrations', :func:`calibration.triangulation.triangulate`).
:class:`PointFilter` is a constant-velocity Kalman filter of the point in three dimensions driven by
white acceleration, taking each fix with its full covariance, so a fix along a thin baseline (long
in depth) moves the estimate mostly across it. Its velocity is the feed-forward every head's pursuit
uses, including the heads that don't see the target. Pure: no I/O, no threads; metres and seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNKNOWN_SPEED_M_S = 10.0    # the velocity's 1 sigma before the second fix: anything a tracked target does


@dataclass
class PointFilter:
    accel_sigma: float            # m/s^2, the target's white acceleration (how sharply it may turn)
    t: float | None = None
    x: np.ndarray | None = None   # (6,): position (3,), velocity (3,)
    P: np.ndarray | None = None   # (6, 6)

    def _predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        dt = max(0.0, t - self.t)
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        q = self.accel_sigma ** 2
        Q = np.zeros((6, 6))
        Q[:3, :3] = q * dt ** 4 / 4 * np.eye(3)
        Q[:3, 3:] = Q[3:, :3] = q * dt ** 3 / 2 * np.eye(3)
        Q[3:, 3:] = q * dt ** 2 * np.eye(3)
        return F @ self.x, F @ self.P @ F.T + Q

    def update(self, t: float, z, R) -> bool:
        """Take the fix ``z`` (3,) metres with covariance ``R`` (3, 3) m^2 made at ``t``; False (and nothing
        learnt) for a fix older than the newest taken, whose news is already in."""
        z, R = np.asarray(z, float).reshape(3), np.asarray(R, float).reshape(3, 3)
        if self.t is None:
            self.t, self.x = t, np.concatenate([z, np.zeros(3)])
            self.P = np.zeros((6, 6))
            self.P[:3, :3], self.P[3:, 3:] = R, UNKNOWN_SPEED_M_S ** 2 * np.eye(3)
            return True
        if t < self.t:
            return False
        x, P = self._predicted(t)
        S = P[:3, :3] + R
        K = np.linalg.solve(S, P[:3, :]).T          # P H^T S^-1, S symmetric
        self.x = x + K @ (z - x[:3])
        self.P = P - K @ P[:3, :]
        self.P = (self.P + self.P.T) / 2
        self.t = t
        return True

    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,), velocity (3,), position covariance (3, 3)) predicted at ``t``."""
        if self.t is None:
            raise ValueError("the filter has no fix yet")
        x, P = self._predicted(t)
        return x[:3].copy(), x[3:].copy(), P[:3, :3].copy()

    @property
    def started(self) -> bool:
        return self.t is not None
