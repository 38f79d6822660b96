"""The whole calibration: detections at stations in, the result dict (spec section 4) out.

Pipeline (MODEL.md): intrinsics (unless given) -> camera pose T1 per station ->
step-to-angle per axis from the pan-only and tilt-only stations (paper 3.2) ->
T8 by the paper's Tsai-Lenz (3.3) -> T6 averaged over stations -> joint
refinement of everything (the paper's discussion), with the extended axis model
when the data can tell it from the paper's.

The station plans are :mod:`calibration.plan`'s; synthetic stations for tests
and benchmarks are :mod:`calibration.synthetic`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import coverage as coverage_mod
from . import handeye, pose, refine, step_angle
from .board import BoardSpec, Detection
from .errors import CalibrationError
from .model import HeadModel, T_base_tilt
from .plan import reference_index, scales_from_nominal
from .result import result_from_model


@dataclass
class Station:
    """One stop of the head: the unit's step counts and what the camera saw there."""

    pan_steps: int
    tilt_steps: int
    detection: Detection   # or anything with ids (N,), object_points (N, 3), pixels (N, 2)


# -- the pipeline -------------------------------------------------------------------------

#: Stations seeing fewer corners are not used (a pose from fewer is too weak to help).
MIN_CORNERS = 8
#: Fewest usable stations: 3 pan-only, 3 tilt-only (sharing a reference) and a few mixed.
MIN_STATIONS = 7
#: With intrinsics from the views, the joint refinement fits p1, p2 even when calibrateCamera's
#: significance test dropped them: tangential distortion and the principal point together mimic a
#: small rotation of the camera on the head (cx-T8 rotation correlation ~0.97), so a p1, p2 of a few
#: 1e-4 that the views can't tell from 0, forced to 0, biases T8's rotation by several of its sigmas
#: (a 20-seed study of one rig: 0.035 deg mean bias against a 0.009 deg sigma that only holds with
#: the right p1, p2; fitting them: no bias, 0.03 deg sigma).
JOINT_FITS_TANGENTIAL = True
#: The model check passes when the joint RMS is within this factor of what the corner noise explains.
MODEL_CHECK_RATIO = 1.25


#: A station whose median corner error is this many times the typical station's (and above
#: OUTLIER_MIN_PX) is left out.
OUTLIER_FACTOR = 5.0
OUTLIER_MIN_PX = 1.0


def _station_rms(errors, station, n):
    """RMS pixel error per station (n,) from corner errors (M, 2) and their station index (M,)."""
    e2 = np.sum(np.asarray(errors) ** 2, axis=1)
    return np.sqrt(np.bincount(station, weights=e2, minlength=n) / np.maximum(np.bincount(station, minlength=n), 1))


def _station_median(errors, station, n):
    """Median corner error distance per station (n,)."""
    e = np.linalg.norm(np.asarray(errors), axis=1)
    return np.array([np.median(e[station == k]) if np.any(station == k) else 0.0 for k in range(n)])


def _finite(x, default=None):
    x = float(x)
    return x if np.isfinite(x) else default


def calibrate(stations, image_size, board: BoardSpec | None = None, *, K=None, dist=None, head: str = "",
              nominal=None, progress: Callable[[float, str], None] | None = None,
              corner_noise_px: float | None = None, refine_intrinsics: bool | None = None,
              axis_model: str = "auto", fix_k3: bool | None = True, fix_tangential: bool | None = None,
              min_corners: int = MIN_CORNERS, max_residual_points: int = 2000) -> dict:
    """Calibrate a head from its stations; the spec section 4 result with the extras.

    Parameters
    ----------
    stations : sequence of :class:`Station`; the plan moves pan alone, tilt alone (both from one
        reference station), then both
    image_size : (width, height) pixels
    board : the board (kept for the record; the detections carry the object points)
    K, dist : intrinsics from an earlier calibration; estimated from these views when None
    head : head id for the result
    nominal : the unit's own idea of its scales, {"pan_scale", "tilt_scale"} (or a pair, or a
        model): a fitted scale far from it is reported in ``warnings``
    progress : optional ``progress(fraction, message)`` callback
    corner_noise_px : the detector's per-coordinate corner noise when known; else it is estimated
        from the per-station pose fits (which don't depend on the head model)
    refine_intrinsics : refine K and dist jointly (default: only when they were not given)
    axis_model : "auto" (extended when the data can tell d, s from 0, else the paper's),
        "paper" or "extended"
    fix_k3, fix_tangential : keep k3 / p1, p2 at 0 (True), fit them (False), or let the
        intrinsics step decide from their significance (None); k3 is fixed by default. With
        intrinsics from the views and ``fix_tangential=None`` the joint refinement fits p1, p2
        even when calibrateCamera dropped them (see ``JOINT_FITS_TANGENTIAL``)

    Raises
    ------
    CalibrationError
        too few stations seeing the board, one axis only, too small a range (the message says
        what to change).
    """
    def report(fraction, message):
        if progress is not None:
            progress(float(fraction), message)

    stations = list(stations)
    if axis_model not in ("auto", "paper", "extended"):
        raise CalibrationError(f"axis_model must be 'auto', 'paper' or 'extended', not {axis_model!r}")
    counts, usable = _usable(stations, min_corners, report)
    intr = _intrinsics(stations, usable, image_size, K, dist, refine_intrinsics, fix_k3, fix_tangential, report)
    report(0.15, "camera pose per station")
    poses, idx = _poses(stations, usable, intr)
    used = [stations[i] for i in idx]
    T1 = np.array([poses[i].T_cam_world for i in idx])
    ps = np.array([s.pan_steps for s in used], float)
    ts = np.array([s.tilt_steps for s in used], float)
    report(0.25, "step-to-angle per axis")
    fits, groups = _step_fits(ps, ts, T1)
    report(0.35, "camera-to-tilt (Tsai-Lenz)")
    decoupled, he, t6_spread = _decoupled(intr, image_size, fits, ps, ts, T1)
    report(0.45, "joint refinement")
    joint = _joint(decoupled, used, idx, intr, axis_model)
    report(0.9, "model check")
    check = _model_check(joint, poses, intr, corner_noise_px)
    model, fit, data = joint.model, joint.fit, joint.data
    cov = coverage_mod.coverage(model, data.pixels)
    dec = result_from_model(decoupled, rms_px=joint.decoupled_rms, stations=len(joint.idx), method="decoupled")
    dec = {k: dec[k] for k in ("K", "dist", "pan", "tilt", "T_tilt_cam", "T_base_world", "rms_px")}
    std = fit.std
    ext = fit.extra.get("extended", {"d": model.tilt_axis_offset, "s": model.tilt_axis_skew,
                                     "std_d": std.get("d", 0.0), "std_s": std.get("s", 0.0)})
    report(1.0, "done")
    return result_from_model(
        model, head=head, rms_px=fit.rms_px, stations=len(joint.idx), method="joint",
        axis_model=joint.axis_model,
        stations_detail=_stations_detail(stations, counts, joint), step_fit=_step_fit_record(fits, groups, idx),
        decoupled=dec, uncertainty=_uncertainty(fit),
        # the fit's whole parameter covariance (refine's names): what uses the calibration (triangulation)
        # propagates it, correlations included (the principal point and T8's turn correlate ~0.97)
        covariance={"parameters": list(fit.names), "matrix": [[float(v) for v in row] for row in fit.cov]},
        extended_fit={k: float(v) for k, v in ext.items()},
        model_check={**check, "coverage_ok": cov["ok"], "coverage_message": cov["message"]},
        coverage=cov,
        residuals=_residuals(joint, max_residual_points),
        handeye={"pairs": int(len(he.pairs)), "rotation_rms_deg": float(np.degrees(he.rotation_rms_rad)),
                 "translation_rms_m": he.translation_rms_m, "axis_spread": he.axis_spread,
                 "T_base_world_spread_deg": float(np.degrees(t6_spread[:, 0].max())),
                 "T_base_world_spread_m": float(t6_spread[:, 1].max())},
        intrinsics={"source": "given" if intr.given else "views", "refined": bool(intr.refine),
                    "rms_px": intr.rms_px, "fix_k3": bool(intr.fix_k3),
                    "fix_tangential": bool(intr.joint_fix_tangential),
                    "fix_tangential_views": bool(intr.fix_tangential)},
        board=None if board is None else {"type": board.type, "squares": list(board.squares),
                                          "square_length": board.square_length},
        warnings=_warnings(stations, model, nominal, joint, poses, cov),
        refine={"nfev": fit.nfev, "parameters": list(fit.names), "loss": "soft_l1",
                "f_scale_px": 1.0, "outliers": fit.outliers})


#: Fewest stations for :func:`decoupled_model`: the reference and two more on each axis (the step fits).
MIN_DECOUPLED_STATIONS = 5


def decoupled_model(stations, image_size, *, K=None, dist=None, min_corners: int = MIN_CORNERS) -> HeadModel:
    """The paper's decoupled model (steps 1-4 of :func:`calibrate`, no joint refinement) from a few stations.

    Enough to predict where the board will be seen at other stations: the automated run plans its
    stations that move both axes from what its single-axis sweeps saw (:func:`calibration.plan.coverage_plan`).
    ``K``, ``dist``: intrinsics to keep, else estimated from these views. Raises :class:`CalibrationError`
    as :func:`calibrate` does when the stations are too few (fewer than :data:`MIN_DECOUPLED_STATIONS`).
    """
    stations = list(stations)
    counts, usable = _usable(stations, min_corners, lambda *_: None, MIN_DECOUPLED_STATIONS)
    intr = _intrinsics(stations, usable, image_size, K, dist, False, True, None, lambda *_: None)
    poses, idx = _poses(stations, usable, intr, MIN_DECOUPLED_STATIONS)
    T1 = np.array([poses[i].T_cam_world for i in idx])
    ps = np.array([stations[i].pan_steps for i in idx], float)
    ts = np.array([stations[i].tilt_steps for i in idx], float)
    fits, _ = _step_fits(ps, ts, T1)
    return _decoupled(intr, image_size, fits, ps, ts, T1)[0]


# -- the steps ------------------------------------------------------------------------------

def _usable(stations, min_corners: int, report, min_stations: int = MIN_STATIONS):
    """Corners per station (n,) and which stations see enough of them (n,) bool; refuses too few."""
    counts = np.array([len(np.asarray(s.detection.pixels).reshape(-1, 2)) if s.detection is not None else 0
                       for s in stations])
    usable = counts >= min_corners
    report(0.02, f"{int(usable.sum())} of {len(stations)} stations see at least {min_corners} corners")
    if usable.sum() < min_stations:
        raise CalibrationError(
            f"only {int(usable.sum())} of {len(stations)} stations see at least {min_corners} board corners; "
            f"calibration needs {min_stations} or more: point the head at the board, move the board closer, "
            "or add stations")
    return counts, usable


@dataclass
class _Intrinsics:
    """K and distortion the pipeline starts from, and which of their terms the joint fit frees."""

    K: np.ndarray
    dist: np.ndarray
    given: bool                  # from an earlier calibration, not these views
    refine: bool                 # refined in the joint fit
    fix_k3: bool
    fix_tangential: bool         # as the views (or the given dist) decided
    joint_fix_tangential: bool   # in the joint fit
    rms_px: float | None = None  # calibrateCamera's, with intrinsics from the views


def _intrinsics(stations, usable, image_size, K, dist, refine, fix_k3, fix_tangential, report) -> _Intrinsics:
    """Step 1: the given intrinsics, or calibrateCamera's from the usable stations' views."""
    given = K is not None
    if given:
        K = np.asarray(K, float).reshape(3, 3)
        dist = pose.dist5(np.zeros(5) if dist is None else dist)
        rms = None
        # Refining given intrinsics: keep exactly-zero terms at zero when not told otherwise.
        fix_k3 = bool(dist[4] == 0.0) if fix_k3 is None else fix_k3
        fix_tangential = bool(np.all(dist[2:4] == 0.0)) if fix_tangential is None else fix_tangential
    else:
        report(0.05, "intrinsics")
        K, dist, rms, info = pose.calibrate_intrinsics(
            [stations[i].detection for i in np.flatnonzero(usable)], image_size, fix_k3=fix_k3,
            fix_tangential=fix_tangential, return_info=True)
        joint_fixed = (bool(fix_tangential) if fix_tangential is not None
                       else info["fix_tangential"] and not JOINT_FITS_TANGENTIAL)
        fix_k3, fix_tangential = info["fix_k3"], info["fix_tangential"]
    if refine is None:
        refine = not given
    if given or not refine:
        joint_fixed = fix_tangential
    return _Intrinsics(K, dist, given, refine, fix_k3, fix_tangential, joint_fixed, rms)


def _poses(stations, usable, intr: _Intrinsics, min_stations: int = MIN_STATIONS):
    """Step 2: the camera pose T1 of every usable station; ({index: Pose}, sorted indices (S,))."""
    poses: dict[int, pose.Pose] = {}
    for i in np.flatnonzero(usable):
        try:
            poses[i] = pose.estimate_pose(stations[i].detection, intr.K, intr.dist)
        except CalibrationError:
            usable[i] = False
    idx = np.array(sorted(poses))
    if len(idx) < min_stations:
        raise CalibrationError(f"only {len(idx)} stations give a camera pose; calibration needs {min_stations}")
    return poses, idx


def _step_fits(ps, ts, T1):
    """Step 3 (paper 3.2): step to angle per axis from the pan-only and tilt-only stations.

    Returns ({"pan": AxisFit, "tilt": AxisFit}, {"pan": group, "tilt": group}), groups indexing ``ps``.
    """
    ref = reference_index(ps, ts)
    groups = {"pan": np.flatnonzero(ts == ts[ref]), "tilt": np.flatnonzero(ps == ps[ref])}
    fits = {}
    for name, steps in (("pan", ps), ("tilt", ts)):
        group = groups[name]
        r = int(np.flatnonzero(group == ref)[0])
        fits[name] = step_angle.fit_axis(steps[group], T1[group], ref=r, name=name)
    return fits, groups


def _decoupled(intr: _Intrinsics, image_size, fits, ps, ts, T1):
    """Step 4 (paper 3.3): T8 by Tsai-Lenz and T6 averaged over the stations; the decoupled model."""
    pan = fits["pan"].scale * ps
    tilt = fits["tilt"].scale * ts
    handeye.check_motion(pan, tilt)
    T9 = T_base_tilt(pan, tilt)
    he = handeye.hand_eye(T1, T9)
    T6, _, t6_spread = handeye.T_base_world_from_stations(T9, he.T_tilt_cam, T1)
    model = HeadModel(K=intr.K, dist=intr.dist, image_size=image_size, pan_scale=fits["pan"].scale,
                      tilt_scale=fits["tilt"].scale, T_tilt_cam=he.T_tilt_cam, T_base_world=T6)
    return model, he, t6_spread


@dataclass
class _Joint:
    """The joint refinement's outcome."""

    fit: refine.Refined
    axis_model: str              # "paper" or "extended", as used
    data: refine.RefineData      # the kept stations' corners
    all_data: refine.RefineData  # every posed station's corners
    idx_all: np.ndarray          # (S,) station indices with a pose
    idx: np.ndarray              # (S',) those kept
    rejected: dict               # station index -> its median corner error (px) when left out
    decoupled_rms: float

    @property
    def model(self) -> HeadModel:
        return self.fit.model


def _joint(decoupled: HeadModel, used, idx, intr: _Intrinsics, axis_model: str) -> _Joint:
    """Step 5: refine everything together; a station whose corners all miss is left out and the fit repeated.

    (The head was not where it said, or a wrong detection: the robust loss alone only limits the damage.)
    """
    names = refine.layout(intrinsics=intr.refine, fix_k3=intr.fix_k3, fix_tangential=intr.joint_fix_tangential,
                          extended=axis_model == "extended")
    all_data = refine.RefineData.from_stations(used, names, decoupled)
    dec_err = refine.predict(decoupled, all_data) - all_data.pixels
    dec_rms = float(np.sqrt(np.mean(np.sum(dec_err ** 2, axis=1))))
    keep = np.arange(len(used))
    rejected: dict[int, float] = {}
    start = decoupled
    for _ in range(3):
        data = refine.RefineData.from_stations([used[k] for k in keep], names, decoupled)
        if axis_model == "auto":
            fit, chosen = refine.refine_with_axis_model(start, data)
        else:
            fit, chosen = refine.refine(start, data), axis_model
        # The median corner error, so that a few bad corners (which the loss handles) don't condemn a station.
        st_rms = _station_median(fit.errors, data.station, len(keep))
        bad = st_rms > max(OUTLIER_FACTOR * float(np.median(st_rms)), OUTLIER_MIN_PX)
        if not bad.any() or len(keep) - bad.sum() < MIN_STATIONS:
            break
        rejected.update({int(idx[keep[b]]): float(st_rms[b]) for b in np.flatnonzero(bad)})
        keep = keep[~bad]
        start = fit.model
    return _Joint(fit, chosen, data, all_data, idx, idx[keep], rejected, dec_rms)


def _model_check(joint: _Joint, poses, intr: _Intrinsics, corner_noise_px) -> dict:
    """Step 6: does the joint RMS match what the corner noise explains?

    The head model only adds constraints to the per-station pose fits, so with the right model its
    RMS matches what those fits leave (the corner noise).
    """
    fit = joint.fit
    M, S = len(joint.data.pixels), len(joint.idx)
    n = len(fit.names)
    if corner_noise_px is None:
        ss = sum(poses[i].rms_px ** 2 * poses[i].n for i in joint.idx)  # sum of du^2 + dv^2
        sigma = float(np.sqrt(ss / max(2 * M - 6 * S - (9 if not intr.given else 0), 1)))
        noise_source = "per-station pose fits"
    else:
        sigma = float(corner_noise_px)
        noise_source = "the detector's corner noise"
    expected = float(np.sqrt(2.0) * sigma * np.sqrt(max(2 * M - n, 1) / (2 * M)))
    ratio = fit.rms_px / expected if expected > 0 else float("inf")
    ok = bool(fit.rms_px <= MODEL_CHECK_RATIO * expected + 0.02)
    if ok:
        message = (f"reprojection RMS {fit.rms_px:.3f} px matches the {expected:.3f} px that the corner noise "
                   f"explains ({noise_source}): the head model explains the detections")
    else:
        message = (f"reprojection RMS {fit.rms_px:.3f} px is {ratio:.1f}x the {expected:.3f} px that the corner "
                   f"noise explains ({noise_source}): the head does not follow the model (play or backlash in "
                   "the axes, a board or camera that moved during the run, or wrong board dimensions); "
                   "check the stations with the largest residuals")
    return {"ok": ok, "rms_px": fit.rms_px, "expected_px": expected, "ratio": _finite(ratio, 0.0),
            "corner_noise_px": sigma, "message": message}


# -- the record ----------------------------------------------------------------------------

def _stations_detail(stations, counts, joint: _Joint) -> list[dict]:
    """One entry per input station: its corners, its RMS under the final model, used / rejected."""
    all_data = joint.all_data
    per_station = np.full(len(stations), np.nan)
    per_station[joint.idx_all] = _station_rms(refine.predict(joint.model, all_data) - all_data.pixels,
                                              all_data.station, len(joint.idx_all))
    used_set = set(int(i) for i in joint.idx)
    return [{"index": int(i), "pan_steps": int(s.pan_steps), "tilt_steps": int(s.tilt_steps),
             "corners": int(counts[i]), "rms_px": _finite(per_station[i]),
             "used": i in used_set, "rejected": i in joint.rejected} for i, s in enumerate(stations)]


def _step_fit_record(fits, groups, idx_all) -> dict:
    return {name: {"steps": [float(v) for v in f.steps], "angles": [float(v) for v in f.angles],
                   "residuals": [float(v) for v in f.residuals], "scale": f.scale, "scale_std": f.scale_std,
                   "axis_world": [float(v) for v in f.axis_world],
                   "stations": [int(idx_all[g]) for g in groups[name]]}
            for name, f in fits.items()}


def _uncertainty(fit) -> dict:
    """The joint fit's 1-sigma per parameter, and the correlations that limit T8."""
    std = fit.std
    unc = {"pan_scale": std["pan_scale"], "tilt_scale": std["tilt_scale"],
           "T_tilt_cam_rotvec": [std[f"T8_r{i}"] for i in range(3)],
           "T_tilt_cam_t": [std[f"T8_t{i}"] for i in range(3)],
           "T_base_world_rotvec": [std[f"T6_r{i}"] for i in range(3)],
           "T_base_world_t": [std[f"T6_t{i}"] for i in range(3)]}
    for k in ("fx", "fy", "cx", "cy"):
        unc[k] = std.get(k, 0.0)
    for k in ("d", "s"):
        if k in std:
            unc["tilt_axis_offset" if k == "d" else "tilt_axis_skew"] = std[k]
    corr = np.array([[fit.correlation(f"T8_t{i}", sc) for sc in ("pan_scale", "tilt_scale")] for i in range(3)])
    unc["correlation_t8_scale"] = float(np.max(np.abs(corr)))
    unc["correlation_t8_scale_matrix"] = [[float(v) for v in row] for row in corr]   # rows t8 x,y,z; cols pan, tilt
    # T8's rotation about the camera's own axes (x, y, z = optical axis), and how much of x, y the
    # principal point could take instead: a cx shift of f * a looks like a turn by a about y.
    bcov, bnames = fit.body_rotation_cov("T8")
    bstd = np.sqrt(np.maximum(np.diag(bcov), 0.0))
    unc["T_tilt_cam_rotation_cam"] = [float(bstd[bnames.index(f"T8_b{k}")]) for k in range(3)]
    if "cx" in bnames:
        ib = [bnames.index(f"T8_b{k}") for k in range(3)]
        cpp = [[float(bcov[bnames.index(c), j] / (bstd[bnames.index(c)] * bstd[j])) for j in ib] for c in ("cx", "cy")]
        unc["correlation_pp_t8_rotation_matrix"] = cpp   # rows cx, cy; cols rotation about cam x, y, z
        unc["correlation_pp_t8_rotation"] = float(np.max(np.abs(cpp)))
        # The same 1-sigma had the intrinsics (all of K, dist), or only p1, p2, been known from a separate
        # calibration: how much of it is the principal point / tangential distortion's near-degeneracy
        # with the turn (with intrinsics from these views that, not the station plan, is the limit).
        unc["T_tilt_cam_rotation_cam_given"] = {
            k: v for k, v in (("intrinsics", fit.body_rotation_std_given(refine.INTRINSICS + refine.DISTORTION)),
                              ("tangential", fit.body_rotation_std_given(("p1", "p2")))) if v is not None}
    return unc


def _residuals(joint: _Joint, max_points: int) -> dict:
    """Up to ``max_points`` corners' pixels and errors, rounded (0.01 px positions, 1e-4 px errors) so the
    record stays small for the database and API."""
    data, fit = joint.data, joint.fit
    M = len(data.pixels)
    keep = np.arange(M)
    if M > max_points:
        keep = np.linspace(0, M - 1, max_points).astype(int)
    return {"pixels": [[round(float(u), 2), round(float(v), 2)] for u, v in data.pixels[keep]],
            "errors": [[round(float(u), 4), round(float(v), 4)] for u, v in fit.errors[keep]],
            "station": [int(joint.idx[s]) for s in data.station[keep]]}


def _warnings(stations, model: HeadModel, nominal, joint: _Joint, poses, cov) -> list[str]:
    """What the operator should know of the fit: scales far from the unit's, stations left out, ambiguous
    poses, corners beyond the detections, down-weighted corners."""
    warnings = []
    nominal_scales = scales_from_nominal(nominal)
    if nominal_scales is not None:
        for name, got, nom in (("pan", model.pan_scale, nominal_scales[0]), ("tilt", model.tilt_scale, nominal_scales[1])):
            if nom and abs(got / nom - 1) > 0.05:
                warnings.append(f"{name} scale {got:.6e} rad/step differs from the unit's nominal {nom:.6e} "
                                f"by {100 * (got / nom - 1):+.1f}%")
    for i, r in joint.rejected.items():
        warnings.append(f"station {i} (pan {stations[i].pan_steps}, tilt {stations[i].tilt_steps} steps) was left "
                        f"out: its corners are {r:.1f} px (median) off the fit of the others (the head was not where it "
                        "reported, or the detection is wrong)")
    ambiguous = [int(i) for i in joint.idx if poses[i].ambiguous]
    if ambiguous:
        warnings.append(f"stations {ambiguous} had two nearly equal planar pose solutions (board seen face-on or "
                        "far away); the better-fitting one was used")
    # Where the detections were: the distortion is fitted there and only extrapolated beyond.
    if not cov["ok"]:
        warnings.append(cov["message"])
    if joint.fit.outliers:
        warnings.append(f"{joint.fit.outliers} corners were more than 3 px off after the fit and were down-weighted")
    return warnings
