"""Azimuth and elevation (a rotator's angles) to the head's pan and tilt degrees and back: pure functions.

Spec section 14: azimuth is clockwise seen from above, ``azimuth_offset_deg`` at pan 0; elevation is
the tilt angle, up positive. The unit's own step directions don't matter: ``view_signs`` (the head
view's, ``pantilt_service.core.view``) say which sign of pan turns the view right (clockwise seen from
above) and which of tilt turns it up. Degrees are the core's, through the head's calibration.
"""

from __future__ import annotations

import math


def azel_from_pan_tilt(pan_deg: float, tilt_deg: float, signs: dict, offset_deg: float) -> tuple[float, float]:
    """(azimuth in [0, 360), elevation) of the head at ``pan_deg``, ``tilt_deg``."""
    az = (offset_deg + signs["pan"] * pan_deg) % 360.0
    return (0.0 if math.isclose(az, 360.0) else az), signs["tilt"] * tilt_deg


def pan_tilt_from_azel(az: float, el: float, signs: dict, offset_deg: float,
                       pan_limits_deg: tuple[float, float] | None = None,
                       pan_now_deg: float | None = None) -> tuple[float, float]:
    """The pan and tilt degrees that face (``az``, ``el``).

    Azimuth is a circle: of the pans 360 degrees apart that face it, the one inside the pan limits
    (the nearest to ``pan_now_deg`` when several are, a slip ring's), else the first one (which the
    core then refuses, naming the limit).
    """
    pan = signs["pan"] * (az - offset_deg)
    pan = (pan + 180.0) % 360.0 - 180.0
    candidates = [pan + 360.0 * k for k in (-2, -1, 0, 1, 2)]
    if pan_limits_deg is not None:
        lo, hi = sorted(pan_limits_deg)
        inside = [p for p in candidates if lo - 1e-9 <= p <= hi + 1e-9]
        if inside:
            ref = 0.0 if pan_now_deg is None else pan_now_deg
            pan = min(inside, key=lambda p: abs(p - ref))
    return pan, signs["tilt"] * el


def azel_limits(pan_limits_deg, tilt_limits_deg, signs: dict, offset_deg: float) -> tuple[float, float, float, float]:
    """(min_az, max_az, min_el, max_el) for ``\\dump_state``: the limits as azimuths, unwrapped (hamlib's
    own rotators give e.g. -180..450), so a client's own range check agrees with the head's."""
    az = sorted(offset_deg + signs["pan"] * p for p in pan_limits_deg)
    el = sorted(signs["tilt"] * t for t in tilt_limits_deg)
    return az[0], az[1], el[0], el[1]
