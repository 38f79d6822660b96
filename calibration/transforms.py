"""Rigid transforms as pure functions on numpy arrays.

Conventions (see docs/conventions.md): ``T_a_b`` is a 4x4 homogeneous matrix
mapping coordinates in frame ``b`` to frame ``a``; rotations are 3x3 matrices
or Rodrigues vectors (axis * angle, radians). Functions accept stacks of
transforms with shape ``(..., 4, 4)`` where noted.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def T_from_R_t(R: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """Homogeneous transform from rotation ``R`` (..., 3, 3) and translation ``t`` (..., 3)."""
    R = np.asarray(R, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    if t is not None:
        T[..., :3, 3] = np.asarray(t, dtype=float)
    T[..., 3, 3] = 1.0
    return T


def R_t_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split ``T`` (..., 4, 4) into rotation (..., 3, 3) and translation (..., 3)."""
    T = np.asarray(T, dtype=float)
    return T[..., :3, :3].copy(), T[..., :3, 3].copy()


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) ``T`` (..., 4, 4): ``T_b_a`` from ``T_a_b``."""
    R, t = R_t_from_T(T)
    Rt = np.swapaxes(R, -1, -2)
    return T_from_R_t(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def matrix_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) from Rodrigues vector(s) (..., 3)."""
    rotvec = np.asarray(rotvec, dtype=float)
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rodrigues vector(s) (..., 3) from rotation matrix (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def T_from_rotvec_t(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Transform from a Rodrigues vector and a translation (the rig file's form)."""
    return T_from_R_t(matrix_from_rotvec(rotvec), t)


def rotvec_t_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rodrigues vector and translation of ``T`` (the rig file's form)."""
    R, t = R_t_from_T(T)
    return rotvec_from_matrix(R), t


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``; ``v`` (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def Rx(angle: np.ndarray | float) -> np.ndarray:
    """Rotation(s) about x by ``angle`` radians; shape ``angle.shape + (3, 3)``."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2] = c, -s
    R[..., 2, 1], R[..., 2, 2] = s, c
    return R


def Rz(angle: np.ndarray | float) -> np.ndarray:
    """Rotation(s) about z by ``angle`` radians; shape ``angle.shape + (3, 3)``."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def matrix_about_axis(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation(s) by ``angle`` about unit vector ``axis`` (3,) (Rodrigues' formula, eq. 20)."""
    a = np.asarray(angle, dtype=float)
    H = skew(np.asarray(axis, dtype=float))
    s, c = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
    return np.eye(3) + s * H + (1.0 - c) * (H @ H)


def angle_of_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) in [0, pi] of R (..., 3, 3), robust near 0 and pi (eq. 11-12)."""
    R = np.asarray(R, dtype=float)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(w, axis=-1), np.trace(R, axis1=-2, axis2=-1) - 1.0)


def mean_rotation(Rs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean of rotations ``Rs`` (N, 3, 3): the rotation nearest their (weighted) sum."""
    Rs = np.asarray(Rs, dtype=float)
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, dtype=float)
    M = np.einsum("n,nij->ij", w, Rs)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def mean_transform(Ts: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean of rigid transforms (N, 4, 4): chordal mean rotation, (weighted) mean translation."""
    Ts = np.asarray(Ts, dtype=float)
    w = np.ones(len(Ts)) if weights is None else np.asarray(weights, dtype=float)
    t = np.einsum("n,ni->i", w, Ts[:, :3, 3]) / w.sum()
    return T_from_R_t(mean_rotation(Ts[:, :3, :3], w), t)


def rotation_error_rad(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of the rotation taking ``R_b`` to ``R_a`` (geodesic distance), radians."""
    return angle_of_rotation(np.asarray(R_a) @ np.swapaxes(np.asarray(R_b), -1, -2))


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points (..., 3) through transform ``T`` (4, 4)."""
    T = np.asarray(T, dtype=float)
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]
