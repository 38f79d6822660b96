"""Synthetic stations: the board's corners projected through a known head model, with pixel noise.

For tests and benchmarks that need detections whose truth is known, without rendering images
(``drivers.sim.camera`` renders them, for tests of the detector and the whole run).
"""

from __future__ import annotations

import numpy as np

from .board import BoardSpec, Detection
from .plan import predicted_detection
from .solve import Station


def simulate_stations(model, board: BoardSpec, steps, *, noise_px: float = 0.2, rng=None,
                      margin_px: float = 3.0, min_corners: int = 0, whole_markers: bool = False):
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
    whole_markers : a corner is "detected" only where the detector would find it (the markers beside it
        whole in the image, :func:`calibration.plan.predicted_detection`), not anywhere ``margin_px`` inside

    Returns
    -------
    list of :class:`calibration.solve.Station`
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
        if whole_markers:
            ok &= np.isin(ids, predicted_detection(model, board, ps, ts, margin_px=0.0)[0])
        if ok.sum() < min_corners:
            continue
        noisy = px[ok] + rng.normal(scale=noise_px, size=(ok.sum(), 2))
        out.append(Station(int(ps), int(ts), Detection(ids=ids[ok], object_points=corners[ok].copy(), pixels=noisy)))
    return out
