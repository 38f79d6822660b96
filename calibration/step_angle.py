"""Step count to joint angle for one axis (paper 3.2).

One axis moves over N stations while the other stays. The camera is bolted
to the tilt frame, so it turns exactly as the joint does: the relative motion
of station i against the reference station 0,

    H_i = inv(T1_i) @ T1_0                                          (eq. 10)

is a rotation about the joint's axis (in the world frame) by
theta_i = atan2(|w|, trace(R_i) - 1), w = skew^-1 of R_i's antisymmetric part
(eq. 11, 12). The paper averages theta_i / steps_i (eq. 9); here the angles are
signed (the sign of each rotation axis against the mean axis) and the scale
comes from a least-squares line theta_i = scale * (steps_i - steps_0) + c with
every station's residual kept. The intercept c absorbs the reference station's
own pose error; it is NOT the joint's angle offset, which relative rotations
cannot see and which the frame definitions fix at 0 (MODEL.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CalibrationError
from .transforms import invert

#: Less total motion than this (radians) gives a scale too poorly determined to trust.
MIN_RANGE_RAD = np.radians(3.0)


@dataclass
class AxisFit:
    """The step-to-angle fit of one joint."""

    name: str
    scale: float             # radians per step (eq. 8)
    scale_std: float         # 1-sigma from the line fit's residuals
    offset: float            # joint angle at step 0: 0 by the frame definitions
    intercept: float         # least-squares intercept (diagnostic; ~ the reference pose's error)
    steps: np.ndarray        # (N,) step counts of the stations (input order)
    angles: np.ndarray       # (N,) signed measured angles relative to the reference, radians
    residuals: np.ndarray    # (N,) measured - fitted angle, radians
    axis_world: np.ndarray   # (3,) unit direction of the joint axis in the world frame
    point_world: np.ndarray  # (3,) the point of the axis nearest the world origin


def relative_motions(T_cam_world: np.ndarray, ref: int = 0) -> np.ndarray:
    """H_i = inv(T1_i) @ T1_ref (eq. 10): (N, 4, 4) rigid motions in the world frame."""
    T = np.asarray(T_cam_world, dtype=float)
    return invert(T) @ T[ref]


def rotation_axis_angle(R: np.ndarray):
    """Unsigned angle (eq. 11) and w (eq. 12) of rotations R (..., 3, 3).

    Returns
    -------
    theta : (...,) in [0, pi]
    w : (..., 3) = (r32 - r23, r13 - r31, r21 - r12) = 2 sin(theta) * axis
    """
    R = np.asarray(R, dtype=float)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    theta = np.arctan2(np.linalg.norm(w, axis=-1), np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return theta, w


def fit_axis(steps, T_cam_world, ref: int = 0, *, name: str = "axis",
             min_range: float = MIN_RANGE_RAD) -> AxisFit:
    """Scale (rad/step) of one joint from stations where only that joint moved.

    Parameters
    ----------
    steps : (N,) the moving joint's step counts
    T_cam_world : (N, 4, 4) camera pose T1 at each station
    ref : index of the reference station (angle 0)
    name : "pan" or "tilt", for messages
    min_range : least span of measured angles, radians

    Raises
    ------
    CalibrationError
        fewer than 3 stations, fewer than 3 distinct step counts, or too small a range.
    """
    steps = np.asarray(steps, dtype=float)
    T = np.asarray(T_cam_world, dtype=float)
    n = len(steps)
    if n < 3 or len(np.unique(steps)) < 3:
        raise CalibrationError(
            f"the {name} scale needs at least 3 stations at different {name} steps with the other axis fixed, "
            f"got {len(np.unique(steps))}; add {name}-only stations to the plan")
    order = np.r_[ref, np.delete(np.arange(n), ref)]
    steps, T = steps[order], T[order]
    H = relative_motions(T, 0)
    theta, w = rotation_axis_angle(H[:, :3, :3])
    ds = steps - steps[0]
    moving = theta > 1e-9
    # Mean axis up to sign: principal direction of the w_i (weighted by their length).
    W = w[moving]
    _, _, Vt = np.linalg.svd(W, full_matrices=False)
    a = Vt[0]
    sign = np.sign(W @ a)
    # Orient it so that more steps turn the camera by a positive angle about it.
    if np.sum(sign * theta[moving] * ds[moving]) < 0:
        a, sign = -a, -sign
    signed = np.zeros(n)
    signed[moving] = sign * theta[moving]
    span = signed.max() - signed.min()
    if span < min_range:
        raise CalibrationError(
            f"the {name}-only stations span only {np.degrees(span):.2f} deg of {name}; at least "
            f"{np.degrees(min_range):.1f} deg is needed: widen the {name} range of the plan")
    axis = np.sum((sign[:, None] * W), axis=0)
    axis /= np.linalg.norm(axis)
    X = np.stack([ds, np.ones(n)], axis=1)
    coef, *_ = np.linalg.lstsq(X, signed, rcond=None)
    scale, intercept = coef
    res = signed - X @ coef
    dof = max(n - 2, 1)
    cov = (res @ res / dof) * np.linalg.inv(X.T @ X)
    if scale <= 0 or not np.isfinite(scale):
        raise CalibrationError(f"the {name} stations give no usable rotation (scale {scale!r})")
    # A point on the axis: H_i = [R_i | (I - R_i) c] for a rotation about an axis through c.
    A = np.concatenate(np.eye(3) - H[moving, :3, :3])
    b = np.concatenate(H[moving, :3, 3])
    c = np.linalg.lstsq(A, b, rcond=None)[0]
    c = c - a * (a @ c)
    inv = np.argsort(order)
    return AxisFit(name, float(scale), float(np.sqrt(cov[0, 0])), 0.0, float(intercept),
                   steps[inv], signed[inv], res[inv], axis, c)
