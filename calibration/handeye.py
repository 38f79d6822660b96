"""Camera to tilt, T8 = ``T_tilt_cam``, by the paper's Tsai-Lenz method (paper 3.3), and T6.

For stations i, j the camera moves by A = T1_j @ inv(T1_i) (``T_camj_cami``, eq. 13)
and the tilt frame by B = inv(T9_j) @ T9_i (``T_tiltj_tilti``). The loop closes
as B @ T8 = T8 @ A (eq. 21). With P = 2 sin(theta / 2) * axis for each rotation
(eq. 14, 15):

    skew(P_A + P_B) @ P8' = P_A - P_B          least squares over pairs     (eq. 16)
    theta8 = 2 atan(|P8'|), axis8 = P8' / |P8'|                            (eq. 18, 19)
    R8 = I + sin(theta8) H + (1 - cos(theta8)) H^2, H = skew(axis8)        (eq. 20)
    (R_B - I) @ t8 = R8 @ t_A - t_B            least squares over pairs     (eq. 22)

This is the same algorithm (and the same all-pairs choice) as OpenCV's
``calibrateHandEye(..., method=CALIB_HAND_EYE_TSAI)``; a test holds them together.
OpenCV's version returns a silent identity or NaN on degenerate motion; this one
raises :class:`CalibrationError` saying what the plan lacks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CalibrationError
from .step_angle import rotation_axis_angle
from .transforms import T_from_R_t, invert, matrix_about_axis, mean_transform, rotation_error_rad, skew

#: Each joint must turn by at least this much over the stations (radians).
MIN_JOINT_RANGE_RAD = np.radians(5.0)
#: Pairs whose tilt frame turns less than this carry almost no information (radians).
MIN_PAIR_ANGLE_RAD = np.radians(0.5)


@dataclass
class HandEye:
    """T8 with what it was computed from."""

    T_tilt_cam: np.ndarray     # (4, 4)
    pairs: np.ndarray          # (M, 2) station index pairs (i, j) used
    rotation_rms_rad: float    # RMS of the angles of B @ T8 @ inv(A) @ inv(T8) (loop closure)
    translation_rms_m: float   # RMS residual of eq. 22
    axis_spread: float         # second singular value / first of the B rotation axes (0: one axis only)


def rodrigues_P(R: np.ndarray) -> np.ndarray:
    """P = 2 sin(theta / 2) * axis (eq. 14, 15) of rotations (..., 3, 3), 0 <= theta < pi."""
    theta, w = rotation_axis_angle(R)
    n = np.linalg.norm(w, axis=-1, keepdims=True)
    axis = np.divide(w, n, out=np.zeros_like(w), where=n > 1e-15)
    return 2.0 * np.sin(theta / 2.0)[..., None] * axis


def tsai_lenz(T_A: np.ndarray, T_B: np.ndarray) -> np.ndarray:
    """X solving B @ X = X @ A for motion stacks (M, 4, 4), written as the paper gives it.

    Returns
    -------
    X : (4, 4); for A = camera motions and B = tilt motions X is ``T_tilt_cam``.
    """
    R_A, t_A = T_A[:, :3, :3], T_A[:, :3, 3]
    R_B, t_B = T_B[:, :3, :3], T_B[:, :3, 3]
    P_A, P_B = rodrigues_P(R_A), rodrigues_P(R_B)
    M = skew(P_A + P_B).reshape(-1, 3)                      # eq. 16 stacked
    P8p = np.linalg.lstsq(M, (P_A - P_B).reshape(-1), rcond=None)[0]
    norm = np.linalg.norm(P8p)
    theta8 = 2.0 * np.arctan(norm)                         # eq. 18
    axis8 = P8p / norm if norm > 0 else np.array([1.0, 0.0, 0.0])   # eq. 19
    R8 = matrix_about_axis(axis8, theta8)                  # eq. 20
    C = (R_B - np.eye(3)).reshape(-1, 3)                   # eq. 22 stacked
    d = (np.einsum("ij,mj->mi", R8, t_A) - t_B).reshape(-1)
    t8 = np.linalg.lstsq(C, d, rcond=None)[0]
    return T_from_R_t(R8, t8)


def motions(T_cam_world: np.ndarray, T_base_tilt: np.ndarray, pairs):
    """Camera motions A = T1_j inv(T1_i) and tilt motions B = inv(T9_j) T9_i (eq. 13) for pairs (M, 2)."""
    T1 = np.asarray(T_cam_world, dtype=float)
    T9 = np.asarray(T_base_tilt, dtype=float)
    i, j = np.asarray(pairs).T
    return T1[j] @ invert(T1[i]), invert(T9[j]) @ T9[i]


def all_pairs(n: int) -> np.ndarray:
    """Every (i, j) with i < j, OpenCV's (and Tsai's) choice: (n(n-1)/2, 2)."""
    i, j = np.triu_indices(n, 1)
    return np.stack([i, j], axis=1)


def check_motion(pan, tilt, *, min_range: float = MIN_JOINT_RANGE_RAD, min_stations: int = 3) -> None:
    """Refuse station sets that cannot determine T8, saying what to change.

    Parameters
    ----------
    pan, tilt : (N,) joint angles of the stations, radians
    """
    pan, tilt = np.asarray(pan, float), np.asarray(tilt, float)
    if len(pan) < min_stations:
        raise CalibrationError(f"camera-to-tilt (T8) needs at least {min_stations} stations that see the board, "
                               f"got {len(pan)}: add stations or move the board into view")
    missing = [f"{name} spans only {np.degrees(np.ptp(a)):.2f} deg (at least {np.degrees(min_range):.0f} deg "
               f"needed): widen the {name} range"
               for name, a in (("pan", pan), ("tilt", tilt)) if np.ptp(a) < min_range]
    if missing:
        only = "; ".join(missing)
        raise CalibrationError("camera-to-tilt (T8) needs rotations about both axes, but " + only)


def hand_eye(T_cam_world: np.ndarray, T_base_tilt: np.ndarray, *, pairs=None,
             min_pair_angle: float = MIN_PAIR_ANGLE_RAD) -> HandEye:
    """T8 from station poses T1 (N, 4, 4) and tilt-to-base transforms T9 (N, 4, 4).

    Parameters
    ----------
    pairs : (M, 2) station pairs; default every pair, keeping those whose tilt frame turns
        by at least ``min_pair_angle`` (so pan-only, tilt-only and mixed motions all enter).

    Raises
    ------
    CalibrationError
        too few usable pairs, or every motion about one axis.
    """
    T1 = np.asarray(T_cam_world, dtype=float)
    T9 = np.asarray(T_base_tilt, dtype=float)
    pairs = all_pairs(len(T1)) if pairs is None else np.asarray(pairs, dtype=int).reshape(-1, 2)
    A, B = motions(T1, T9, pairs)
    theta_B, w_B = rotation_axis_angle(B[:, :3, :3])
    keep = theta_B >= min_pair_angle
    if keep.sum() < 2:
        raise CalibrationError(f"camera-to-tilt (T8) needs at least 2 station pairs that turn by "
                               f"{np.degrees(min_pair_angle):.1f} deg or more, got {int(keep.sum())}: "
                               "widen the pan and tilt ranges")
    pairs, A, B = pairs[keep], A[keep], B[keep]
    axes = w_B[keep] / np.linalg.norm(w_B[keep], axis=1, keepdims=True)
    sv = np.linalg.svd(axes, compute_uv=False)
    spread = float(sv[1] / sv[0])
    if spread < 0.05:
        raise CalibrationError("camera-to-tilt (T8) needs rotations about two different axes, but every station "
                               "pair turns about (nearly) one axis: the plan must move both pan and tilt")
    X = tsai_lenz(A, B)
    loop = B @ X @ invert(X @ A)
    rot_rms = float(np.sqrt(np.mean(rotation_error_rad(loop[:, :3, :3], np.eye(3)) ** 2)))
    res = np.einsum("mij,j->mi", B[:, :3, :3] - np.eye(3), X[:3, 3]) - (A[:, :3, 3] @ X[:3, :3].T - B[:, :3, 3])
    return HandEye(X, pairs, rot_rms, float(np.sqrt(np.mean(res ** 2))), spread)


def T_base_world_from_stations(T_base_tilt: np.ndarray, T_tilt_cam: np.ndarray, T_cam_world: np.ndarray):
    """T6 = T5 T4 T8 T1_i for every station, averaged (chordal rotation mean, mean translation).

    Returns
    -------
    T_base_world : (4, 4)
    each : (N, 4, 4) the per-station values
    spread : (N, 2) per station: rotation (radians) and translation (metres) from the mean
    """
    each = np.asarray(T_base_tilt, float) @ np.asarray(T_tilt_cam, float) @ np.asarray(T_cam_world, float)
    T6 = mean_transform(each)
    spread = np.stack([rotation_error_rad(each[:, :3, :3], T6[:3, :3]),
                       np.linalg.norm(each[:, :3, 3] - T6[:3, 3], axis=1)], axis=1)
    return T6, each, spread
