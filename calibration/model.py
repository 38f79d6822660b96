"""The geometric model of a pan-tilt camera head (Ngan & Valkenburg; docs/conventions.md).

Pure functions on numpy arrays plus :class:`HeadModel`, a plain record of
every parameter. Angles are radians, lengths metres. ``pan``/``tilt`` are
joint angles (alpha, beta); step counts are converted by eq. 8:
``angle = scale * steps + offset``.

Chain (MODEL.md): ``P_cam = inv(T_base_tilt(pan, tilt) @ T_tilt_cam) @ T_base_world @ P_world``
then ``pixel = distort_and_project(K, dist, P_cam)`` (eq. 24).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import cv2
import numpy as np

from .transforms import Rx, Rz, T_from_R_t, invert, matrix_about_axis


# -- step count <-> joint angle (eq. 8) ---------------------------------------------------

def angle_from_steps(steps, scale: float, offset: float = 0.0):
    """Joint angle in radians from the unit's step count (eq. 8)."""
    return scale * np.asarray(steps, dtype=float) + offset


def steps_from_angle(angle, scale: float, offset: float = 0.0):
    """Step count (float, not rounded) that gives joint ``angle`` radians (inverse of eq. 8)."""
    return (np.asarray(angle, dtype=float) - offset) / scale


# -- joint transforms ---------------------------------------------------------------------

def T_base_pan(pan) -> np.ndarray:
    """T5(alpha): pan frame to base, a rotation about z_B; shape ``pan.shape + (4, 4)``."""
    return T_from_R_t(Rz(pan))


def tilt_axis(axis_skew: float = 0.0) -> np.ndarray:
    """Direction u of the tilt axis in the pan frame: (cos s, 0, sin s)."""
    return np.array([np.cos(axis_skew), 0.0, np.sin(axis_skew)])


def T_pan_tilt(tilt, axis_offset: float = 0.0, axis_skew: float = 0.0) -> np.ndarray:
    """T4(beta): tilt frame to pan frame.

    The paper's ``Rx(beta)`` when ``axis_offset == axis_skew == 0``; otherwise the
    extended model ``Trans(p) @ Rot(u, beta) @ Trans(-p)`` with ``p = (0, d, 0)``
    and ``u = (cos s, 0, sin s)`` (MODEL.md, "Beyond the paper").
    """
    tilt = np.asarray(tilt, dtype=float)
    if axis_skew == 0.0:
        R = Rx(tilt)
    else:
        R = matrix_about_axis(tilt_axis(axis_skew), tilt)
    p = np.array([0.0, axis_offset, 0.0])
    t = p - np.einsum("...ij,j->...i", R, p)
    return T_from_R_t(R, t)


def T_base_tilt(pan, tilt, axis_offset: float = 0.0, axis_skew: float = 0.0) -> np.ndarray:
    """T9 = T5(alpha) @ T4(beta): tilt frame to base at joint angles (pan, tilt)."""
    pan, tilt = np.broadcast_arrays(np.asarray(pan, dtype=float), np.asarray(tilt, dtype=float))
    return T_base_pan(pan) @ T_pan_tilt(tilt, axis_offset, axis_skew)


# -- the camera ---------------------------------------------------------------------------

def project_cam(points_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) of camera-frame points (..., 3) through OpenCV's distortion model.

    Same result as ``cv2.projectPoints`` with zero pose for dist = (k1, k2, p1, p2, k3),
    written in numpy so it vectorises and differentiates. Points must have z > 0.
    """
    P = np.asarray(points_cam, dtype=float)
    d = np.zeros(5)
    dd = np.asarray(dist, dtype=float).ravel()[:5]
    d[: len(dd)] = dd
    k1, k2, p1, p2, k3 = d
    x = P[..., 0] / P[..., 2]
    y = P[..., 1] / P[..., 2]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    K = np.asarray(K, dtype=float)
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return np.stack([u, v], axis=-1)


def distortion_limit(dist) -> float:
    """Normalised (undistorted) radius r up to which the radial distortion is monotonic, inf when always.

    OpenCV's radial mapping ``r_d = r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` is a polynomial: past the first
    r where ``d r_d / d r = 1 + 3 k1 r^2 + 5 k2 r^4 + 7 k3 r^6`` reaches 0 it turns back, so a point
    farther off axis than that maps *into* the image again (a ghost: the real lens shows it outside the
    image or not at all). The model is invalid beyond this radius. Tangential terms (p1, p2, ~1e-3)
    are left out of this test.
    """
    d = np.zeros(5)
    dd = np.asarray(dist, dtype=float).ravel()[:5]
    d[: len(dd)] = dd
    return _distortion_limit(float(d[0]), float(d[1]), float(d[4]))


@lru_cache(maxsize=256)
def _distortion_limit(k1: float, k2: float, k3: float) -> float:
    coeffs = np.array([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0])   # in s = r^2
    nz = np.flatnonzero(coeffs != 0.0)
    coeffs = coeffs[nz[0]:]
    if len(coeffs) < 2:
        return float("inf")
    s = np.roots(coeffs)
    s = s[(np.abs(s.imag) <= 1e-9 * np.maximum(np.abs(s.real), 1.0)) & (s.real > 0)].real
    return float(np.sqrt(s.min())) if len(s) else float("inf")


def distorted_radius(r, dist):
    """Distorted normalised radius r_d of undistorted normalised radius r (radial terms only)."""
    d = np.zeros(5)
    dd = np.asarray(dist, dtype=float).ravel()[:5]
    d[: len(dd)] = dd
    r2 = np.asarray(r, dtype=float) ** 2
    return np.asarray(r, dtype=float) * (1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4])))


def ray_cam_from_pixel(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Unit rays (..., 3) in the camera frame through pixels (..., 2), undistorted by OpenCV."""
    px = np.asarray(pixels, dtype=float)
    flat = px.reshape(-1, 1, 2)
    norm = cv2.undistortPoints(flat, np.asarray(K, dtype=float), np.asarray(dist, dtype=float).ravel(),
                               criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
    xy = norm.reshape(px.shape[:-1] + (2,))
    rays = np.concatenate([xy, np.ones(px.shape[:-1] + (1,))], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


# -- the whole head -----------------------------------------------------------------------

@dataclass
class HeadModel:
    """Every parameter of a calibrated (or simulated) head, in SI units.

    ``T_tilt_cam`` is T8 (camera to tilt), ``T_base_world`` is T6 (world to base).
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    pan_scale: float
    tilt_scale: float
    T_tilt_cam: np.ndarray
    T_base_world: np.ndarray
    pan_offset: float = 0.0
    tilt_offset: float = 0.0
    tilt_axis_offset: float = 0.0
    tilt_axis_skew: float = 0.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=float).ravel()
        self.T_tilt_cam = np.asarray(self.T_tilt_cam, dtype=float).reshape(4, 4)
        self.T_base_world = np.asarray(self.T_base_world, dtype=float).reshape(4, 4)
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    def copy(self, **changes) -> "HeadModel":
        return replace(self, **changes)

    # steps <-> angles
    def angles_from_steps(self, pan_steps, tilt_steps):
        """(pan, tilt) radians from step counts."""
        return (angle_from_steps(pan_steps, self.pan_scale, self.pan_offset),
                angle_from_steps(tilt_steps, self.tilt_scale, self.tilt_offset))

    def steps_from_angles(self, pan, tilt):
        """(pan_steps, tilt_steps) as floats from joint angles in radians."""
        return (steps_from_angle(pan, self.pan_scale, self.pan_offset),
                steps_from_angle(tilt, self.tilt_scale, self.tilt_offset))

    # transforms at a pose
    def T_base_tilt(self, pan, tilt) -> np.ndarray:
        return T_base_tilt(pan, tilt, self.tilt_axis_offset, self.tilt_axis_skew)

    def T_base_cam(self, pan, tilt) -> np.ndarray:
        """Camera to base at joint angles (pan, tilt) radians; (..., 4, 4)."""
        return self.T_base_tilt(pan, tilt) @ self.T_tilt_cam

    def T_cam_world(self, pan, tilt) -> np.ndarray:
        """T1 at joint angles: world to camera; (..., 4, 4)."""
        return invert(self.T_base_cam(pan, tilt)) @ self.T_base_world

    # projection (eq. 24) and back-projection
    def points_cam(self, points_world: np.ndarray, pan, tilt) -> np.ndarray:
        """World points (N, 3) in the camera frame at one pose (pan, tilt): (N, 3)."""
        T = self.T_cam_world(pan, tilt)
        return np.asarray(points_world, dtype=float) @ T[:3, :3].T + T[:3, 3]

    def project(self, points_world: np.ndarray, pan: float, tilt: float) -> np.ndarray:
        """Pixels (N, 2) of world points (N, 3) at joint angles (pan, tilt) radians.

        Points behind the camera (z <= 0) give NaN pixels, and so do points farther off the optical
        axis than the distortion polynomial is monotonic (:func:`distortion_limit`): past it the
        polynomial folds them back into the image, where the lens does not show them.
        """
        P = self.points_cam(points_world, pan, tilt)
        ok = P[..., 2] > 0
        r_max = self.distortion_limit
        if np.isfinite(r_max):
            with np.errstate(invalid="ignore", divide="ignore"):
                ok &= np.hypot(P[..., 0], P[..., 1]) < r_max * P[..., 2]
        px = project_cam(np.where(ok[..., None], P, np.nan), self.K, self.dist)
        return px

    def project_steps(self, points_world: np.ndarray, pan_steps, tilt_steps) -> np.ndarray:
        """As :meth:`project` at step counts."""
        return self.project(points_world, *self.angles_from_steps(pan_steps, tilt_steps))

    def ray_cam(self, pixels: np.ndarray) -> np.ndarray:
        """Unit rays (..., 3) in the camera frame through pixels (..., 2)."""
        return ray_cam_from_pixel(pixels, self.K, self.dist)

    def ray_world(self, pixels: np.ndarray, pan: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
        """(origin_world (3,), unit directions_world (..., 3)) of the rays through pixels at a pose."""
        T_world_cam = invert(self.T_cam_world(pan, tilt))
        d = self.ray_cam(pixels) @ T_world_cam[:3, :3].T
        return T_world_cam[:3, 3].copy(), d

    def ray_base(self, pixels: np.ndarray, pan: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
        """(origin_base (3,), unit directions_base (..., 3)) of the rays through pixels at a pose."""
        T = self.T_base_cam(pan, tilt)
        return T[:3, 3].copy(), self.ray_cam(pixels) @ T[:3, :3].T

    @property
    def distortion_limit(self) -> float:
        """Normalised radius beyond which the distortion model folds back (inf: never); see :func:`distortion_limit`."""
        return distortion_limit(self.dist)

    @property
    def principal_point(self) -> np.ndarray:
        return self.K[:2, 2].copy()
