"""The automated calibration run: plan, move, settle, capture, detect, solve.

One routine, :func:`run_calibration`, used by ``pantilt calibrate`` and by the
service's calibration runs. It drives a :class:`drivers.unit.PanTiltUnit`
through a :class:`Plan`, grabs a frame from a camera (anything with
``.snapshot() -> ndarray``) at each station, detects the board
(:func:`calibration.board.detect`) and hands the stations to
:func:`calibration.solve.calibrate`.

Progress goes to ``on_event(dict)``; every event has ``"type"`` (one of
"station", "skipped", "solving", "done", "failed") and ``"progress"`` (0..1).
Station and skipped events also carry "index", "pan_steps", "tilt_steps",
"corners", and the "image" (ndarray) and "detection" objects, which a
service strips before sending them anywhere.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from calibration.board import BoardSpec
from calibration.errors import CalibrationError, ConfigError, PanTiltError
from calibration.plan import check_range, default_ranges, plan_steps
from calibration.plan import motion_problems as _motion_problems
from calibration.plan import reference_station as _reference
from calibration.plan import scales_from_nominal as _scales
from calibration.result import jsonable, validate_result

from ..errors import CalibrationCancelled
from ..guard import narrow_limits
from .approach import FromBelow

#: Fraction of the progress bar spent moving and capturing; the solve takes the rest.
CAPTURE_SHARE = 0.8


# -- the plan -----------------------------------------------------------------------------

@dataclass
class Plan:
    """Where the head stops: a list of (pan_steps, tilt_steps), visited in this order.

    A good plan (see :func:`plan_from_ranges`) has a reference station, pan-only
    stations at its tilt, tilt-only stations at its pan, then mixed ones.

    A plan from ranges knows them (``ranges``, radians) and how many stations its sweeps are
    (``sweeps``): once the run has seen the sweeps it replaces the mixed stations, in place, by
    ones that put the board in every part of the image (:func:`calibration.plan.coverage_plan`).
    """

    stations: list[tuple[int, int]]
    reference: tuple[int, int] | None = None
    description: str = ""
    ranges: tuple | None = None
    sweeps: int = 0

    def __post_init__(self):
        try:
            pairs = [(int(p), int(t)) for p, t in self.stations]
        except (TypeError, ValueError):
            raise CalibrationError("a plan is a list of (pan_steps, tilt_steps) pairs of whole numbers") from None
        for (p, t), (p0, t0) in zip(pairs, self.stations):
            if p != p0 or t != t0:
                raise CalibrationError(f"plan station ({p0}, {t0}) is not in whole steps")
        if not pairs:
            raise CalibrationError("the plan has no stations")
        self.stations = pairs
        if self.reference is None:
            self.reference = _reference(pairs)
        else:
            self.reference = (int(self.reference[0]), int(self.reference[1]))

    def __len__(self) -> int:
        return len(self.stations)

    def __iter__(self):
        return iter(self.stations)

    @property
    def pan_only(self) -> list[tuple[int, int]]:
        """Stations at the reference's tilt (the reference included)."""
        return [s for s in self.stations if s[1] == self.reference[1]]

    @property
    def tilt_only(self) -> list[tuple[int, int]]:
        """Stations at the reference's pan (the reference included)."""
        return [s for s in self.stations if s[0] == self.reference[0]]

    def check_limits(self, limits, what: str = "limits") -> None:
        """Refuse a plan with any station outside ``limits`` (drivers.unit.Limits), before anything moves."""
        from drivers.errors import LimitError
        for axis, k in (("pan", 0), ("tilt", 1)):
            lo, hi = getattr(limits, axis)
            bad = [s for s in self.stations if not lo <= s[k] <= hi]
            if bad:
                vals = [s[k] for s in bad]
                worst = max(vals, key=lambda v: max(lo - v, v - hi))
                raise LimitError(f"the plan's {axis} range [{min(s[k] for s in self.stations)}, "
                                 f"{max(s[k] for s in self.stations)}] steps goes beyond the unit's {axis} {what} "
                                 f"[{lo}, {hi}] ({len(bad)} station(s), e.g. {worst}): narrow the {axis} range",
                                 axis, worst, (lo, hi))

    def check_motion(self, resolution=None) -> None:
        """Refuse a plan that can't calibrate (one axis only, too few stations, too small a range).

        ``resolution``: the unit's nominal radians per step (``drivers.unit.Resolution`` or a pair),
        to check ranges in degrees; without it only the structure is checked.
        """
        problems = _motion_problems(self.stations, self.reference, resolution)
        if problems:
            raise CalibrationError("the plan can't calibrate: " + "; ".join(problems))


def effective_limits(unit_limits, soft_limits):
    """The limits a run keeps to: the unit's intersected with the configured soft limits (guard.narrow_limits)."""
    return narrow_limits(unit_limits, soft_limits)


def _dist(a, b, scales) -> float:
    """Time-like distance between stations: the longer of the two axis moves (both axes run at once)."""
    sp, st = scales if scales is not None else (1.0, 1.0)
    return max(abs(a[0] - b[0]) * sp, abs(a[1] - b[1]) * st)


def _short_order(ref, pan_only, tilt_only, mixed, scales):
    """Reference, then the pan sweep, the tilt sweep, then the mixed stations by nearest neighbour."""
    order = [ref]

    def sweep(points, key):
        if not points:
            return
        pts = sorted(points, key=key)
        here = order[-1]
        # start at the end nearer where the head is; one pass to the other end
        if _dist(here, pts[-1], scales) < _dist(here, pts[0], scales):
            pts.reverse()
        order.extend(pts)

    sweep(pan_only, key=lambda s: s[0])
    # back to the reference pan before the tilt sweep
    sweep(tilt_only, key=lambda s: s[1])
    left = list(mixed)
    while left:
        here = order[-1]
        j = min(range(len(left)), key=lambda i: _dist(here, left[i], scales))
        order.append(left.pop(j))
    return order


def default_ranges_deg(limits, resolution) -> tuple[tuple[float, float], tuple[float, float]]:
    """The default plan's (pan, tilt) ranges in degrees, narrowed to what the unit's limits allow.

    ``limits`` has ``.pan``/``.tilt`` in steps (``drivers.unit.Limits``); ``resolution`` is radians per
    step. Only defaults are narrowed: a range the caller gives is checked, never changed.
    """
    return default_ranges(limits, resolution, degrees=True)


def plan_from_ranges(pan_range_deg, tilt_range_deg, stations: int = 25, resolution=None) -> Plan:
    """A plan over joint ranges in degrees: pan only, tilt only, then both, in short moves.

    Parameters
    ----------
    pan_range_deg, tilt_range_deg : (min, max) degrees
    stations : total number of stations (>= 9)
    resolution : the unit's nominal radians per step (``drivers.unit.Resolution`` or (pan, tilt));
        steps are computed through it

    The layout (reference, single-axis sweeps, a Halton spread of mixed
    stations) is :func:`calibration.plan.plan_steps`; this orders it so that
    every move is short and checks it can calibrate.
    """
    scales = _scales(resolution)
    if scales is None:
        raise CalibrationError("plan_from_ranges needs the unit's resolution (radians per step) to turn degrees "
                               "into steps")
    ranges = [check_range(name, r, degrees=True) for name, r in (("pan", pan_range_deg), ("tilt", tilt_range_deg))]
    steps = plan_steps(ranges[0], ranges[1], int(stations), scales[0], scales[1])
    # rounding can merge stations; keep the first of each
    seen, uniq = set(), []
    for s in steps:
        if s not in seen:
            seen.add(s)
            uniq.append(s)
    ref = uniq[0]
    pan_only = [s for s in uniq[1:] if s[1] == ref[1]]
    tilt_only = [s for s in uniq[1:] if s[0] == ref[0] and s[1] != ref[1]]
    mixed = [s for s in uniq[1:] if s[0] != ref[0] and s[1] != ref[1]]
    order = _short_order(ref, pan_only, tilt_only, mixed, scales)
    plan = Plan(order, reference=ref,
                description=f"{len(order)} stations over pan {pan_range_deg[0]:g}..{pan_range_deg[1]:g} deg, "
                            f"tilt {tilt_range_deg[0]:g}..{tilt_range_deg[1]:g} deg",
                ranges=tuple(ranges), sweeps=1 + len(pan_only) + len(tilt_only))
    plan.check_motion(scales)
    return plan


# -- the run ------------------------------------------------------------------------------

@dataclass
class _Emitter:
    on_event: Callable[[dict], None] | None

    def __call__(self, event: dict) -> None:
        if self.on_event is not None:
            self.on_event(event)


def _intrinsics(intrinsics):
    """(K, dist) from an earlier result dict, a HeadModel, or (K, dist); (None, None) for none."""
    if intrinsics is None:
        return None, None
    if isinstance(intrinsics, dict):
        try:
            return np.asarray(intrinsics["K"], float).reshape(3, 3), np.asarray(intrinsics.get("dist", [0] * 5), float)
        except (KeyError, ValueError) as e:
            raise CalibrationError(f"the intrinsics calibration has no usable K/dist: {e}") from None
    if hasattr(intrinsics, "K"):
        return np.asarray(intrinsics.K, float), np.asarray(intrinsics.dist, float)
    K, dist = intrinsics
    return np.asarray(K, float).reshape(3, 3), np.asarray(dist, float)


def intrinsics_size(intrinsics) -> tuple[int, int] | None:
    """The (width, height) the earlier calibration's intrinsics are for, when it says."""
    size = intrinsics.get("image_size") if isinstance(intrinsics, dict) else getattr(intrinsics, "image_size", None)
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        return None
    return w, h


def _size_mismatch(size, expected) -> str:
    return (f"the camera gives {size[0]}x{size[1]} images, but the intrinsics kept from the earlier calibration "
            f"are for {expected[0]}x{expected[1]}: estimate them from this run's views instead, or use a "
            "calibration made at the camera's image size")


def run_calibration(unit, camera, board: BoardSpec, plan: Plan, *, head_id: str, intrinsics=None,
                    on_event: Callable[[dict], None] | None = None, cancel: threading.Event | None = None,
                    settle_s: float = 0.3, min_corners: int = 12, move_timeout_s: float = 120.0,
                    soft_limits=None, detect: Callable | None = None, approach_steps=None) -> dict:
    """Drive a whole calibration run and return the result (spec section 4 plus extras).

    Parameters
    ----------
    unit : an opened ``drivers.unit.PanTiltUnit``
    camera : anything with ``.snapshot() -> ndarray`` (``drivers.camera.open_camera``)
    board : the board the camera sees
    plan : the stations
    head_id : recorded in the result
    intrinsics : an earlier calibration (result dict, HeadModel or (K, dist)) whose K and distortion
        are kept; else they are estimated from the run's own views. When it gives its image_size, a
        camera with another one fails the run before anything moves, naming both sizes
    on_event : called with each progress event (see the module docstring)
    cancel : set it to stop the run between stations (raises :class:`CalibrationCancelled`)
    settle_s : wait after the head has stopped before capturing (vibration dies down)
    min_corners : stations seeing fewer board corners are skipped
    soft_limits : optional narrower limits in steps (an object with ``.pan_steps``/``.tilt_steps`` like the
        configuration's, or with ``.pan``/``.tilt``, or ((pan_lo, pan_hi), (tilt_lo, tilt_hi))); a unit that
        can't report its own limits (Pelco-D) needs them
    detect : the detector, ``detect(image, board) -> Detection`` (default ``calibration.board.detect``)
    approach_steps : (pan, tilt) steps: come to every station from below by at least this much on each
        axis (a geared head's backlash lands the same count on two angles, one per side; :mod:`.approach`),
        recorded in the result; None: straight

    Raises
    ------
    LimitError : a station outside the unit's limits (before anything moves).
    CalibrationError : the run can't succeed; the message says why and what to change.
    CalibrationCancelled : ``cancel`` was set.
    """
    from calibration.solve import Station, calibrate
    from drivers.errors import CommandTimeout, LimitError, ProtocolError, UnavailableError

    if detect is None:
        from calibration.board import detect
    emit = _Emitter(on_event)
    n = len(plan)

    def failed(message: str, exc_type=CalibrationError, cancelled=False):
        emit({"type": "failed", "progress": progress, "error": message, "cancelled": cancelled})
        return exc_type(message)

    progress = 0.0
    try:
        limits = unit.limits()
        resolution = unit.resolution()
    except (UnavailableError, CommandTimeout, ProtocolError) as e:
        raise failed(f"the head is not answering ({e}): check its port, cable, power and baud rate") from e
    try:
        plan.check_limits(limits)
        if soft_limits is not None:
            plan.check_limits(narrow_limits(limits, soft_limits), "soft limits")
    except LimitError as e:
        emit({"type": "failed", "progress": 0.0, "error": str(e), "cancelled": False})
        raise
    try:
        plan.check_motion(resolution)
    except CalibrationError as e:
        raise failed(str(e)) from None
    K, dist = _intrinsics(intrinsics)
    expected_size = None if intrinsics is None else intrinsics_size(intrinsics)
    if expected_size is not None:   # one look before the first move: the wrong camera moves nothing
        try:
            first = np.asarray(camera.snapshot())
        except (PanTiltError, OSError) as e:
            raise failed(f"no image from the camera ({e}): check the camera source") from e
        size = (int(first.shape[1]), int(first.shape[0]))
        if size != expected_size:
            raise failed(_size_mismatch(size, expected_size))

    stations: list = []
    image_size = None
    seen_any = 0
    t_start = time.monotonic()
    planned = None
    mover = FromBelow(unit, approach_steps, narrow_limits(limits, soft_limits), move_timeout_s)
    for i, (ps, ts) in enumerate(plan.stations):
        if cancel is not None and cancel.is_set():
            raise failed(f"calibration cancelled after {i} of {n} stations", CalibrationCancelled, cancelled=True)
        if plan.ranges is not None and i == plan.sweeps:
            planned = _plan_for_coverage(plan, i, stations, image_size, board, K, dist, resolution)
            ps, ts = plan.stations[i]
        try:
            pos = mover.go(ps, ts)
        except LimitError:
            raise
        except CommandTimeout as e:
            _halt(unit)
            raise failed(f"station {i}: the head did not reach ({ps}, {ts}) steps ({e}): is it blocked, or not "
                         "answering? check the unit and its link") from e
        except (UnavailableError, ProtocolError) as e:
            raise failed(f"station {i}: the head is not answering ({e}): check its port, cable and power") from e
        if abs(pos[0] - ps) > 1 or abs(pos[1] - ts) > 1:
            raise failed(f"station {i}: the head stopped at ({pos[0]}, {pos[1]}) instead of ({ps}, {ts}) steps: "
                         "something stops it short (an obstacle, a soft limit, or lost steps)")
        if settle_s > 0:
            if cancel is not None:
                if cancel.wait(settle_s):
                    raise failed(f"calibration cancelled after {i} of {n} stations", CalibrationCancelled,
                                 cancelled=True)
            else:
                time.sleep(settle_s)
        try:
            image = camera.snapshot()
        except PanTiltError as e:
            raise failed(f"station {i}: no image from the camera ({e}): check the camera source") from e
        except OSError as e:
            raise failed(f"station {i}: no image from the camera ({e}): check the camera source") from e
        image = np.asarray(image)
        size = (int(image.shape[1]), int(image.shape[0]))
        if image_size is None:
            if expected_size is not None and size != expected_size:
                raise failed(f"station {i}: " + _size_mismatch(size, expected_size))
            image_size = size
        elif size != image_size:
            raise failed(f"station {i}: the camera's image size changed from {image_size} to {size} during the run")
        detection = detect(image, board)
        corners = len(detection.ids)
        progress = CAPTURE_SHARE * (i + 1) / n
        event = {"index": i, "pan_steps": int(ps), "tilt_steps": int(ts), "corners": int(corners),
                 "progress": progress, "image": image, "detection": detection,
                 "elapsed_s": time.monotonic() - t_start}
        if corners:
            seen_any += 1
        if corners < min_corners:
            emit({"type": "skipped", **event,
                  "reason": f"{corners} board corners seen, fewer than {min_corners}"})
            continue
        stations.append(Station(int(ps), int(ts), detection))
        emit({"type": "station", **event})

    if not stations:
        if seen_any:
            msg = (f"the board was never seen well enough: no station of {n} saw {min_corners} or more corners; "
                   "move the board closer or into the middle of the plan's ranges")
        else:
            msg = (f"the board was never seen in {n} stations: point the head at the board (the plan's ranges "
                   "must include where it is), check the lighting and the [board] dimensions and dictionary")
        raise failed(msg)
    problems = _motion_problems([(s.pan_steps, s.tilt_steps) for s in stations], plan.reference, resolution)
    if problems:
        raise failed(f"only {len(stations)} of {n} stations saw the board, which leaves too little: "
                     + "; ".join(problems) + " (aim the ranges at the board)")

    emit({"type": "solving", "progress": CAPTURE_SHARE, "message": f"solving from {len(stations)} stations"})

    def solve_progress(fraction, message=""):
        emit({"type": "solving", "progress": CAPTURE_SHARE + (1.0 - CAPTURE_SHARE) * min(max(fraction, 0.0), 1.0),
              "message": message})

    try:
        result = calibrate(stations, image_size, board, K=K, dist=dist, head=head_id,
                           nominal=(resolution.pan, resolution.tilt), progress=solve_progress)
    except CalibrationCancelled:   # stopped from its progress reports (a halt): not a failed fit
        raise
    except CalibrationError as e:
        raise failed(str(e)) from None
    try:   # a fit gone wild (e.g. a board seen at one distance only) must not become a stored, active result
        validate_result(jsonable(result))
    except ConfigError as e:
        raise failed(f"the fit gave an implausible calibration: {e}; check the board settings and the plan") from None
    result.setdefault("plan", {"stations": [list(s) for s in plan.stations], "description": plan.description})
    # the step maps hold at this resolution: a unit later put in another step mode gets them rescaled
    result["unit_resolution"] = {"pan": float(resolution.pan), "tilt": float(resolution.tilt)}
    if approach_steps is not None:   # the side the stations were seen from: pointing must finish from it too
        result["approach_steps"] = [int(v) for v in approach_steps]
    if planned is not None:
        result["plan"]["coverage"] = planned
        if planned.get("message"):
            result.setdefault("warnings", []).append(f"plan: {planned['message']}")
    result.setdefault("run", {"stations_planned": n, "stations_used": len(stations),
                              "skipped": n - len(stations), "duration_s": round(time.monotonic() - t_start, 3)})
    emit({"type": "done", "progress": 1.0, "rms_px": result.get("rms_px"), "stations": len(stations),
          "message": f"calibrated from {len(stations)} of {n} stations, RMS {result.get('rms_px', float('nan')):.3f} px"})
    return result


def _plan_for_coverage(plan: Plan, i: int, stations, image_size, board, K, dist, resolution) -> dict:
    """Replace the plan's stations from ``i`` on (those moving both axes) by ones that, as the decoupled
    model of the sweeps seen so far predicts, put the board in every cell of the image and as far into
    its corners as it goes (:func:`calibration.plan.coverage_plan`). The plan's list changes in place (the
    run iterates over it), inside the box of the stations already checked against the limits.
    Returns the record for the result: what the new stations are expected to cover, or why they stay.
    """
    from calibration.plan import coverage_plan
    from calibration.solve import decoupled_model
    try:
        model = decoupled_model(stations, image_size, K=K, dist=dist)
        cp = coverage_plan(model, board, *plan.ranges, len(plan) - i, resolution,
                           seen=np.concatenate([s.detection.pixels for s in stations]))
    except CalibrationError as e:
        return {"planned": False, "message": f"the stations moving both axes stay spread evenly: {e}"}
    (p_lo, t_lo), (p_hi, t_hi) = np.min(plan.stations, axis=0), np.max(plan.stations, axis=0)
    new = [(int(min(max(p, p_lo), p_hi)), int(min(max(t, t_lo), t_hi))) for p, t in cp.stations]
    plan.stations[i:] = _short_order(plan.stations[i - 1], [], [], new, _scales(resolution))[1:]
    return {"planned": True, **cp.as_dict()}


def _halt(unit) -> None:
    try:
        unit.halt()
    except PanTiltError:
        pass


def summary(result: dict) -> str:
    """A one-line human summary of a result."""
    pan, tilt = result.get("pan", {}), result.get("tilt", {})
    parts = [f"head {result.get('head', '?')}", f"{result.get('stations', '?')} stations",
             f"RMS {result.get('rms_px', float('nan')):.3f} px"]
    if "scale" in pan and "scale" in tilt:
        parts.append(f"pan {math.degrees(pan['scale']) * 3600:.3f} arcsec/step, "
                     f"tilt {math.degrees(tilt['scale']) * 3600:.3f} arcsec/step")
    check = result.get("model_check")
    if isinstance(check, dict) and not check.get("ok", True):
        parts.append("MODEL CHECK FAILED")
    return ", ".join(parts)

