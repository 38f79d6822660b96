"""The motion guard: limits and stopping distances as pure functions (no unit, no worker, no clock).

A unit in velocity mode runs until told otherwise: Pelco-D knows no soft limits at all, and the
configuration's ``[heads.limits]`` are narrower than any unit's. So the worker stops a continuous
move itself, from its fast polls, while the head is still far enough from the limit to stop before
it: ``position + lag * speed + speed**2 / (2 * decel)`` must stay inside the limit, where ``lag`` is
two poll periods (the read is that old when the stop goes out) and ``decel`` the low
:data:`STOP_DECEL_RAD_S2`; the speed is the larger of the one asked for (+20%: Pelco-D's speed
bytes are coarse) and the one seen between polls.

A geared head loses a dead band when an axis reverses (backlash), so the same count lands on two
angles, one per side. :func:`approach_waypoint` decides how a position move finishes from below
(the side a calibration run with ``approach_steps`` saw every station from): the waypoint it goes
to first, inside the limits, and what a lower limit took from the approach.

Limits are ``drivers.unit.Limits`` (``.pan``/``.tilt`` as (lo, hi) steps); resolutions radians per
step (``drivers.unit.Resolution`` or anything with ``.pan``/``.tilt``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import LimitError

#: Deceleration assumed when stopping a continuous move before a limit: low on purpose (a unit
#: that stops faster stops short of the limit, never past it). Pelco-D can't report its own.
STOP_DECEL_RAD_S2 = math.radians(100.0)
#: The speed asked for is taken this much higher: Pelco-D's speed bytes are coarse.
SPEED_MARGIN = 1.2
AXES = ("pan", "tilt")


def narrow_limits(unit_limits, soft):
    """The unit's limits intersected with configured soft limits: the one rule for soft limits.

    ``soft``: None, or an object with ``.pan_steps``/``.tilt_steps`` (the configuration's
    ``[heads.limits]``), or with ``.pan``/``.tilt``, or a pair ((pan_lo, pan_hi), (tilt_lo, tilt_hi));
    an axis given as None keeps the unit's. A soft limit wider than the unit's can't widen it.
    """
    from drivers.unit import Limits
    if soft is None:
        return unit_limits
    if hasattr(soft, "pan_steps"):
        pan, tilt = soft.pan_steps, soft.tilt_steps
    elif hasattr(soft, "pan"):
        pan, tilt = soft.pan, soft.tilt
    else:
        pan, tilt = soft

    def cut(unit_lim, cfg):
        if cfg is None:
            return tuple(unit_lim)
        return (max(unit_lim[0], cfg[0]), min(unit_lim[1], cfg[1]))
    return Limits(cut(unit_limits.pan, pan), cut(unit_limits.tilt, tilt))


def check_target(limits, pan, tilt) -> None:
    """LimitError when a position target (steps; None = the axis stays) lies outside ``limits``."""
    if limits is None:
        return
    for axis, v, (lo, hi) in (("pan", pan, limits.pan), ("tilt", tilt, limits.tilt)):
        if v is not None and not lo <= v <= hi:
            raise LimitError(f"{axis} target {v} steps is outside the {axis} limits [{lo}, {hi}]", axis, v, (lo, hi))


def stop_lag(poll_period_s: float, poll_s: float) -> float:
    """How old a position read can be when the stop it prompts goes out: two poll periods plus reads."""
    return 2.0 * (poll_period_s + poll_s)


def seen_speed(history, baseline_s: float) -> tuple[float, float]:
    """Steps/s (magnitudes) the reads ``history`` show, over the newest read and the latest one at least
    ``baseline_s`` older (else the oldest).

    Parameters
    ----------
    history : sequence of (time_s, pan_steps, tilt_steps)
        Reads, oldest first, each stamped at its middle.

    A read's stamp can be late by the time its thread waited for a CPU after the reply; over two
    consecutive reads 50 ms apart one such stamp could double the speed, and the braking distance the
    guard stops for grows with its square (a velocity move on a loaded host stopped a third of the way).
    Over a longer baseline the same late stamp moves the estimate by its share of the baseline only.
    """
    if len(history) < 2:
        return 0.0, 0.0
    t1, p1, q1 = history[-1]
    t0, p0, q0 = history[0]
    for t, p, q in reversed(history[:-1]):
        if t1 - t >= baseline_s:
            t0, p0, q0 = t, p, q
            break
    dt = t1 - t0
    if dt <= 1e-3:
        return 0.0, 0.0
    return abs(p1 - p0) / dt, abs(q1 - q0) / dt


def stop_distance(speed: float, lag_s: float, resolution_rad: float | None,
                  decel_rad_s2: float = STOP_DECEL_RAD_S2) -> float:
    """Steps an axis at ``speed`` steps/s may still travel after a read that saw it, until stopped.

    Without a resolution the braking distance is taken as another ``lag_s`` at full speed.
    """
    speed = abs(speed)
    decel = decel_rad_s2 / resolution_rad if resolution_rad else None
    braking = speed * speed / (2.0 * decel) if decel else speed * lag_s
    return speed * lag_s + braking


def limit_ahead(limits, resolution, axis: str, v: float, pos: float, lag_s: float, seen_speed: float = 0.0):
    """(bound, distance needed) when a move at ``v`` steps/s from ``pos`` can't stop inside the limit, else None.

    An axis whose limits span a full turn (Pelco-D's default pan) wraps: there is no limit to run into.
    """
    if limits is None or not v:
        return None
    lo, hi = getattr(limits, axis)
    res = getattr(resolution, axis, None)
    if res and (hi - lo) * abs(res) >= 0.99 * 2 * math.pi:
        return None
    need = stop_distance(max(abs(v) * SPEED_MARGIN, seen_speed), lag_s, abs(res) if res else None)
    if v > 0 and pos + need >= hi:
        return hi, need
    if v < 0 and pos - need <= lo:
        return lo, need
    return None


def check_velocity(limits, resolution, pan_sps: float, tilt_sps: float, pan: float, tilt: float, lag_s: float) -> None:
    """LimitError for a continuous move that points into a limit the head is at (or can't stop before)."""
    for axis, v, pos in (("pan", pan_sps, pan), ("tilt", tilt_sps, tilt)):
        hit = limit_ahead(limits, resolution, axis, v, pos, lag_s)
        if hit is not None:
            bound, need = hit
            lo_hi = getattr(limits, axis)
            side = "upper" if v > 0 else "lower"
            raise LimitError(f"{axis} velocity {v:+g} steps/s points into the {side} {axis} limit {bound} "
                             f"(limits [{lo_hi[0]}, {lo_hi[1]}]): the head is at {pos} steps and needs "
                             f"{need:.0f} steps to stop at that speed; turn the other way or go slower",
                             axis, v, tuple(lo_hi))


def axes_to_stop(limits, resolution, velocity, position, seen_speeds, lag_s) -> tuple[bool, bool]:
    """During a continuous move: which axes (pan, tilt) can no longer stop inside their limits."""
    return tuple(limit_ahead(limits, resolution, axis, velocity[i], position[i], lag_s, seen_speeds[i]) is not None
                 for i, axis in enumerate(AXES))


@dataclass(frozen=True)
class Approach:
    """How a position move finishes from below on each axis: straight (``via`` None) or by ``via`` first.

    ``via``: the waypoint in steps (an axis that needs no turn-back goes to its target in it; None: the
    axis stays). ``short``: steps of the approach each axis could not have, its target that close to
    its lower limit (a head can't come from below its lower limit: that axis may keep some backlash).
    ``rising``: whether each axis rests having come up by the whole approach when the move ends.
    ``wanted``: the approach asked for per axis (steps).
    """
    via: tuple[int | None, int | None] | None
    short: tuple[int, int] = (0, 0)
    rising: tuple[bool, bool] = (False, False)
    wanted: tuple[int, int] = (0, 0)

    @property
    def note(self) -> str | None:
        parts = [f"{axis} target is within {need} steps of its lower limit: approached from below by "
                 f"{need - lost} of them only (backlash may remain)"
                 for axis, lost, need in zip(AXES, self.short, self.wanted) if lost]
        return "; ".join(parts) or None

    def as_dict(self) -> dict:
        """What a move's outcome and audit record say of it (nothing when it went straight)."""
        out = {}
        if self.via is not None:
            out["via_steps"] = list(self.via)
        if any(self.short):
            out["short_steps"] = list(self.short)
            out["note"] = self.note
        return out


def approach_waypoint(here, target, approach, limits, rising=(False, False)) -> Approach:
    """How a position move from ``here`` to ``target`` finishes from below by ``approach`` steps per axis.

    ``here``: (pan, tilt) steps, or None when unknown (every axis then turns back). ``target``: (pan, tilt),
    an axis None stays. ``approach``: (pan, tilt) steps, 0 (or None for both) leaves an axis straight.
    ``rising``: the axis rests at ``here`` having come up by the whole approach (its gears already
    pushed upward): any move up from there arrives from below. An axis already coming up by at least the
    approach goes straight; one that would arrive from above, from ``here`` itself, or from less than
    the approach below turns back at ``target - approach`` (no lower than the lower limit) first.
    """
    if approach is None:
        return Approach(None)
    via, short, need, up, turns = [], [], [], [], False
    for i, (t, a, (lo, _hi)) in enumerate(zip(target, approach, (limits.pan, limits.tilt))):
        a = int(a or 0)
        if t is None or a <= 0:
            via.append(t)
            short.append(0)
            need.append(0)
            up.append(t is None and bool(rising[i]))
            continue
        h = None if here is None else here[i]
        straight = h is not None and (t - h >= a or (rising[i] and h <= t))
        if straight:
            via.append(t)
            short.append(0)
        else:
            turn = max(int(lo), int(t) - a)
            turns = turns or turn != t
            via.append(turn)
            short.append(turn - (int(t) - a))
        need.append(a)
        up.append(short[-1] == 0)
    if not turns:
        return Approach(None, tuple(short), tuple(up), tuple(need))
    return Approach(tuple(via), tuple(short), tuple(up), tuple(need))
