"""Synthetic heads sharing one world, and calibrations of them with a known uncertainty.

For tests and benchmarks of what several heads do together (triangulation): heads placed around
the board, each with the parameter covariance its calibration would report (refine's
``sigma^2 (J^T J)^-1`` from simulated stations of that very head), and calibrations drawn from it.
"""

from __future__ import annotations

import numpy as np

from . import refine
from .board import BoardSpec
from .model import HeadModel
from .plan import plan_steps
from .synthetic import simulate_stations
from .transforms import T_from_R_t, invert, matrix_about_axis
from .head_views import ParameterCovariance


def moved_about(model: HeadModel, angle: float, pivot_world, axis_world=None, shift_world=None) -> HeadModel:
    """``model``'s head carried round ``pivot_world`` by ``angle`` radians (then shifted by ``shift_world``).

    The axis defaults to the head's own pan axis, so the moved head stands as level as the first; it
    sees the world as the first would see it turned the other way: T6' = T6 @ T_world_world'.
    """
    T6 = model.T_base_world
    axis = (invert(T6)[:3, :3] @ np.array([0.0, 0.0, 1.0])) if axis_world is None else np.asarray(axis_world, float)
    axis = axis / np.linalg.norm(axis)
    c = np.asarray(pivot_world, float)
    R = matrix_about_axis(axis, -angle)     # world' <- world: the head moves by +angle, the world by -angle
    T = T_from_R_t(R, c - R @ c)
    if shift_world is not None:
        T = T @ T_from_R_t(np.eye(3), -np.asarray(shift_world, float))
    return model.copy(T_base_world=T6 @ T)


def camera_centre_world(model: HeadModel, pan_steps: float = 0.0, tilt_steps: float = 0.0) -> np.ndarray:
    """The optical centre (3,) in the world at these steps."""
    pan, tilt = model.angles_from_steps(pan_steps, tilt_steps)
    return invert(model.T_cam_world(pan, tilt))[:3, 3]


def calibration_covariance(model: HeadModel, board: BoardSpec, *, noise_px: float = 0.2, stations: int = 25,
                           pan_deg: float = 40.0, tilt_deg: float = 30.0, names=None, seed: int = 0,
                           min_corners: int = 8) -> ParameterCovariance:
    """The covariance refine would report for a calibration of ``model`` from ``stations`` on ``board``.

    ``sigma^2 (J^T J)^-1`` with J the corners' Jacobian at the truth (central differences), for the
    free parameters ``names`` (default: refine's layout with intrinsics and the paper's axes).
    """
    names = tuple(refine.layout(extended=False) if names is None else names)
    steps = plan_steps(np.radians([-pan_deg, pan_deg]), np.radians([-tilt_deg, tilt_deg]), stations,
                       model.pan_scale, model.tilt_scale)
    st = simulate_stations(model, board, steps, noise_px=0.0, rng=np.random.default_rng(seed),
                           min_corners=min_corners)
    data = refine.RefineData.from_stations(st, names, model)
    x = refine.pack(model, names)
    h = 1e-6 * np.maximum(np.abs(x), 1e-3)
    J = np.empty((2 * len(data.pixels), len(names)))
    for i in range(len(names)):
        e = np.zeros_like(x)
        e[i] = h[i]
        J[:, i] = (refine.residuals(x + e, data) - refine.residuals(x - e, data)) / (2 * h[i])
    s = np.linalg.norm(J, axis=0)
    Jn = J / s
    cov = noise_px ** 2 * np.linalg.inv(Jn.T @ Jn) / np.outer(s, s)
    return ParameterCovariance(names, 0.5 * (cov + cov.T), "covariance")


def draw_calibration(model: HeadModel, pc: ParameterCovariance, rng) -> HeadModel:
    """A calibration of ``model`` as one run would give it: the truth plus an error drawn from ``pc``."""
    x = refine.pack(model, pc.names)
    L = np.linalg.cholesky(pc.matrix + 1e-30 * np.eye(len(x)))
    return refine.unpack(x + L @ rng.standard_normal(len(x)), pc.names, model)


def covariance_field(pc: ParameterCovariance) -> dict:
    """``pc`` as the calibration result's ``covariance`` field."""
    return {"parameters": list(pc.names), "matrix": [[float(v) for v in row] for row in pc.matrix]}
