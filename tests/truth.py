"""The simulator rig's truth projected by independent code: the rig's own matrices composed here (not
through ``calibration.model.HeadModel``) and projected by OpenCV, so a test checks our model against it."""

from __future__ import annotations

import math

import cv2
import numpy as np


def projected_truth(rig, object_points, ps, ts) -> np.ndarray:
    """(N, 2) pixels where the rig's truth puts board corners (N, 3 world points) at steps (ps, ts)."""
    h = rig.head
    pan, tilt = h.pan_scale * ps + h.pan_offset, h.tilt_scale * ts + h.tilt_offset
    c, s = math.cos(pan), math.sin(pan)
    T5 = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    c, s = math.cos(tilt), math.sin(tilt)
    T4 = np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])
    T_cam_world = np.linalg.inv(T5 @ T4 @ rig.T_tilt_cam) @ rig.T_base_world
    rvec, _ = cv2.Rodrigues(T_cam_world[:3, :3])
    px, _ = cv2.projectPoints(np.asarray(object_points, float).reshape(-1, 1, 3), rvec, T_cam_world[:3, 3],
                              rig.camera.K, rig.camera.dist)
    return px.reshape(-1, 2)
