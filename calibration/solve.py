"""The whole calibration: detections at stations in, the result dict (spec section 4) out.

Pipeline (MODEL.md): intrinsics (unless given) -> camera pose T1 per station ->
step-to-angle per axis from the pan-only and tilt-only stations (paper 3.2) ->
T8 by the paper's Tsai-Lenz (3.3) -> T6 averaged over stations -> joint
refinement of everything (the paper's discussion), with the extended axis model
when the data can tell it from the paper's.

Also here, because tests, the benchmark and the automated run share them: a
default station plan (:func:`plan_steps`) and synthetic detections through a
known model (:func:`simulate_stations`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import coverage as coverage_mod
from . import handeye, pose, refine, step_angle
from .board import BoardSpec
from .errors import CalibrationError
from .model import HeadModel, T_base_tilt
from .result import result_from_model

try:  # H4's detector record; the fields are the contract, so a stand-in is equivalent
    from .board import Detection  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - until calibration.board.Detection lands
    @dataclass
    class Detection:  # type: ignore[no-redef]
        ids: np.ndarray            # (N,) corner ids, id = row * (cols - 1) + col
        object_points: np.ndarray  # (N, 3) world (board) frame, metres
        pixels: np.ndarray         # (N, 2)


@dataclass
class Station:
    """One stop of the head: the unit's step counts and what the camera saw there."""

    pan_steps: int
    tilt_steps: int
    detection: Any   # ids (N,), object_points (N, 3), pixels (N, 2)


# -- the default plan ---------------------------------------------------------------------

def _halton(i: int, base: int) -> float:
    f, r = 1.0, 0.0
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def plan_steps(pan_range, tilt_range, stations: int, pan_scale: float, tilt_scale: float):
    """A station plan: pan only, then tilt only, then both (MODEL.md, paper 3.2-3.3).

    Parameters
    ----------
    pan_range, tilt_range : (min, max) joint angles, radians
    stations : total number of stations (>= 9)
    pan_scale, tilt_scale : radians per step (nominal is fine)

    Returns
    -------
    list of (pan_steps, tilt_steps) int pairs; the first is the reference (0, 0) when
    0 lies in both ranges (else the ranges' midpoints), the pan-only stations share
    its tilt and the tilt-only ones its pan; the mixed stations fill the rectangle
    with a Halton sequence so they cover it evenly and deterministically.
    """
    stations = int(stations)
    if stations < 9:
        raise CalibrationError(f"a plan needs at least 9 stations (3 pan-only, 3 tilt-only, 3 mixed), not {stations}")
    (p0, p1), (t0, t1) = sorted(map(float, pan_range)), sorted(map(float, tilt_range))
    ref_p = 0.0 if p0 <= 0.0 <= p1 else 0.5 * (p0 + p1)
    ref_t = 0.0 if t0 <= 0.0 <= t1 else 0.5 * (t0 + t1)
    n_axis = max(3, stations // 4)
    n_mix = stations - 1 - 2 * n_axis
    if n_mix < 2:
        n_axis, n_mix = 3, stations - 7
    out = [(ref_p, ref_t)]
    out += [(a, ref_t) for a in np.linspace(p0, p1, n_axis + 1) if a != ref_p][:n_axis]
    out += [(ref_p, b) for b in np.linspace(t0, t1, n_axis + 1) if b != ref_t][:n_axis]
    out += [(p0 + (p1 - p0) * _halton(k, 2), t0 + (t1 - t0) * _halton(k, 3)) for k in range(2, n_mix + 2)]
    steps = [(int(round(a / pan_scale)), int(round(b / tilt_scale))) for a, b in out]
    return steps


# -- synthetic detections (tests, benchmark) ----------------------------------------------

def simulate_stations(model, board: BoardSpec, steps, *, noise_px: float = 0.2, rng=None,
                      margin_px: float = 3.0, min_corners: int = 0):
    """Stations whose detections are the board's corners projected through ``model``.

    Parameters
    ----------
    model : HeadModel, the truth
    board : BoardSpec
    steps : sequence of (pan_steps, tilt_steps)
    noise_px : std of the Gaussian noise added to each pixel coordinate
    rng : numpy Generator (seeded by the caller for reproducible tests)
    margin_px : corners closer than this to the image border are not "detected" (partial views)
    min_corners : stations seeing fewer corners are left out entirely

    Returns
    -------
    list of :class:`Station`
    """
    rng = np.random.default_rng() if rng is None else rng
    corners = board.corners_world()
    ids = np.arange(len(corners))
    w, h = model.image_size
    out = []
    for ps, ts in steps:
        P = model.points_cam(corners, *model.angles_from_steps(ps, ts))
        px = model.project_steps(corners, ps, ts)
        ok = ((P[:, 2] > 0.05) & np.all(np.isfinite(px), axis=1)
              & (px[:, 0] >= margin_px) & (px[:, 0] <= w - 1 - margin_px)
              & (px[:, 1] >= margin_px) & (px[:, 1] <= h - 1 - margin_px))
        if ok.sum() < min_corners:
            continue
        noisy = px[ok] + rng.normal(scale=noise_px, size=(ok.sum(), 2))
        out.append(Station(int(ps), int(ts), Detection(ids=ids[ok], object_points=corners[ok].copy(), pixels=noisy)))
    return out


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


def _scales_from_nominal(nominal):
    if nominal is None:
        return None
    if isinstance(nominal, dict):
        return float(nominal.get("pan_scale", nominal.get("pan"))), float(nominal.get("tilt_scale", nominal.get("tilt")))
    if hasattr(nominal, "pan_scale"):
        return float(nominal.pan_scale), float(nominal.tilt_scale)
    p, t = nominal
    return float(p), float(t)


def _reference(pan, tilt):
    """Index of the station that shares its tilt with the most stations plus its pan with the most."""
    score = [np.sum(tilt == tilt[i]) + np.sum(pan == pan[i]) for i in range(len(pan))]
    return int(np.argmax(score))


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
    counts = np.array([len(np.asarray(s.detection.pixels).reshape(-1, 2)) if s.detection is not None else 0
                       for s in stations])
    usable = counts >= min_corners
    report(0.02, f"{int(usable.sum())} of {len(stations)} stations see at least {min_corners} corners")
    if usable.sum() < MIN_STATIONS:
        raise CalibrationError(
            f"only {int(usable.sum())} of {len(stations)} stations see at least {min_corners} board corners; "
            f"calibration needs {MIN_STATIONS} or more: point the head at the board, move the board closer, "
            "or add stations")

    # 1. intrinsics
    given_K = K is not None
    if given_K:
        K = np.asarray(K, float).reshape(3, 3)
        dist = pose.dist5(np.zeros(5) if dist is None else dist)
        intr_rms = None
        # Refining given intrinsics: keep exactly-zero terms at zero when not told otherwise.
        fix_k3 = bool(dist[4] == 0.0) if fix_k3 is None else fix_k3
        fix_tangential = bool(np.all(dist[2:4] == 0.0)) if fix_tangential is None else fix_tangential
        intr_info = {}
    else:
        report(0.05, "intrinsics")
        K, dist, intr_rms, intr_info = pose.calibrate_intrinsics(
            [stations[i].detection for i in np.flatnonzero(usable)], image_size, fix_k3=fix_k3,
            fix_tangential=fix_tangential, return_info=True)
        joint_tangential_fixed = (bool(fix_tangential) if fix_tangential is not None
                                  else intr_info["fix_tangential"] and not JOINT_FITS_TANGENTIAL)
        fix_k3, fix_tangential = intr_info["fix_k3"], intr_info["fix_tangential"]
    if refine_intrinsics is None:
        refine_intrinsics = not given_K
    if given_K or not refine_intrinsics:
        joint_tangential_fixed = fix_tangential

    # 2. a pose per station
    report(0.15, "camera pose per station")
    poses: dict[int, pose.Pose] = {}
    for i in np.flatnonzero(usable):
        try:
            poses[i] = pose.estimate_pose(stations[i].detection, K, dist)
        except CalibrationError:
            usable[i] = False
    idx = np.array(sorted(poses))
    if len(idx) < MIN_STATIONS:
        raise CalibrationError(f"only {len(idx)} stations give a camera pose; calibration needs {MIN_STATIONS}")
    used = [stations[i] for i in idx]
    T1 = np.array([poses[i].T_cam_world for i in idx])
    ps = np.array([s.pan_steps for s in used], float)
    ts = np.array([s.tilt_steps for s in used], float)

    # 3. step to angle per axis (paper 3.2), from the pan-only and tilt-only stations
    report(0.25, "step-to-angle per axis")
    ref = _reference(ps, ts)
    pan_group = np.flatnonzero(ts == ts[ref])
    tilt_group = np.flatnonzero(ps == ps[ref])
    fits = {}
    for name, group, steps in (("pan", pan_group, ps), ("tilt", tilt_group, ts)):
        r = int(np.flatnonzero(group == ref)[0])
        fits[name] = step_angle.fit_axis(steps[group], T1[group], ref=r, name=name)
    pan_fit, tilt_fit = fits["pan"], fits["tilt"]
    pan = pan_fit.scale * ps
    tilt = tilt_fit.scale * ts

    # 4. camera to tilt (paper 3.3) and world to base
    report(0.35, "camera-to-tilt (Tsai-Lenz)")
    handeye.check_motion(pan, tilt)
    T9 = T_base_tilt(pan, tilt)
    he = handeye.hand_eye(T1, T9)
    T6, _, t6_spread = handeye.T_base_world_from_stations(T9, he.T_tilt_cam, T1)
    decoupled = HeadModel(K=K, dist=dist, image_size=image_size, pan_scale=pan_fit.scale,
                          tilt_scale=tilt_fit.scale, T_tilt_cam=he.T_tilt_cam, T_base_world=T6)

    # 5. joint refinement
    report(0.45, "joint refinement")
    names = refine.layout(intrinsics=refine_intrinsics, fix_k3=fix_k3, fix_tangential=joint_tangential_fixed,
                          extended=axis_model == "extended")
    all_data = refine.RefineData.from_stations(used, names, decoupled)
    dec_err = refine.predict(decoupled, all_data) - all_data.pixels
    dec_rms = float(np.sqrt(np.mean(np.sum(dec_err ** 2, axis=1))))
    # A station whose corners all miss (the head was not where it said, a wrong detection) is
    # left out and the fit repeated: the robust loss alone only limits the damage.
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
    model = fit.model
    idx_all, idx = idx, idx[keep]
    report(0.9, "model check")

    # 6. model check: the head model only adds constraints to the per-station pose fits, so with
    # the right model its RMS matches what those fits leave (the corner noise).
    M, S = len(data.pixels), len(idx)
    n = len(fit.names)
    if corner_noise_px is None:
        ss = sum(poses[i].rms_px ** 2 * poses[i].n for i in idx)  # sum of du^2 + dv^2
        sigma = float(np.sqrt(ss / max(2 * M - 6 * S - (9 if not given_K else 0), 1)))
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

    # 7. the record
    per_station = np.full(len(stations), np.nan)
    per_station[idx_all] = _station_rms(refine.predict(model, all_data) - all_data.pixels, all_data.station,
                                        len(idx_all))
    used_set = set(int(i) for i in idx)
    details = [{"index": int(i), "pan_steps": int(s.pan_steps), "tilt_steps": int(s.tilt_steps),
                "corners": int(counts[i]), "rms_px": _finite(per_station[i]),
                "used": i in used_set, "rejected": i in rejected} for i, s in enumerate(stations)]
    step_fit = {name: {"steps": [float(v) for v in f.steps], "angles": [float(v) for v in f.angles],
                       "residuals": [float(v) for v in f.residuals], "scale": f.scale, "scale_std": f.scale_std,
                       "axis_world": [float(v) for v in f.axis_world],
                       "stations": [int(idx_all[g]) for g in grp]}
                for name, f, grp in (("pan", pan_fit, pan_group), ("tilt", tilt_fit, tilt_group))}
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
    keep = np.arange(M)
    if M > max_residual_points:
        keep = np.linspace(0, M - 1, max_residual_points).astype(int)
    # Rounded (0.01 px positions, 1e-4 px errors) so the record stays small for the database and API.
    residuals = {"pixels": [[round(float(u), 2), round(float(v), 2)] for u, v in data.pixels[keep]],
                 "errors": [[round(float(u), 4), round(float(v), 4)] for u, v in fit.errors[keep]],
                 "station": [int(idx[s]) for s in data.station[keep]]}
    warnings = []
    nominal_scales = _scales_from_nominal(nominal)
    if nominal_scales is not None:
        for name, got, nom in (("pan", model.pan_scale, nominal_scales[0]), ("tilt", model.tilt_scale, nominal_scales[1])):
            if nom and abs(got / nom - 1) > 0.05:
                warnings.append(f"{name} scale {got:.6e} rad/step differs from the unit's nominal {nom:.6e} "
                                f"by {100 * (got / nom - 1):+.1f}%")
    for i, r in rejected.items():
        warnings.append(f"station {i} (pan {stations[i].pan_steps}, tilt {stations[i].tilt_steps} steps) was left "
                        f"out: its corners are {r:.1f} px (median) off the fit of the others (the head was not where it "
                        "reported, or the detection is wrong)")
    ambiguous = [int(i) for i in idx if poses[i].ambiguous]
    if ambiguous:
        warnings.append(f"stations {ambiguous} had two nearly equal planar pose solutions (board seen face-on or "
                        "far away); the better-fitting one was used")
    # Where the detections were: the distortion is fitted there and only extrapolated beyond.
    cov = coverage_mod.coverage(model, data.pixels)
    if not cov["ok"]:
        warnings.append(cov["message"])
    if fit.outliers:
        warnings.append(f"{fit.outliers} corners were more than 3 px off after the fit and were down-weighted")
    dec = result_from_model(decoupled, rms_px=dec_rms, stations=S, method="decoupled")
    dec = {k: dec[k] for k in ("K", "dist", "pan", "tilt", "T_tilt_cam", "T_base_world", "rms_px")}
    ext = fit.extra.get("extended", {"d": model.tilt_axis_offset, "s": model.tilt_axis_skew,
                                     "std_d": std.get("d", 0.0), "std_s": std.get("s", 0.0)})
    report(1.0, "done")
    return result_from_model(
        model, head=head, rms_px=fit.rms_px, stations=S, method="joint",
        axis_model=chosen,
        stations_detail=details, step_fit=step_fit, decoupled=dec, uncertainty=unc,
        # the fit's whole parameter covariance (refine's names): what uses the calibration (triangulation)
        # propagates it, correlations included (the principal point and T8's turn correlate ~0.97)
        covariance={"parameters": list(fit.names), "matrix": [[float(v) for v in row] for row in fit.cov]},
        extended_fit={k: float(v) for k, v in ext.items()},
        model_check={"ok": ok, "rms_px": fit.rms_px, "expected_px": expected, "ratio": _finite(ratio, 0.0),
                     "corner_noise_px": sigma, "message": message,
                     "coverage_ok": cov["ok"], "coverage_message": cov["message"]},
        coverage=cov,
        residuals=residuals,
        handeye={"pairs": int(len(he.pairs)), "rotation_rms_deg": float(np.degrees(he.rotation_rms_rad)),
                 "translation_rms_m": he.translation_rms_m, "axis_spread": he.axis_spread,
                 "T_base_world_spread_deg": float(np.degrees(t6_spread[:, 0].max())),
                 "T_base_world_spread_m": float(t6_spread[:, 1].max())},
        intrinsics={"source": "given" if given_K else "views", "refined": bool(refine_intrinsics),
                    "rms_px": intr_rms, "fix_k3": bool(fix_k3), "fix_tangential": bool(joint_tangential_fixed),
                    "fix_tangential_views": bool(fix_tangential)},
        board=None if board is None else {"type": board.type, "squares": list(board.squares),
                                          "square_length": board.square_length},
        warnings=warnings, refine={"nfev": fit.nfev, "parameters": list(fit.names), "loss": "soft_l1",
                                   "f_scale_px": 1.0, "outliers": fit.outliers})
