"""Camera intrinsics and per-station camera pose from board detections (paper 3.1).

Intrinsics by ``cv2.calibrateCamera``; the pose T1 = ``T_cam_world`` of each
station by ``cv2.solvePnPGeneric`` with IPPE, which returns both solutions a
planar target allows, then refined by Levenberg-Marquardt. OpenCV is strict
about dtypes and shapes, so every array handed to it is reshaped explicitly.

A detection is any object with ``object_points`` (N, 3) in the world (board)
frame and ``pixels`` (N, 2) (``calibration.board.Detection``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import CalibrationError
from .transforms import T_from_R_t, matrix_from_rotvec, rotation_error_rad

#: Fewer corners than this in a view cannot give a trustworthy pose.
MIN_CORNERS = 6

#: The second IPPE solution is called an ambiguity when its reprojection RMS is
#: within this factor of the best one (a small or far board seen face-on).
AMBIGUITY_RATIO = 1.5


@dataclass
class Pose:
    """A station's camera pose estimate."""

    T_cam_world: np.ndarray   # (4, 4) T1: world (board) to camera
    rms_px: float             # RMS reprojection distance of this station's corners, pixels
    alt_rms_px: float         # the same for the other, distinct planar (IPPE) solution (inf: none)
    ambiguous: bool           # both planar solutions explain the corners about equally well
    n: int                    # number of corners used


def _obj(points) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 1, 3))


def _img(points) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 1, 2))


def spread_ok(object_points, min_ratio: float = 0.1) -> bool:
    """True when the corners span an area, not (nearly) a line: a homography needs that."""
    P = np.asarray(object_points, dtype=float).reshape(-1, 3)[:, :2]
    if len(P) < MIN_CORNERS:
        return False
    sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    return bool(sv[0] > 0 and sv[1] / sv[0] >= min_ratio)


#: chi-square at 99 % for 1 and 2 dof: distortion terms closer to 0 than this are not determined.
CHI2_99 = {1: 6.63, 2: 9.21}


def calibrate_intrinsics(detections, image_size, *, fix_k3: bool | None = True, fix_tangential: bool | None = None,
                         return_info: bool = False):
    """Intrinsics from several views of the planar board.

    Parameters
    ----------
    detections : sequence of detections (``object_points`` (N, 3), ``pixels`` (N, 2))
    image_size : (width, height) pixels
    fix_k3 : keep k3 = 0 (True), fit it (False), or fit it and drop it again when the views
        can't tell it from 0 (None)
    fix_tangential : the same for p1, p2 (default None: tangential distortion trades against the
        principal point, and so against T8's rotation, so it is kept only when it is measurable)
    return_info : also return a dict of what was fixed and the intrinsics' standard deviations

    Returns
    -------
    K : (3, 3), dist : (5,) k1 k2 p1 p2 k3, rms_px : float (OpenCV's RMS reprojection)
    [, info : {"fix_k3", "fix_tangential", "std": {"fx", ..., "k3"}}]
    """
    views = [d for d in detections if len(np.asarray(d.pixels).reshape(-1, 2)) >= MIN_CORNERS
             and spread_ok(d.object_points)]
    if len(views) < 3:
        raise CalibrationError(
            f"only {len(views)} views show at least {MIN_CORNERS} board corners spread over an area; "
            "intrinsics need 3 or more (move the board closer or widen the plan so more stations see it)")
    # calibrateCamera wants float32 object points (N, 1, 3) and image points (N, 1, 2).
    obj = [np.asarray(d.object_points, dtype=np.float32).reshape(-1, 1, 3) for d in views]
    img = [np.asarray(d.pixels, dtype=np.float32).reshape(-1, 1, 2) for d in views]
    w, h = int(image_size[0]), int(image_size[1])
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)

    def run(k3_fixed, tang_fixed):
        flags = (cv2.CALIB_FIX_K3 if k3_fixed else 0) | (cv2.CALIB_ZERO_TANGENT_DIST if tang_fixed else 0)
        try:
            out = cv2.calibrateCameraExtended(obj, img, (w, h), None, None, flags=flags, criteria=criteria)
        except cv2.error as e:
            raise CalibrationError(f"intrinsic calibration failed in OpenCV ({str(e).strip().splitlines()[-1]}); "
                                   "use more stations with larger parts of the board in view") from None
        rms, K, dist, _, _, std = out[:6]
        return float(rms), np.asarray(K, dtype=float).reshape(3, 3), dist5(dist), np.asarray(std, float).ravel()

    k3_fixed = bool(fix_k3) if fix_k3 is not None else False
    tang_fixed = bool(fix_tangential) if fix_tangential is not None else False
    rms, K, dist, std = run(k3_fixed, tang_fixed)
    # Drop terms the views don't determine (OpenCV's std order: fx fy cx cy k1 k2 p1 p2 k3 ...).
    drop_k3 = fix_k3 is None and (dist[4] / max(std[8], 1e-300)) ** 2 < CHI2_99[1]
    drop_t = fix_tangential is None and float(np.sum((dist[2:4] / np.maximum(std[6:8], 1e-300)) ** 2)) < CHI2_99[2]
    if drop_k3 or drop_t:
        k3_fixed, tang_fixed = k3_fixed or drop_k3, tang_fixed or drop_t
        rms, K, dist, std = run(k3_fixed, tang_fixed)
    if not return_info:
        return K, dist, rms
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    return K, dist, rms, {"fix_k3": k3_fixed, "fix_tangential": tang_fixed,
                          "std": {n: float(v) for n, v in zip(names, std[:9])}}


def dist5(dist) -> np.ndarray:
    """Distortion as exactly 5 coefficients k1 k2 p1 p2 k3 (OpenCV returns (1, 5) or (5, 1))."""
    d = np.zeros(5)
    flat = np.asarray(dist, dtype=float).ravel()[:5]
    d[: len(flat)] = flat
    return d


def reprojection_errors(T_cam_world, K, dist, object_points, pixels) -> np.ndarray:
    """Pixel errors (N, 2) = projected - detected for one station."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    rvec = cv2.Rodrigues(np.ascontiguousarray(R))[0]
    proj, _ = cv2.projectPoints(_obj(object_points), rvec, t.reshape(3, 1), np.asarray(K, float), dist5(dist))
    return proj.reshape(-1, 2) - np.asarray(pixels, dtype=float).reshape(-1, 2)


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) if len(err) else float("nan")


def estimate_pose(detection, K, dist) -> Pose:
    """T1 of one station: IPPE's two planar solutions, the better one refined by LM.

    Raises
    ------
    CalibrationError
        when the view has fewer than ``MIN_CORNERS`` corners or no solution.
    """
    obj = np.asarray(detection.object_points, dtype=float).reshape(-1, 3)
    px = np.asarray(detection.pixels, dtype=float).reshape(-1, 2)
    if len(obj) < MIN_CORNERS or len(obj) != len(px):
        raise CalibrationError(f"a pose needs at least {MIN_CORNERS} corners with pixels, got {len(px)}")
    if not spread_ok(obj):
        raise CalibrationError("a pose needs corners spread over an area of the board, not along one line")
    K = np.asarray(K, dtype=float).reshape(3, 3)
    d = dist5(dist)
    # IPPE needs the model plane at z = 0, which the board frame is (MODEL.md).
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(_obj(obj), _img(px), K, d, flags=cv2.SOLVEPNP_IPPE)
    if not n:
        raise CalibrationError("solvePnP found no pose for a station's corners")
    candidates = []
    for rv, tv in zip(rvecs, tvecs):
        rv, tv = np.asarray(rv, float).reshape(3, 1).copy(), np.asarray(tv, float).reshape(3, 1).copy()
        rv, tv = cv2.solvePnPRefineLM(_obj(obj), _img(px), K, d, rv, tv,
                                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
        T = T_from_R_t(matrix_from_rotvec(rv.ravel()), tv.ravel())
        candidates.append((_rms(reprojection_errors(T, K, d, obj, px)), T))
    candidates.sort(key=lambda c: c[0])
    best_rms, T = candidates[0]
    # After refinement both IPPE starts often reach the same minimum; only a distinct
    # second solution (the planar flip) that fits about as well is an ambiguity.
    distinct = [c for c in candidates[1:] if np.degrees(rotation_error_rad(c[1][:3, :3], T[:3, :3])) > 0.5]
    alt = distinct[0][0] if distinct else float("inf")
    if T[2, 3] <= 0:
        raise CalibrationError("the board's pose puts it behind the camera; check the board definition")
    return Pose(T, best_rms, alt, bool(alt < AMBIGUITY_RATIO * best_rms + 1e-9), len(obj))
