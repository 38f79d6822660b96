"""Refusals in the operator's words: what a person asked in degrees is answered in degrees (steps beside
them), and the schedules they wrote are counted as they count them.
"""

from __future__ import annotations

import re

from .errors import LimitError


def schedule_words(message: str) -> str:
    """A schedule refusal as the operator counts: "schedule 2: every '1s' ..." for "schedules[1].every '1s' ..."."""
    return re.sub(r"\bschedules\[(\d+)\](?:\.(\w+))?",
                  lambda m: f"schedule {int(m[1]) + 1}" + (f": {m[2]}" if m[2] else ""), message)


def limit_in_degrees(lim, a, axes) -> None:
    """A target asked for in degrees and outside the limits is refused in degrees (steps beside them):
    "tilt -80 deg is below the tilt limit -46.6 deg". ``lim``: the head's limits (steps), ``a`` its
    ``Angles``, ``axes``: (axis, Axis or None, target steps) each."""
    if lim is None:
        return
    for axis, ax, steps in axes:
        if ax is None or ax.deg is None or steps is None:
            continue
        lo, hi = getattr(lim, axis)
        if lo <= steps <= hi:
            continue
        dlo, dhi = sorted((a.deg(axis, lo), a.deg(axis, hi)))
        where = (f"below the {axis} limit {dlo:.1f} deg" if ax.deg < dlo else
                 f"above the {axis} limit {dhi:.1f} deg" if ax.deg > dhi else
                 f"just outside the {axis} limits {dlo:.1f} to {dhi:.1f} deg")
        raise LimitError(f"{axis} {ax.deg:g} deg is {where} (the {axis} limits are {dlo:.1f} to {dhi:.1f} deg, "
                         f"{lo} to {hi} steps; {ax.deg:g} deg is {steps} steps)", axis, steps, (lo, hi))
