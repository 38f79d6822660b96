"""Where a calibration run stops the head: station plans from joint ranges, and what makes one impossible.

A plan (MODEL.md, paper 3.2-3.3) has a reference station, pan-only stations at
its tilt, tilt-only stations at its pan (the step-to-angle fits), then stations
that move both axes (they fix the camera-to-tilt translation). Angles are
radians here; a plan is a list of whole (pan_steps, tilt_steps) pairs.

The solver (:mod:`calibration.solve`), the automated run
(``pantilt_service.calibration_run``), the tests and the benchmark share these.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import CalibrationError

#: Fewest stations on each single-axis sweep (with the shared reference): the step fit needs three.
MIN_AXIS_STATIONS = 3
#: Narrowest joint range per axis a plan may cover (camera-to-tilt is undetermined below it).
MIN_RANGE_DEG = 5.0
#: Fewest stations of a plan: 3 pan-only, 3 tilt-only and 3 mixed.
MIN_PLAN_STATIONS = 9
#: The default plan's size.
DEFAULT_STATIONS = 25
# Wide ranges keep T8's translation apart from the step scales (the weak spot of a head that only
# rotates): on the example PTU, +-40/+-30 deg gives a correlation of 0.12 where +-10/+-7 gives 0.89
# (bench/calibration_accuracy.py --plan-study).
DEFAULT_PAN_RANGE = (math.radians(-40.0), math.radians(40.0))
DEFAULT_TILT_RANGE = (math.radians(-30.0), math.radians(30.0))


def scales_from_nominal(nominal) -> tuple[float, float] | None:
    """(pan, tilt) radians per step from what a caller knows of the unit, None for nothing.

    ``nominal``: a ``drivers.unit.Resolution`` (``.pan``/``.tilt``), a model (``.pan_scale``/``.tilt_scale``),
    a dict with either pair of keys, or a (pan, tilt) pair.
    """
    if nominal is None:
        return None
    if isinstance(nominal, dict):
        return (float(nominal.get("pan_scale", nominal.get("pan"))),
                float(nominal.get("tilt_scale", nominal.get("tilt"))))
    if hasattr(nominal, "pan_scale"):
        return float(nominal.pan_scale), float(nominal.tilt_scale)
    if hasattr(nominal, "pan") and hasattr(nominal, "tilt"):
        return float(nominal.pan), float(nominal.tilt)
    p, t = nominal
    return float(p), float(t)


def reference_index(pan, tilt) -> int:
    """Index of the station that shares its tilt with the most stations plus its pan with the most.

    ``pan``, ``tilt`` : (N,) the stations' steps (or angles).
    """
    pan, tilt = np.asarray(pan), np.asarray(tilt)
    score = [np.sum(tilt == tilt[i]) + np.sum(pan == pan[i]) for i in range(len(pan))]
    return int(np.argmax(score))


def reference_station(pairs) -> tuple[int, int]:
    """The reference of a list of (pan_steps, tilt_steps): the station :func:`reference_index` picks."""
    pairs = list(pairs)
    return pairs[reference_index([p for p, _ in pairs], [t for _, t in pairs])]


def check_range(name: str, r) -> tuple[float, float]:
    """A joint range (min, max) in radians, refused (CalibrationError, in degrees) when it can't calibrate."""
    try:
        lo, hi = (float(v) for v in r)
    except (TypeError, ValueError):
        raise CalibrationError(f"the {name} range must be two numbers (min, max), not {r!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise CalibrationError(f"the {name} range must be finite, not {r!r}")
    dlo, dhi = math.degrees(lo), math.degrees(hi)
    if hi < lo:
        raise CalibrationError(f"the {name} range ({dlo:g}, {dhi:g}) is inverted: give (min, max)")
    if dhi - dlo < MIN_RANGE_DEG - 1e-9:
        raise CalibrationError(f"the {name} range ({dlo:g}, {dhi:g}) deg spans {dhi - dlo:.2f} deg; calibration "
                               f"needs at least {MIN_RANGE_DEG:.0f} deg on each axis: widen the {name} range")
    return lo, hi


def default_ranges(limits, scales) -> tuple[tuple[float, float], tuple[float, float]]:
    """The default plan's (pan, tilt) ranges in radians, narrowed to what the unit's limits allow.

    ``limits``: ``.pan``/``.tilt`` (min, max) steps (``drivers.unit.Limits``); ``scales``: radians per
    step (anything :func:`scales_from_nominal` takes). Only defaults are narrowed: a range a caller
    gives is checked, never changed.
    """
    sp, st = scales_from_nominal(scales)
    out = []
    for (lo, hi), (slo, shi), scale in ((DEFAULT_PAN_RANGE, limits.pan, sp), (DEFAULT_TILT_RANGE, limits.tilt, st)):
        out.append((max(lo, (slo + 1) * scale), min(hi, (shi - 1) * scale)))
    return out[0], out[1]


def _halton(i: int, base: int) -> float:
    f, r = 1.0, 0.0
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def layout(pan_range, tilt_range, stations: int):
    """The plan's joint angles: reference, pan sweep, tilt sweep and a Halton spread of mixed stations.

    Parameters
    ----------
    pan_range, tilt_range : (min, max) joint angles, radians
    stations : total number of stations (>= 9)

    Returns
    -------
    (reference, pan_only, tilt_only, mixed): the reference (0, 0) when 0 lies in both ranges (else the
    ranges' midpoints) and lists of (pan, tilt) radians; the sweeps share the reference's tilt / pan.
    """
    stations = int(stations)
    if stations < MIN_PLAN_STATIONS:
        raise CalibrationError(f"a plan needs at least {MIN_PLAN_STATIONS} stations (3 pan-only, 3 tilt-only, "
                               f"3 mixed), not {stations}")
    (p0, p1), (t0, t1) = sorted(map(float, pan_range)), sorted(map(float, tilt_range))
    ref_p = 0.0 if p0 <= 0.0 <= p1 else 0.5 * (p0 + p1)
    ref_t = 0.0 if t0 <= 0.0 <= t1 else 0.5 * (t0 + t1)
    n_axis = max(3, stations // 4)
    n_mix = stations - 1 - 2 * n_axis
    if n_mix < 2:
        n_axis, n_mix = 3, stations - 7
    pan_only = [(a, ref_t) for a in np.linspace(p0, p1, n_axis + 1) if a != ref_p][:n_axis]
    tilt_only = [(ref_p, b) for b in np.linspace(t0, t1, n_axis + 1) if b != ref_t][:n_axis]
    mixed = [(p0 + (p1 - p0) * _halton(k, 2), t0 + (t1 - t0) * _halton(k, 3)) for k in range(2, n_mix + 2)]
    return (ref_p, ref_t), pan_only, tilt_only, mixed


def plan_steps(pan_range, tilt_range, stations: int, pan_scale: float, tilt_scale: float):
    """A station plan in steps: pan only, then tilt only, then both (the :func:`layout`).

    Parameters
    ----------
    pan_range, tilt_range : (min, max) joint angles, radians
    stations : total number of stations (>= 9)
    pan_scale, tilt_scale : radians per step (nominal is fine)

    Returns
    -------
    list of (pan_steps, tilt_steps) int pairs, the reference first, then the pan-only stations
    (sharing its tilt), the tilt-only ones (sharing its pan) and the mixed ones, which fill the
    rectangle with a Halton sequence so they cover it evenly and deterministically.
    """
    ref, pan_only, tilt_only, mixed = layout(pan_range, tilt_range, stations)
    return [(int(round(a / pan_scale)), int(round(b / tilt_scale))) for a, b in [ref, *pan_only, *tilt_only, *mixed]]


def motion_problems(stations, reference, scales) -> list[str]:
    """What is missing for a calibration from these stations (empty when nothing).

    ``stations``: (pan_steps, tilt_steps) pairs; ``reference``: the pair the sweeps share;
    ``scales``: the unit's nominal radians per step (anything :func:`scales_from_nominal` takes), to check
    the ranges in degrees; None checks only the structure.
    """
    ref_p, ref_t = reference
    pan_only = sorted({p for p, t in stations if t == ref_t})
    tilt_only = sorted({t for p, t in stations if p == ref_p})
    mixed = [(p, t) for p, t in stations if p != ref_p and t != ref_t]
    problems = []
    scales = scales_from_nominal(scales)
    for name, values, k in (("pan", pan_only, 0), ("tilt", tilt_only, 1)):
        other = "tilt" if name == "pan" else "pan"
        if len(values) < MIN_AXIS_STATIONS:
            if len(values) <= 1:
                problems.append(f"the {name} axis never moves alone (no {name}-only stations at the reference "
                                f"{other} {reference[1 - k]} steps): add {name}-only stations, or give a {name} range")
            else:
                problems.append(f"only {len(values)} distinct {name} positions at the reference {other} "
                                f"(at least {MIN_AXIS_STATIONS} needed): add {name}-only stations")
        if scales is not None and len(values) >= 2:
            span = math.degrees((values[-1] - values[0]) * scales[k])
            if span < MIN_RANGE_DEG:
                problems.append(f"the {name} range is only {span:.2f} deg (at least {MIN_RANGE_DEG:.0f} deg needed): "
                                f"widen the {name} range")
    if not problems and not mixed:
        problems.append("no station moves both axes at once: add mixed stations (they fix the camera-to-tilt "
                        "translation)")
    return problems
