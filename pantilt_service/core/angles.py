"""Degrees at the edge: steps <-> degrees through the active calibration or the nominal resolution."""

from __future__ import annotations

import math

from .errors import LimitError, UnavailableError

JOG_MAX_DEG_S = 40.0     # the jog channel's full stick


class Angles:
    """One head's step model as the doors use it right now.

    ``scales`` is ``Service.scales(head)``: ((pan_scale, pan_offset), (tilt_scale, tilt_offset), source)
    in radians per step, from the active calibration ("calibration"), the unit ("nominal") or nothing yet.
    """

    def __init__(self, scales, head: str):
        (self.pan_scale, self.pan_offset), (self.tilt_scale, self.tilt_offset), self.source = scales
        self.head = head

    @classmethod
    def of(cls, svc, head_id: str) -> "Angles":
        return cls(svc.scales(head_id), head_id)

    def _st(self, axis):
        return (self.pan_scale, self.pan_offset) if axis == "pan" else (self.tilt_scale, self.tilt_offset)

    def deg(self, axis: str, steps: int | None) -> float | None:
        scale, offset = self._st(axis)
        if steps is None or scale is None:
            return None
        return round(math.degrees(scale * steps + offset), 6)

    def axis(self, axis: str, steps: int | None) -> dict:
        return {"steps": steps, "deg": self.deg(axis, steps)}

    def steps(self, axis: str, deg: float) -> int:
        """Absolute: the step count whose angle is ``deg``."""
        scale, offset = self._need(axis)
        return int(round(self._finite(axis, deg, "deg", (math.radians(deg) - offset) / scale)))

    def dsteps(self, axis: str, ddeg: float) -> int:
        """Relative: how many steps make ``ddeg``."""
        scale, _ = self._need(axis)
        return int(round(self._finite(axis, ddeg, "deg", math.radians(ddeg) / scale)))

    def steps_per_s(self, axis: str, deg_s: float) -> float:
        """Signed: a calibrated axis whose steps run against its angle (scale < 0) turns the other way."""
        scale, _ = self._need(axis)
        return self._finite(axis, deg_s, "deg/s", math.radians(deg_s) / scale)

    def _finite(self, axis: str, value: float, unit: str, steps: float) -> float:
        # a degenerate scale (e.g. a subnormal one in an uploaded calibration) makes any angle infinite steps
        if not math.isfinite(steps):
            raise LimitError(f"{axis} {value:g} {unit} is no finite number of steps through the {self.source} "
                             f"{axis} scale {self._st(axis)[0]!r} rad/step (head {self.head}); give steps, or "
                             "activate a sound calibration", axis, value, None)
        return steps

    def speed_steps_per_s(self, axis: str, deg_s: float) -> float:
        """A top speed (a magnitude): steps per second whatever the axis's sign."""
        return abs(self.steps_per_s(axis, deg_s))

    def deg_per_step(self, axis: str) -> float | None:
        scale, _ = self._st(axis)
        return None if scale is None else math.degrees(abs(scale))

    def _need(self, axis):
        scale, offset = self._st(axis)
        if scale is None or scale == 0:
            raise UnavailableError(f"head {self.head}: the {axis} resolution is not known yet "
                                   "(the unit has not been reached); give steps instead")
        return scale, offset
