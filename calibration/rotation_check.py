"""Board-free check of the step maps: the rotation between two views of any textured scene.

When the camera only rotates (or the scene is far compared with how far the camera's centre moves,
a few centimetres on a pan-tilt head), two views of a scene are related by the homography
``H = K R K^-1`` on undistorted pixels, i.e. ``ray_b ~ R_b_a @ ray_a``. Features matched between the
views (SIFT or ORB, RANSAC on the homography) give that rotation with no target at all; the head
model turns the commanded steps into the rotation they should give,

    R_b_a = R_cam_base(pan_b, tilt_b) @ R_base_cam(pan_a, tilt_a)      (MODEL.md: T_base_cam = T9 @ T8),

and the pan and tilt angles that best explain the matched rays (view a's angles held at their
commanded values) say how far each axis truly moved. Over pairs of views, per axis,

    measured motion / scale = (1 + scale_rel) * commanded steps - lost steps,

a least-squares fit of the step scale's relative error and the steps lost between the a-views and
the b-views. Pairs taken now give the scale; a pair of a reference view (taken when the
calibration was known good) and a view now at the same steps gives the steps lost since. With one
commanded motion only (every pair moving the axis by the same steps) the two can't be told apart:
the scale is reported with no steps lost assumed, and the lost steps as unknown (None).

Pure functions on arrays and images. Things near the camera (a board at 2 m) move by parallax and
are left out by RANSAC when the far scene dominates; the far scene's own finite distance D biases
the measured rotation by about (lever arm) / D, ~4e-4 for a 4 cm arm at 100 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares

from .errors import CalibrationError, ConfigError
from .model import HeadModel, ray_cam_from_pixel
from .verify import implied_pointing_px

#: fewest RANSAC inliers that make a pair's rotation trustworthy
MIN_INLIERS = 30
#: a drift this many of its standard deviations from zero is not noise
Z_LIMIT = 5.0
DRIFT_KEYS = ("pan_scale_rel", "tilt_scale_rel", "pan_lost_steps", "tilt_lost_steps")


@dataclass
class View:
    """One image and the unit's step counts when it was taken."""

    image: np.ndarray
    pan_steps: int
    tilt_steps: int


@dataclass
class RelativeRotation:
    """The rotation between two views from matched features.

    ``R_b_a`` (3, 3) maps camera a's frame to camera b's (``ray_b = R_b_a @ ray_a``); ``rays_a``,
    ``rays_b`` (N, 3) are the inliers' unit rays; ``rms_px`` their residual after the fit, in
    pixels at the focal length.
    """

    R_b_a: np.ndarray
    rays_a: np.ndarray
    rays_b: np.ndarray
    matches: int
    inliers: int
    rms_px: float


def _grey(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


#: feature methods and their descriptors' norm; OpenCV 5 keeps AKAZE in contrib, so the float-descriptor choice is SIFT
NORMS = {"sift": cv2.NORM_L2, "orb": cv2.NORM_HAMMING}


def _detector(method: str, max_features: int):
    if method == "sift":
        return cv2.SIFT_create(nfeatures=max_features)
    if method == "orb":
        return cv2.ORB_create(nfeatures=max_features, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    raise ConfigError(f"feature method must be one of {', '.join(NORMS)}, not {method!r}", "method")


def features(image: np.ndarray, *, method: str = "sift", max_features: int = 5000):
    """Keypoints (N, 2) pixels and their descriptors (N, D) in ``image`` (grey or BGR uint8)."""
    kp, desc = _detector(method, max_features).detectAndCompute(_grey(image), None)
    if desc is None or not kp:
        return np.zeros((0, 2)), None
    return np.array([k.pt for k in kp], float), desc


def match(features_a, features_b, *, method: str = "sift", ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Matched keypoints (N, 2) of two :func:`features` results: Lowe's ratio test, and mutual best matches."""
    (pa, da), (pb, db) = features_a, features_b
    if da is None or db is None or len(pa) < 2 or len(pb) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if method not in NORMS:
        raise ConfigError(f"feature method must be one of {', '.join(NORMS)}, not {method!r}", "method")
    bf = cv2.BFMatcher(NORMS[method])
    ab = bf.knnMatch(da, db, k=2)
    ba = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(db, da, k=1) if m}
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in ab
             if len(m) == 2 and m[0].distance < ratio * m[1].distance and ba.get(m[0].trainIdx) == m[0].queryIdx]
    if not pairs:
        return np.zeros((0, 2)), np.zeros((0, 2))
    ia, ib = np.array(pairs).T
    return pa[ia], pb[ib]


def kabsch(rays_a: np.ndarray, rays_b: np.ndarray) -> np.ndarray:
    """The rotation R (3, 3) minimising sum |rays_b - R @ rays_a|^2 (rays (N, 3))."""
    M = np.asarray(rays_a, float).T @ np.asarray(rays_b, float)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


def relative_rotation(image_a, image_b, K, dist, *, method: str = "sift", ransac_px: float = 1.0,
                      max_features: int = 5000) -> RelativeRotation:
    """The camera's rotation from view a to view b, from the homography of matched features.

    ``image_a``, ``image_b``: images, or their :func:`features` (to detect each image's once when it
    is in several pairs).

    The keypoints are undistorted with (K, dist) first, so the homography is exactly K R K^-1 for a
    pure rotation; RANSAC (``ransac_px`` on undistorted pixels) picks the inliers, and the rotation is
    the least-squares one of their rays (Kabsch), refit once on the rays within 2 ``ransac_px`` of it.

    Raises
    ------
    CalibrationError
        fewer than ``MIN_INLIERS`` features agree (the views don't overlap, or show no texture).
    """
    fa = image_a if isinstance(image_a, tuple) else features(image_a, method=method, max_features=max_features)
    fb = image_b if isinstance(image_b, tuple) else features(image_b, method=method, max_features=max_features)
    return rotation_from_matches(*match(fa, fb, method=method), K, dist, ransac_px=ransac_px)


def rotation_from_matches(pa: np.ndarray, pb: np.ndarray, K, dist, *, ransac_px: float = 1.0) -> RelativeRotation:
    """As :func:`relative_rotation` from matched pixels (N, 2) in each view (outliers allowed)."""
    K = np.asarray(K, float).reshape(3, 3)
    f = float(0.5 * (K[0, 0] + K[1, 1]))
    n = len(pa)
    if n < MIN_INLIERS:
        raise CalibrationError(f"only {n} features match between the two views (at least {MIN_INLIERS} needed): "
                               "they don't overlap enough, or the scene has no texture")
    ra = ray_cam_from_pixel(pa, K, dist)
    rb = ray_cam_from_pixel(pb, K, dist)
    ua = ra[:, :2] / ra[:, 2:] * f
    ub = rb[:, :2] / rb[:, 2:] * f
    H, mask = cv2.findHomography(ua, ub, cv2.RANSAC, ransacReprojThreshold=float(ransac_px), maxIters=4000,
                                 confidence=0.9999)
    if H is None or mask is None or int(mask.sum()) < MIN_INLIERS:
        raise CalibrationError(f"no rotation explains the {n} matched features (fewer than {MIN_INLIERS} agree)")
    inl = mask.ravel().astype(bool)
    R = kabsch(ra[inl], rb[inl])
    for _ in range(2):
        resid = np.linalg.norm(rb - ra @ R.T, axis=1) * f
        inl = resid < 2.0 * ransac_px
        if inl.sum() < MIN_INLIERS:
            raise CalibrationError(f"only {int(inl.sum())} features fit one rotation (at least {MIN_INLIERS} needed)")
        R = kabsch(ra[inl], rb[inl])
    resid = np.linalg.norm(rb[inl] - ra[inl] @ R.T, axis=1) * f
    return RelativeRotation(R, ra[inl], rb[inl], n, int(inl.sum()), float(np.sqrt(np.mean(resid ** 2))))


def commanded_rotation(model: HeadModel, steps_a, steps_b) -> np.ndarray:
    """R_b_a (3, 3): camera a's frame to camera b's, as the model says the steps turn the camera."""
    Ra = model.T_base_cam(*model.angles_from_steps(*steps_a))[:3, :3]
    Rb = model.T_base_cam(*model.angles_from_steps(*steps_b))[:3, :3]
    return Rb.T @ Ra


def measured_angles(model: HeadModel, steps_a, rotation: RelativeRotation, steps_b):
    """The joint angles at view b (radians) that best explain the matched rays, view a at its commanded angles.

    Returns
    -------
    angles : (2,) pan_b, tilt_b in radians
    cov : (2, 2) their covariance (from the Jacobian, sigma from the residuals)
    residual_px : RMS of what the axes can't explain (a turn about the optical axis, say), pixels
    """
    f = float(0.5 * (model.K[0, 0] + model.K[1, 1]))
    Ra = model.T_base_cam(*model.angles_from_steps(*steps_a))[:3, :3]
    base_a = rotation.rays_a @ Ra.T        # the rays in the base frame

    def fun(x):
        Rb = model.T_base_cam(x[0], x[1])[:3, :3]
        return ((base_a @ Rb) - rotation.rays_b).ravel() * f

    x0 = np.array(model.angles_from_steps(*steps_b), float)
    sol = least_squares(fun, x0, method="lm", xtol=1e-14, ftol=1e-14)
    r = sol.fun
    dof = max(r.size - 2 - rotation.inliers, 1)   # 3 numbers per unit ray carry 2 constraints
    sigma2 = float(r @ r) / dof
    JtJ = sol.jac.T @ sol.jac
    cov = sigma2 * np.linalg.pinv(JtJ)
    return sol.x, cov, float(np.sqrt(np.mean(r.reshape(-1, 3) ** 2) * 3))


def _fit_axis(dsteps: np.ndarray, y: np.ndarray, sig: np.ndarray):
    """Fit y = rel * dsteps - lost (weights 1/sig^2); returns (rel, lost, std_rel, std_lost), None where unknown."""
    w = 1.0 / np.maximum(sig, 1e-12) ** 2
    moved = np.abs(dsteps) > 0.5
    if not moved.any():
        lost = -float(np.sum(w * y) / np.sum(w))
        return None, lost, None, float(1.0 / np.sqrt(np.sum(w))) * _inflation(y + lost, w, 1)
    A = np.stack([dsteps, -np.ones_like(dsteps)], axis=1)
    if len(np.unique(np.round(dsteps))) >= 2:
        Aw = A * np.sqrt(w)[:, None]
        x, *_ = np.linalg.lstsq(Aw, y * np.sqrt(w), rcond=None)
        cov = np.linalg.inv(Aw.T @ Aw)
        k = _inflation(y - A @ x, w, 2)
        return float(x[0]), float(x[1]), float(np.sqrt(cov[0, 0])) * k, float(np.sqrt(cov[1, 1])) * k
    # one motion only: a scale with no steps lost assumed
    sw = np.sum(w * dsteps * dsteps)
    rel = float(np.sum(w * dsteps * y) / sw)
    return rel, None, float(1.0 / np.sqrt(sw)) * _inflation(y - rel * dsteps, w, 1), None


def _inflation(r, w, n_params) -> float:
    """sqrt of the reduced chi-square when it is above 1 (the pairs scatter more than their sigmas say)."""
    dof = len(r) - n_params
    if dof <= 0:
        return 1.0
    return float(max(1.0, math.sqrt(float(np.sum(w * r * r)) / dof)))


def rotation_check(model: HeadModel, pairs: Sequence[tuple[View, View]], *, method: str = "sift",
                   ransac_px: float = 1.0, drift_px: float = 1.0, range_steps: dict | None = None,
                   z_limit: float = Z_LIMIT, uncertainty: dict | None = None) -> dict:
    """Per-axis step scale error and lost steps from pairs of views of any textured scene (no board).

    Parameters
    ----------
    model : the active calibration's model (its K, dist, step maps, T8)
    pairs : (view a, view b) pairs whose images overlap; the a-views should all be from one epoch (a
        reference set, or the first view of this check), the b-views from another
    drift_px, range_steps : as in :func:`calibration.verify.verify`: drifted when a drift is
        significant (beyond ``z_limit`` sigmas) and would point more than ``drift_px`` off somewhere
        in ``range_steps`` (default: the pairs' own span)
    uncertainty : the calibration result's ``uncertainty`` (its scale and focal length sigmas)

    Returns
    -------
    :func:`drift_from_rotations`'s dict.

    Raises
    ------
    CalibrationError
        a pair whose views don't match (no overlap, no texture).
    """
    if not pairs:
        raise CalibrationError("a rotation check needs at least one pair of views")
    found: dict[int, tuple] = {}   # a view in several pairs is searched for features once

    def feats(view):
        if id(view) not in found:
            found[id(view)] = features(view.image, method=method)
        return found[id(view)]

    rotations = [relative_rotation(feats(a), feats(b), model.K, model.dist, method=method, ransac_px=ransac_px)
                 for a, b in pairs]
    steps = [((a.pan_steps, a.tilt_steps), (b.pan_steps, b.tilt_steps)) for a, b in pairs]
    return drift_from_rotations(model, steps, rotations, drift_px=drift_px, range_steps=range_steps, z_limit=z_limit,
                                uncertainty=uncertainty)


def drift_from_rotations(model: HeadModel, steps: Sequence, rotations: Sequence[RelativeRotation], *,
                         drift_px: float = 1.0, range_steps: dict | None = None, z_limit: float = Z_LIMIT,
                         uncertainty: dict | None = None) -> dict:
    """The check's verdict from measured rotations: ``steps`` [((pan_a, tilt_a), (pan_b, tilt_b)), ...] and
    a :class:`RelativeRotation` per pair.

    Returns
    -------
    dict: ``kind`` "rotation_check", ``pairs`` (per pair: steps, inliers, commanded and measured motion
    in degrees, the angle between the measured and commanded rotations, what the axes leave
    unexplained), ``drift`` and ``drift_std`` (``pan_scale_rel``, ``tilt_scale_rel``,
    ``pan_lost_steps``, ``tilt_lost_steps``; None where the pairs can't tell), ``significant``,
    ``implied_px``, ``verdict`` ("ok" / "drifted"), ``reasons``, ``message``. ``uncertainty`` is the
    calibration result's: its scale and focal length sigmas widen the scales' significance test.
    """
    if not rotations or len(steps) != len(rotations):
        raise CalibrationError("a rotation check needs at least one pair of views, each with its rotation")
    rows, d_steps, y, sig = [], [], [], []
    scales = (model.pan_scale, model.tilt_scale)
    for (sa, sb), rot in zip(steps, rotations):
        angles_b, cov, unexplained = measured_angles(model, sa, rot, sb)
        cmd_a = np.array(model.angles_from_steps(*sa))
        cmd_b = np.array(model.angles_from_steps(*sb))
        R_cmd = commanded_rotation(model, sa, sb)
        err = float(np.degrees(np.arccos(np.clip((np.trace(rot.R_b_a @ R_cmd.T) - 1) / 2, -1, 1))))
        ds = np.array(sb, float) - np.array(sa, float)
        d_steps.append(ds)
        # per axis: measured motion in (model) steps minus the commanded steps
        y.append((angles_b - cmd_a) / scales - ds)
        sig.append(np.sqrt(np.maximum(np.diag(cov), 0.0)) / scales)
        rows.append({"steps_a": [int(sa[0]), int(sa[1])], "steps_b": [int(sb[0]), int(sb[1])],
                     "matches": rot.matches, "inliers": rot.inliers, "rotation_rms_px": rot.rms_px,
                     "commanded_deg": [float(v) for v in np.degrees(cmd_b - cmd_a)],
                     "measured_deg": [float(v) for v in np.degrees(angles_b - cmd_a)],
                     "measured_std_deg": [float(v) for v in np.degrees(np.sqrt(np.maximum(np.diag(cov), 0)))],
                     "rotation_error_deg": err, "unexplained_px": unexplained})
    d_steps, y, sig = np.array(d_steps), np.array(y), np.array(sig)
    fits = [_fit_axis(d_steps[:, k], y[:, k], sig[:, k]) for k in (0, 1)]
    drift = {"pan_scale_rel": fits[0][0], "tilt_scale_rel": fits[1][0],
             "pan_lost_steps": fits[0][1], "tilt_lost_steps": fits[1][1]}
    std = {"pan_scale_rel": fits[0][2], "tilt_scale_rel": fits[1][2],
           "pan_lost_steps": fits[0][3], "tilt_lost_steps": fits[1][3]}
    if range_steps is None:
        st = np.array([r["steps_a"] for r in rows] + [r["steps_b"] for r in rows], float)
        range_steps = {"pan": (st[:, 0].min(), st[:, 0].max()), "tilt": (st[:, 1].min(), st[:, 1].max())}
    # What the calibration itself can't know shows up here as well: its scale's error, and its focal
    # length's (a homography's rotation angle scales with f); a drift within those is not the head's.
    cal = _calibration_std(model, uncertainty)
    judged = _judge(model, drift, std, range_steps, drift_px, z_limit, cal,
                    "the views' rotations show {parts}: enough to point up to {implied:.2f} px off within {within}")
    return {"kind": "rotation_check", "pairs": rows, "drift": drift, "drift_std": std, **judged,
            "message": "; ".join(judged["reasons"]) if judged["reasons"] else
            f"the views turn as the steps say (drift under {drift_px:g} px over the range, or within noise)"}


def _calibration_std(model: HeadModel, uncertainty: dict | None) -> dict:
    """1-sigma of the check's numbers that the calibration's own uncertainty explains (zero without one)."""
    out = {k: 0.0 for k in DRIFT_KEYS}
    if not isinstance(uncertainty, dict):
        return out

    def rel(key, value):
        v = uncertainty.get(key)
        return v / value if isinstance(v, (int, float)) and math.isfinite(v) else 0.0

    # pan moves the image along x (fx), tilt along y (fy)
    out["pan_scale_rel"] = math.hypot(rel("pan_scale", model.pan_scale), rel("fx", model.K[0, 0]))
    out["tilt_scale_rel"] = math.hypot(rel("tilt_scale", model.tilt_scale), rel("fy", model.K[1, 1]))
    return out


def _judge(model, drift, std, range_steps, drift_px, z_limit, cal, template) -> dict:
    """Significance of each drift number (beyond ``z_limit`` of its sigma, with ``cal`` in quadrature),
    the pointing error the significant ones imply over ``range_steps``, and the verdict."""
    range_steps = {k: (float(min(range_steps[k])), float(max(range_steps[k]))) for k in ("pan", "tilt")}
    significant = {}
    for k in DRIFT_KEYS:
        sd = None if std[k] is None else math.hypot(std[k], cal.get(k, 0.0))
        significant[k] = bool(drift[k] is not None and sd and abs(drift[k]) > z_limit * sd)
    vec = np.array([drift["pan_scale_rel"] if significant["pan_scale_rel"] else 0.0,
                    drift["tilt_scale_rel"] if significant["tilt_scale_rel"] else 0.0,
                    -model.pan_scale * drift["pan_lost_steps"] if significant["pan_lost_steps"] else 0.0,
                    -model.tilt_scale * drift["tilt_lost_steps"] if significant["tilt_lost_steps"] else 0.0])
    implied = implied_pointing_px(model, vec, range_steps)
    reasons = []
    if implied > drift_px:
        parts = ", ".join(f"{k} {drift[k]:+.3g} (+-{std[k]:.2g})" for k in DRIFT_KEYS if significant[k])
        within = (f"pan {range_steps['pan'][0]:.0f}..{range_steps['pan'][1]:.0f}, tilt "
                  f"{range_steps['tilt'][0]:.0f}..{range_steps['tilt'][1]:.0f} steps")
        reasons.append(template.format(parts=parts, implied=implied, within=within))
    return {"significant": significant, "implied_px": implied,
            "range_steps": {k: list(v) for k, v in range_steps.items()}, "drift_px": float(drift_px), "verdict": "drifted" if reasons else "ok", "reasons": reasons}


def rotation_change(model: HeadModel, reference: View, now: Sequence[View], baseline: dict, *, method: str = "sift",
                    ransac_px: float = 1.0, drift_px: float = 1.0, range_steps: dict | None = None,
                    z_limit: float = Z_LIMIT) -> dict:
    """What changed since a baseline check: the board-free way to catch drift smaller than the calibration's error.

    A check against the calibration alone (:func:`rotation_check`) also sees the calibration's own
    errors (its scale, its focal length) and the scene's parallax (about lever arm / distance), all
    constant for a head. Taken right after a calibration, a check of ``reference`` (a view, kept) with
    views at other steps is the ``baseline``; later, ``now`` (views at the same or other steps) are
    paired with that same reference view. The scale's change is ``now`` minus ``baseline``; the lost
    steps come from the pairs across the two epochs (with a view now at the reference's steps among
    ``now``, they are the axis's slip since, plus what a changed scale moves at the reference's count).

    Returns
    -------
    dict: ``kind`` "rotation_change", ``change`` / ``change_std`` (``pan_scale_rel`` ... as in
    :func:`rotation_check`), ``now`` (the check of the pairs), ``significant``, ``implied_px``,
    ``verdict``, ``reasons``, ``message``.
    """
    check = rotation_check(model, [(reference, v) for v in now], method=method, ransac_px=ransac_px,
                           drift_px=drift_px, range_steps=range_steps, z_limit=z_limit)
    return change_from_checks(model, check, baseline, drift_px=drift_px, range_steps=range_steps, z_limit=z_limit)


def change_from_checks(model: HeadModel, check: dict, baseline: dict, *, drift_px: float = 1.0,
                       range_steps: dict | None = None, z_limit: float = Z_LIMIT) -> dict:
    """:func:`rotation_change` from its two checks' results (``check``: the reference paired with views now)."""
    change, std = {}, {}
    for k in DRIFT_KEYS:
        now_v, now_s = check["drift"][k], check["drift_std"][k]
        if "scale" in k:
            base_v, base_s = baseline["drift"].get(k), baseline["drift_std"].get(k)
            ok = None not in (now_v, now_s, base_v, base_s)
            change[k] = now_v - base_v if ok else None
            std[k] = math.hypot(now_s, base_s) if ok else None
        else:   # the cross-epoch pairs measure the steps lost since the reference directly
            change[k], std[k] = now_v, now_s
    if range_steps is None:
        range_steps = check["range_steps"]
    judged = _judge(model, change, std, range_steps, drift_px, z_limit, {},
                    "since the baseline the views' rotations changed by {parts}: enough to point up to "
                    "{implied:.2f} px off within {within}")
    return {"kind": "rotation_change", "change": change, "change_std": std, "now": check, **judged,
            "message": "; ".join(judged["reasons"]) if judged["reasons"] else
            f"the views turn as they did at the baseline (change under {drift_px:g} px over the range, "
            "or within noise)"}


def check_steps(model: HeadModel, centre_steps, *, fraction: float = 0.3, pan_limits=None, tilt_limits=None):
    """Step positions for a check about ``centre_steps``: the centre, then pan by -+``fraction`` of the
    horizontal field of view, then tilt by -+``fraction`` of the vertical one (clipped to the limits).

    Pair the first with each of the others (``[(v[0], v[k]) for k in 1..4]``): two motions per axis,
    so scale and lost steps separate.
    """
    w, h = model.image_size
    fov_h = 2 * math.atan(0.5 * w / model.K[0, 0])
    fov_v = 2 * math.atan(0.5 * h / model.K[1, 1])
    dp = int(round(fraction * fov_h / abs(model.pan_scale)))
    dt = int(round(fraction * fov_v / abs(model.tilt_scale)))
    p0, t0 = int(centre_steps[0]), int(centre_steps[1])
    out = [(p0, t0), (p0 - dp, t0), (p0 + dp, t0), (p0, t0 - dt), (p0, t0 + dt)]

    def clip(v, lim):
        return v if lim is None else int(np.clip(v, min(lim), max(lim)))
    return [(clip(p, pan_limits), clip(t, tilt_limits)) for p, t in out]
