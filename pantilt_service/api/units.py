"""Degrees at the edge: steps <-> degrees through the active calibration or the nominal resolution."""

from __future__ import annotations

import math

from drivers.errors import UnavailableError

from ..heads import HeadWorker, Service

JOG_MAX_DEG_S = 40.0     # the jog channel's full stick


class Angles:
    """One head's step model as the API uses it right now."""

    def __init__(self, svc: Service, worker: HeadWorker):
        (self.pan_scale, self.pan_offset), (self.tilt_scale, self.tilt_offset), self.source = svc.scales(worker.id)
        self.head = worker.id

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
            from drivers.errors import LimitError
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


def head_out(svc: Service, w: HeadWorker) -> dict:
    s = w.state()
    a = Angles(svc, w)
    lim = w.limits
    limits = None
    if lim is not None:
        limits = {"pan_steps": list(lim.pan), "tilt_steps": list(lim.tilt),
                  "pan_deg": [a.deg("pan", v) for v in lim.pan], "tilt_deg": [a.deg("tilt", v) for v in lim.tilt],
                  "resolution_deg": {"pan": a.deg_per_step("pan"), "tilt": a.deg_per_step("tilt")}}
    cal = svc.active_calibration(w.id)
    return {"id": w.id, "name": w.config.name, "protocol": w.config.protocol, "connected": s.connected,
            "move_status": s.move_status, "moving": s.moving, "position_source": s.position_source,
            "error": s.error, "time": s.time, "leased_by": w.leased_by,
            "pan": a.axis("pan", s.pan_steps), "tilt": a.axis("tilt", s.tilt_steps), "limits": limits,
            "calibration": None if cal is None else cal["id"], "degrees_from": a.source,
            "max_speed_deg_s": JOG_MAX_DEG_S}
