"""Verification of the active calibration: is the head still where its model says? (spec section 8)

A verification fits no model. At a few stations spread over the image
(:func:`plan_verification`) it compares where the active calibration says each
detected board corner must appear (eq. 24 at the commanded steps) with where it
was detected, and reports

- the pointing error: the distance between the two per corner (median, max);
- the reprojection RMS: what a free camera pose per station leaves with the
  calibration's intrinsics (the detection noise, plus any change of the lens);
  a pointing error far above it is the head, not the detector;
- the drift of each axis's step map (eq. 8) that the detections imply: a least
  squares fit of the pan and tilt scale (relative change) and offset (angle)
  alone, everything else held at the calibration's values, with standard
  deviations from the Jacobian. Lost steps and a camera turned in its mount
  show up as offsets; a changed step scale as a scale.

Verdict ``drifted`` when the median pointing error exceeds ``drift_px``, or when
the fitted drift is significant (chi-square of the four numbers against their
covariance plus the calibration's own uncertainty) and would move the image by
more than ``drift_px`` somewhere in the head's range. The second catches a step
scale that is off by a fraction of a percent: small where the board is (near
the calibration's reference), pixels at the ends of the range.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2 as chi2_dist

from . import pose
from .board import BoardSpec
from .errors import CalibrationError, ConfigError
from .model import HeadModel, project_cam
from .refine import RefineData, predict
from .result import model_from_result
from .transforms import invert

#: stations a verification plans (issue: "5 to 9 stations")
MIN_STATIONS, MAX_STATIONS = 5, 9
#: a station counts when it sees this many corners; a verdict needs this many such stations
MIN_CORNERS, MIN_USABLE = 8, 3
#: the drift's significance test: chi-square of 4 numbers at this probability (0.1 % false alarms
#: from noise alone, before the drift must also matter by drift_px)
DRIFT_CHI2_P = 0.999
DRIFT_KEYS = ("pan_scale_rel", "tilt_scale_rel", "pan_offset_deg", "tilt_offset_deg")

# where the board's centre goes, in units of the half image from the principal point
_TARGETS = ((0, 0), (-1, -1), (1, -1), (-1, 1), (1, 1), (-1, 0), (1, 0), (0, -1), (0, 1))


# -- the plan -----------------------------------------------------------------------------

def plan_verification(model: HeadModel, board: BoardSpec, stations: int = 7, *, pan_limits=None,
                      tilt_limits=None, spread: float = 0.55, min_corners: int = 12) -> list[tuple[int, int]]:
    """Step positions (pan_steps, tilt_steps) that put the board across the image, from ``model``.

    The first station centres the board on the principal point; the others move its centre
    ``spread`` of the half image towards the corners, then the edges' middles, pulled back towards
    the centre where fewer than ``min_corners`` corners would stay in view. Steps are clipped to
    the limits (inclusive step counts) when given.

    Raises
    ------
    ConfigError
        ``stations`` outside 5..9 (key "stations").
    CalibrationError
        the model puts the board in no view within the limits.
    """
    if isinstance(stations, bool) or not isinstance(stations, int) or not MIN_STATIONS <= stations <= MAX_STATIONS:
        raise ConfigError(f"a verification has {MIN_STATIONS} to {MAX_STATIONS} stations, not {stations!r}", "stations")
    corners = board.corners_world()
    centre = np.array([[board.size[0] / 2, board.size[1] / 2, 0.0]])
    w, h = model.image_size
    pp = model.principal_point
    lim = _angle_limits(model, pan_limits, tilt_limits)
    start = _centring_start(model, centre, lim)
    out: list[tuple[int, int]] = []
    for tx, ty in _TARGETS[:stations]:
        f = spread
        for _ in range(8):
            target = pp + f * np.array([tx * w / 2, ty * h / 2])
            a = _solve_pixel(model, centre, target, start, lim)
            steps = _steps(model, a, pan_limits, tilt_limits)
            if _visible(model, corners, steps, w, h) >= min_corners or f == 0:
                break
            f = 0.0 if f < 0.1 else 0.7 * f
        if steps not in out:
            out.append(steps)
    if _visible(model, corners, out[0], w, h) < min_corners:
        raise CalibrationError("the calibration puts the board in no view within the head's limits: "
                               "a verification needs the board where it was calibrated")
    return out


def _angle_limits(model, pan_limits, tilt_limits):
    out = []
    for lims, scale, offset in ((pan_limits, model.pan_scale, model.pan_offset),
                                (tilt_limits, model.tilt_scale, model.tilt_offset)):
        if lims is None:
            out.append((-math.pi, math.pi))
        else:
            a = sorted(scale * np.asarray(lims, float) + offset)
            out.append((float(a[0]), float(a[1])))
    return out


def _centring_start(model, centre, lim):
    """The pose on a coarse grid within the limits that brings the board's centre nearest the principal point."""
    a, b = np.meshgrid(np.linspace(*lim[0], 37), np.linspace(*lim[1], 19))
    a, b = a.ravel(), b.ravel()
    T = invert(model.T_base_cam(a, b)) @ model.T_base_world                   # (n, 4, 4) world to camera
    P = np.einsum("nij,j->ni", T[:, :3, :3], centre[0]) + T[:, :3, 3]
    ok = P[:, 2] > 0
    if np.isfinite(model.distortion_limit):
        ok &= np.hypot(P[:, 0], P[:, 1]) < model.distortion_limit * P[:, 2]
    if not ok.any():
        raise CalibrationError("the calibration puts the board behind the camera at every pose within the limits")
    px = project_cam(np.where(ok[:, None], P, [0.0, 0.0, 1.0]), model.K, model.dist)
    d = np.where(ok, np.hypot(*(px - model.principal_point).T), np.inf)
    k = int(np.argmin(d))
    return _solve_pixel(model, centre, model.principal_point, (a[k], b[k]), lim)


def _solve_pixel(model, point, target, start, lim):
    def fun(x):
        px = model.project(point, x[0], x[1])[0]
        return np.where(np.isfinite(px), px - target, 1e4)
    lo = [lim[0][0], lim[1][0]]
    hi = [lim[0][1], lim[1][1]]
    x0 = np.clip(np.asarray(start, float), lo, hi)
    return least_squares(fun, x0, bounds=(lo, hi), xtol=1e-10, ftol=1e-10).x


def _steps(model, angles, pan_limits, tilt_limits):
    ps, ts = model.steps_from_angles(angles[0], angles[1])
    ps, ts = int(round(float(ps))), int(round(float(ts)))
    if pan_limits is not None:
        ps = int(np.clip(ps, min(pan_limits), max(pan_limits)))
    if tilt_limits is not None:
        ts = int(np.clip(ts, min(tilt_limits), max(tilt_limits)))
    return ps, ts


def _visible(model, corners, steps, w, h, margin: float = 3.0) -> int:
    px = model.project_steps(corners, *steps)
    ok = (np.isfinite(px).all(axis=1) & (px[:, 0] >= margin) & (px[:, 0] <= w - 1 - margin)
          & (px[:, 1] >= margin) & (px[:, 1] <= h - 1 - margin))
    return int(ok.sum())


# -- the drift of the step maps -----------------------------------------------------------

def drifted_model(model: HeadModel, drift) -> HeadModel:
    """``model`` with its step maps changed by ``drift`` = (pan_scale_rel, tilt_scale_rel, pan_offset, tilt_offset)
    (relative, relative, radians, radians)."""
    d = np.asarray(drift, float)
    return model.copy(pan_scale=model.pan_scale * (1.0 + d[0]), tilt_scale=model.tilt_scale * (1.0 + d[1]),
                      pan_offset=model.pan_offset + d[2], tilt_offset=model.tilt_offset + d[3])


def fit_drift(model: HeadModel, data: RefineData, *, f_scale: float = 1.0):
    """The step-map drift the detections in ``data`` imply, everything else held at ``model``.

    Returns
    -------
    drift : (4,) pan_scale_rel, tilt_scale_rel, pan_offset (rad), tilt_offset (rad)
    cov : (4, 4) its covariance, sigma^2 (J^T J)^-1 with sigma from the residuals
    errors : (M, 2) predicted - detected pixels with the drift applied
    """
    def fun(x):
        return (predict(drifted_model(model, x), data) - data.pixels).ravel()

    sol = least_squares(fun, np.zeros(4), method="trf", loss="soft_l1", f_scale=f_scale, x_scale="jac",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    r = fun(sol.x)
    m, n = r.size, 4
    sigma2 = float(r @ r) / max(m - n, 1)
    JtJ = sol.jac.T @ sol.jac
    try:
        cov = sigma2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        cov = sigma2 * np.linalg.pinv(JtJ)
    return sol.x, cov, r.reshape(-1, 2)


def _calibration_cov(model: HeadModel, uncertainty: dict | None) -> np.ndarray:
    """The active calibration's own uncertainty of the four numbers (diagonal, from its result's
    ``uncertainty``): a drift within it is the calibration's error, not the head's."""
    C = np.zeros((4, 4))
    if not isinstance(uncertainty, dict):
        return C
    for i, (key, scale) in enumerate((("pan_scale", model.pan_scale), ("tilt_scale", model.tilt_scale))):
        v = uncertainty.get(key)
        if isinstance(v, (int, float)) and math.isfinite(v):
            C[i, i] = (v / scale) ** 2
    # The offsets are not fitted by a calibration (they are 0 by the frames' definition); what can
    # stand in for them is T8's turn about the camera's y (like pan) and x (like tilt) axes.
    rot = uncertainty.get("T_tilt_cam_rotation_cam")
    if isinstance(rot, (list, tuple)) and len(rot) == 3 and all(isinstance(v, (int, float)) for v in rot):
        C[2, 2], C[3, 3] = float(rot[1]) ** 2, float(rot[0]) ** 2
    return C


def implied_pointing_px(model: HeadModel, drift, range_steps) -> float:
    """The largest shift (px) of the image centre that ``drift`` causes over a 5 x 5 grid of ``range_steps``
    ({"pan": (lo, hi), "tilt": (lo, hi)} in steps): how far off the calibration would point there."""
    moved = drifted_model(model, drift)
    ps, ts = np.meshgrid(np.linspace(*range_steps["pan"], 5), np.linspace(*range_steps["tilt"], 5))
    ps, ts = ps.ravel(), ts.ravel()
    d_base = model.T_base_cam(*model.angles_from_steps(ps, ts))[:, :3, 2]          # the optical axes (25, 3)
    R = moved.T_base_cam(*moved.angles_from_steps(ps, ts))[:, :3, :3]
    d_cam = np.einsum("nji,nj->ni", R, d_base)                                        # R^T d per pose
    if np.any(d_cam[:, 2] <= 0):
        return float("inf")
    shift = project_cam(d_cam, model.K, model.dist) - model.principal_point
    return float(np.max(np.hypot(shift[:, 0], shift[:, 1])))


# -- the verification ---------------------------------------------------------------------

def _model_and_uncertainty(calibration):
    if isinstance(calibration, HeadModel):
        return calibration, None
    if isinstance(calibration, dict):
        return model_from_result(calibration), calibration.get("uncertainty")
    raise TypeError(f"verify() needs a HeadModel or a calibration result dict, not {type(calibration).__name__}")


def verify(calibration, stations: Sequence, *, calibration_id: str | None = None, drift_px: float = 1.0,
           range_steps: dict | None = None, min_corners: int = MIN_CORNERS, chi2_p: float = DRIFT_CHI2_P,
           uncertainty: dict | None = None) -> dict:
    """Check ``calibration`` against what the camera saw at ``stations``; spec section 8's result.

    Parameters
    ----------
    calibration : the active calibration, a result dict (spec section 4; its ``uncertainty`` is used)
        or a :class:`HeadModel`
    stations : :class:`calibration.solve.Station` records (commanded steps and the board detection)
    calibration_id : the stored calibration's id, reported as ``"calibration"``
    drift_px : the head's threshold (config section 7, default 1.0)
    range_steps : {"pan": (lo, hi), "tilt": (lo, hi)} steps over which a drift of the step maps
        must stay below ``drift_px``: the head's limits (what the service should pass); default
        the stations' own span
    uncertainty : the calibration's ``uncertainty`` when ``calibration`` is a model

    Returns
    -------
    dict with spec section 8's keys (``kind``, ``calibration``, ``stations``, ``pointing_error_px``,
    ``reprojection_rms_px``, ``drift``, ``verdict``) and extras: ``drift_std`` (1-sigma, same
    keys), ``drift_test`` (chi2, its limit, per-number z, the implied pointing error over
    ``range_steps``), ``residual_rms_px`` (after the drift fit), ``reasons`` and ``message``,
    ``corners``, ``stations_planned`` and ``stations_detail``.

    Raises
    ------
    CalibrationError
        fewer than 3 stations see at least ``min_corners`` corners (no verdict is possible: the
        board is not in view, or the head is far from where its calibration says).
    """
    model, unc = _model_and_uncertainty(calibration)
    if uncertainty is not None:
        unc = uncertainty
    if not (isinstance(drift_px, (int, float)) and not isinstance(drift_px, bool) and drift_px > 0):
        raise ConfigError(f"drift_px must be a positive number of pixels, not {drift_px!r}", "drift_px")
    stations = list(stations)
    detail, used, errs = [], [], []
    sum_sq, n_pose = 0.0, 0
    for i, s in enumerate(stations):
        det = s.detection
        n = 0 if det is None else len(np.asarray(det.pixels).reshape(-1, 2))
        row = {"index": i, "pan_steps": int(s.pan_steps), "tilt_steps": int(s.tilt_steps), "corners": n,
               "used": False, "pointing_median_px": None, "pointing_max_px": None, "reprojection_rms_px": None}
        detail.append(row)
        if n < min_corners:
            continue
        obj = np.asarray(det.object_points, float).reshape(-1, 3)
        px = np.asarray(det.pixels, float).reshape(-1, 2)
        pred = model.project_steps(obj, s.pan_steps, s.tilt_steps)
        e = np.linalg.norm(pred - px, axis=1)
        e = np.where(np.isfinite(e), e, np.inf)   # a corner the model puts out of sight is as far off as can be
        row.update(used=True, pointing_median_px=float(np.median(e)), pointing_max_px=float(e.max()))
        errs.append(e)
        used.append(s)
        try:
            p = pose.estimate_pose(det, model.K, model.dist)
            row["reprojection_rms_px"] = p.rms_px
            sum_sq += p.rms_px ** 2 * p.n
            n_pose += p.n
        except CalibrationError:
            pass
    if len(used) < MIN_USABLE:
        seen = sum(r["corners"] > 0 for r in detail)
        raise CalibrationError(f"a verification needs {MIN_USABLE} stations that see at least {min_corners} board "
                               f"corners; {len(used)} of {len(stations)} did ({seen} saw any): is the board in view "
                               "where it was calibrated?")
    e = np.concatenate(errs)
    data = RefineData.from_stations(used, (), model)
    drift, cov_fit, res = fit_drift(model, data)
    cov = cov_fit + _calibration_cov(model, unc)
    std_fit = np.sqrt(np.maximum(np.diag(cov_fit), 0.0))
    try:
        stat = float(drift @ np.linalg.solve(cov, drift))
    except np.linalg.LinAlgError:
        stat = float(drift @ np.linalg.pinv(cov) @ drift)
    limit = float(chi2_dist.ppf(chi2_p, 4))
    z = drift / np.sqrt(np.maximum(np.diag(cov), 1e-300))
    if range_steps is None:
        ps = [s.pan_steps for s in used]
        ts = [s.tilt_steps for s in used]
        range_steps = {"pan": (min(ps), max(ps)), "tilt": (min(ts), max(ts))}
    range_steps = {k: (float(min(range_steps[k])), float(max(range_steps[k]))) for k in ("pan", "tilt")}
    implied = implied_pointing_px(model, drift, range_steps)

    median, worst = float(np.median(e)), float(np.max(e))
    reasons = []
    if median > drift_px:
        reasons.append(f"the median pointing error {median:.2f} px is above the threshold of {drift_px:g} px")
    significant = stat > limit
    if significant and implied > drift_px:
        reasons.append(f"the step maps drifted ({_drift_text(drift)}; chi-square {stat:.1f} against {limit:.1f} "
                       f"for noise) by enough to point up to {implied:.2f} px off within pan "
                       f"{range_steps['pan'][0]:.0f}..{range_steps['pan'][1]:.0f}, tilt "
                       f"{range_steps['tilt'][0]:.0f}..{range_steps['tilt'][1]:.0f} steps")
    verdict = "drifted" if reasons else "ok"
    message = ("; ".join(reasons) if reasons else
               f"the calibration holds: median pointing error {median:.2f} px (threshold {drift_px:g} px), "
               f"step drift within noise or under {drift_px:g} px over the range")
    to_out = np.array([1.0, 1.0, 180.0 / math.pi, 180.0 / math.pi])
    return {
        "kind": "verify",
        "calibration": calibration_id,
        "stations": len(used),
        "pointing_error_px": {"median": median, "max": worst, "rms": float(np.sqrt(np.mean(e ** 2))),
                              "p95": float(np.percentile(e, 95))},
        "reprojection_rms_px": float(math.sqrt(sum_sq / n_pose)) if n_pose else None,
        "drift": dict(zip(DRIFT_KEYS, map(float, drift * to_out))),
        "verdict": verdict,
        "drift_std": dict(zip(DRIFT_KEYS, map(float, std_fit * to_out))),
        "drift_test": {"chi2": stat, "chi2_limit": limit, "significant": bool(significant),
                       "z": dict(zip(DRIFT_KEYS, map(float, z))), "implied_px": implied,
                       "range_steps": {k: list(v) for k, v in range_steps.items()},
                       "includes_calibration_uncertainty": bool(np.any(_calibration_cov(model, unc)))},
        "residual_rms_px": float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))),
        "drift_px": float(drift_px),
        "reasons": reasons,
        "message": message,
        "corners": int(e.size),
        "stations_planned": len(stations),
        "stations_detail": detail,
    }


def _drift_text(drift) -> str:
    parts = []
    for name, rel, off in (("pan", drift[0], drift[2]), ("tilt", drift[1], drift[3])):
        parts.append(f"{name} scale {1e2 * rel:+.3f} %, offset {math.degrees(off):+.4f} deg")
    return ", ".join(parts)


def improves(new: dict, old: dict) -> bool:
    """Whether verification ``new`` (of a fresh calibration) points better than ``old`` (the drifted one):
    its verdict is ok and its median pointing error is below the old one's."""
    return new.get("verdict") == "ok" and new["pointing_error_px"]["median"] < old["pointing_error_px"]["median"]


# -- backlash: the dead band at one station, and whether it grew -------------------------------------

def dead_band(model: HeadModel, below, above, pan_steps: int, tilt_steps: int, *,
              min_corners: int = MIN_CORNERS) -> dict:
    """The dead band (backlash) per axis at one station, read through the calibration.

    ``below`` and ``above``: board detections at the same commanded (``pan_steps``, ``tilt_steps``), reached
    from below and from above. Each is explained by the step counts that ``model`` would have to be at
    to see it (a two-parameter fit, everything else held); their difference is how far the gears' output
    lags the count between the two sides: above minus below, in steps (positive: a dead band).

    Returns {"pan_steps", "tilt_steps", "pan_deg", "tilt_deg", "std_steps": [pan, tilt], "std_deg",
    "station": [pan, tilt], "corners": [below, above]}.

    Raises
    ------
    CalibrationError : either view sees fewer than ``min_corners`` board corners.
    """
    fits = []
    for side, det in (("below", below), ("above", above)):
        n = 0 if det is None else len(np.asarray(det.pixels).reshape(-1, 2))
        if n < min_corners:
            raise CalibrationError(f"the dead band needs the board in view at pan {pan_steps}, tilt {tilt_steps} "
                                   f"steps from both sides; approached from {side} it saw {n} corners, fewer than "
                                   f"{min_corners}")
        obj = np.asarray(det.object_points, float).reshape(-1, 3)
        px = np.asarray(det.pixels, float).reshape(-1, 2)

        def fun(x, obj=obj, px=px):
            return (model.project_steps(obj, pan_steps + x[0], tilt_steps + x[1]) - px).ravel()
        sol = least_squares(fun, np.zeros(2), method="trf", loss="soft_l1", f_scale=1.0, x_scale="jac",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=100)
        r = fun(sol.x)
        sigma2 = float(r @ r) / max(r.size - 2, 1)
        cov = sigma2 * np.linalg.pinv(sol.jac.T @ sol.jac)
        fits.append((sol.x, cov, n))
    (b, cb, nb), (a, ca, na) = fits
    band, std = a - b, np.sqrt(np.maximum(np.diag(ca + cb), 0.0))
    per_step = np.degrees([abs(model.pan_scale), abs(model.tilt_scale)])
    return {"pan_steps": float(band[0]), "tilt_steps": float(band[1]),
            "pan_deg": float(band[0] * per_step[0]), "tilt_deg": float(band[1] * per_step[1]),
            "std_steps": [float(v) for v in std], "std_deg": [float(v) for v in std * per_step],
            "station": [int(pan_steps), int(tilt_steps)], "corners": [int(nb), int(na)]}


def backlash_finding(band: dict, reference: dict | None, *, growth_deg: float, approach_steps=None) -> dict:
    """Whether the dead band ``band`` (:func:`dead_band`) grew against ``reference`` (an earlier figure of the
    same head: {"pan_deg", "tilt_deg"}, with "run" or "calibration" saying whose; None: none yet) by more
    than ``growth_deg`` (and three standard deviations), and whether ``approach_steps`` (the head's, or None)
    still covers it. Returns ``band`` with "grown", "grown_axes", "reference", "growth_deg",
    "approach_steps", "covered" and "message"."""
    axes = ("pan", "tilt")
    grown = []
    if reference is not None:
        for i, axis in enumerate(axes):
            was = reference.get(f"{axis}_deg")
            if isinstance(was, (int, float)) and band[f"{axis}_deg"] - was > growth_deg + 3 * band["std_deg"][i]:
                grown.append(axis)
    parts = [f"dead band pan {band['pan_deg']:.3f} deg ({band['pan_steps']:.1f} steps), tilt "
             f"{band['tilt_deg']:.3f} deg ({band['tilt_steps']:.1f} steps)"]
    if grown:
        whose = reference.get("run") or reference.get("calibration") or "the previous figure"
        parts.append("GROWN on " + " and ".join(f"{axis} from {reference[f'{axis}_deg']:.3f} deg" for axis in grown)
                     + f" ({whose}), more than {growth_deg:g} deg: the gears wear or loosen; check the head")
    elif reference is not None:
        parts.append(f"within {growth_deg:g} deg of the previous figure")
    uncovered = [axis for i, axis in enumerate(axes)
                 if band[f"{axis}_steps"] > (0 if approach_steps is None else approach_steps[i])
                 and band[f"{axis}_deg"] > growth_deg]
    if uncovered:
        need = [max(int(math.ceil(band[f"{axis}_steps"])) + 1, 0 if approach_steps is None else approach_steps[i])
                for i, axis in enumerate(axes)]
        parts.append("approach_steps " + ("is not set" if approach_steps is None else f"{list(approach_steps)} is shorter")
                     + f" than the band on {' and '.join(uncovered)}: pointing lands a band apart by the side it "
                       f"comes from; set heads.approach_steps = {need} (and recalibrate)")
    return {**band, "grown": bool(grown), "grown_axes": grown, "reference": reference, "growth_deg": float(growth_deg),
            "approach_steps": None if approach_steps is None else [int(v) for v in approach_steps],
            "covered": not uncovered, "message": "; ".join(parts)}
