"""A run's moves to its stations, each finishing from below (backlash): the rule of :func:`guard.approach_waypoint`.

A geared head lands the same count on two angles, one per side it came from. A calibration fitted from
stations all reached from below describes the head as it is when approached from below, so every run
(calibration, verification, registration) comes to its stations that way, with the head's
``approach_steps``, as pointing and presets in the core do (``HeadWorker``'s ``approach_to``).
"""

from __future__ import annotations

from ..guard import approach_waypoint


class FromBelow:
    """Moves ``unit`` to stations, turning back ``steps`` (pan, tilt) below each first when it would arrive from
    above (or from less than that below); ``steps`` None: straight there. ``limits``: the run's (steps)."""

    def __init__(self, unit, steps, limits, timeout: float):
        self.unit, self.steps, self.limits, self.timeout = unit, steps, limits, timeout
        self.here: tuple[int, int] | None = None
        self.rising = (False, False)

    def go(self, pan: int, tilt: int) -> tuple[int, int]:
        """Move to (pan, tilt) (through the turn-back first when needed), wait, and return where the head is."""
        plan = None
        if self.steps is not None:
            here = self.here if self.here is not None else tuple(self.unit.position())
            plan = approach_waypoint(here, (pan, tilt), self.steps, self.limits, self.rising)
            if plan.via is not None:
                self.unit.move_to(*plan.via)
                self.unit.wait(timeout=self.timeout)
        self.unit.move_to(pan, tilt)
        pos = self.here = tuple(self.unit.wait(timeout=self.timeout))
        self.rising = plan.rising if plan is not None and pos == (pan, tilt) else (False, False)
        return pos
