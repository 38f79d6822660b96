"""Which part of the image the calibration's detections covered, and where the distortion model holds.

The distortion polynomial (k1, k2[, p1, p2, k3]) is fitted to the corners the stations saw; beyond the
farthest of them it is extrapolated, and past :func:`calibration.model.distortion_limit` it is not
even monotonic (it folds far off-axis points back into the image). The calibration result carries
this record as ``coverage`` (spec section 4 allows extra fields) and its model check says when an
image corner, where pointing targets may be asked for, lies outside it.
"""

from __future__ import annotations

import numpy as np

from .model import HeadModel, distorted_radius

#: Coverage grid over the image (columns, rows).
GRID = (8, 6)
#: The detections should reach this fraction of the way from the principal point toward each image
#: corner (:func:`corner_reach`); short of it, the distortion there is extrapolated. Not all the way: a
#: ChArUco corner is found only with the markers beside it whole in the image, about a square in from
#: the border, and the squares look largest in the image corners: on the example rig (a 14 x 10 board of
#: 0.1 m squares at 2 m, f = 1100 px) no station gets a corner beyond 0.895 of the way (predicted by
#: calibration.plan, and what the detector finds on rendered images).
MIN_CORNER_REACH = 0.85


def _normalised(model: HeadModel, pixels) -> np.ndarray:
    """Distorted normalised coordinates (N, 2) of pixels: K^-1 without undistorting."""
    K = model.K
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    y = (px[:, 1] - K[1, 2]) / K[1, 1]
    x = (px[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], axis=1)


def image_corners(image_size) -> np.ndarray:
    w, h = image_size
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])


def cells(image_size, pixels) -> np.ndarray:
    """Which cells of the coverage grid (rows top to bottom, :data:`GRID` = (columns, rows)) hold a pixel:
    (rows, columns) int, 1 where some pixel (N, 2) falls."""
    w, h = image_size
    gx, gy = GRID
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    out = np.zeros((gy, gx), dtype=int)
    if len(px):
        i = np.clip((px[:, 0] + 0.5) / w * gx, 0, gx - 1).astype(int)
        j = np.clip((px[:, 1] + 0.5) / h * gy, 0, gy - 1).astype(int)
        out[j, i] = 1
    return out


#: The image corners in the order of :func:`image_corners` and :func:`corner_reach`.
CORNER_NAMES = ("top-left", "top-right", "bottom-left", "bottom-right")


def corner_reach(model: HeadModel, pixels) -> np.ndarray:
    """How far toward each image corner (:data:`CORNER_NAMES`) the pixels (N, 2) reach: (4,), the largest
    distance from the principal point of a pixel in that corner's quadrant as a fraction of the corner's own
    (distorted normalised, as :func:`coverage` measures); 0 for a quadrant without pixels."""
    xy = _normalised(model, pixels)
    corners = _normalised(model, image_corners(model.image_size))
    r, rc = np.hypot(*xy.T), np.hypot(*corners.T)
    out = np.zeros(4)
    for k, (cx, cy) in enumerate(corners):
        mine = (np.sign(xy[:, 0]) == np.sign(cx)) & (np.sign(xy[:, 1]) == np.sign(cy))
        if mine.any():
            out[k] = float(r[mine].max() / rc[k])
    return out


def reach_phrase(reaches) -> str:
    """``[(corner name, fraction), ...]`` in words: "82% of the way from the principal point toward the
    top-right image corner, 80% toward the bottom-left one"."""
    return ", ".join(f"{x:.0%} of the way from the principal point toward the {name} image corner" if k == 0
                     else f"{x:.0%} toward the {name} one" for k, (name, x) in enumerate(reaches))


def valid_radius_px(model: HeadModel) -> float:
    """Distance (px, along the smaller focal length) from the principal point where the model stops
    being monotonic, inf when it never does."""
    r_max = model.distortion_limit
    if not np.isfinite(r_max):
        return float("inf")
    return float(distorted_radius(r_max, model.dist) * min(model.K[0, 0], model.K[1, 1]))


def coverage(model: HeadModel, pixels) -> dict:
    """The record of what the detections ``pixels`` (N, 2) covered of ``model``'s image.

    Radii are from the principal point, in distorted normalised units (pixel / focal length) and as a
    fraction of the farthest image corner's; ``corner_reach`` is how far toward each image corner the
    detections went; ``grid`` marks the cells (rows top to bottom) with a detection. ``ok`` when every
    corner's reach is at least :data:`MIN_CORNER_REACH` and the distortion is monotonic over the image.
    """
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    r = np.hypot(*_normalised(model, px).T)
    rc = np.hypot(*_normalised(model, image_corners(model.image_size)).T)
    r_cov, r_img = float(r.max()) if len(r) else 0.0, float(rc.max())
    grid = cells(model.image_size, px)
    reach = corner_reach(model, px)
    r_lim = model.distortion_limit
    rd_lim = float(distorted_radius(r_lim, model.dist)) if np.isfinite(r_lim) else None
    monotonic = rd_lim is None or rd_lim > r_img
    fraction = r_cov / r_img if r_img > 0 else 0.0
    corners = dict(zip(CORNER_NAMES, (grid[0, 0], grid[0, -1], grid[-1, 0], grid[-1, -1])))
    missing = [k for k, v in corners.items() if not v]
    short = [(name, float(x)) for name, x in zip(CORNER_NAMES, reach) if x < MIN_CORNER_REACH]
    ok = bool(monotonic and not short)
    f = min(model.K[0, 0], model.K[1, 1])
    if not monotonic:
        message = (f"the fitted distortion {np.round(model.dist, 5).tolist()} stops increasing "
                   f"{rd_lim * f:.0f} px from the principal point, inside the image (its corners are {r_img * f:.0f} px "
                   "out): the model is invalid there and pixels beyond it are refused; recalibrate with stations that "
                   "put the board in the image corners")
    elif not ok:
        cells_note = ("; no corner seen in the " + ", ".join(missing) + (" cells" if len(missing) > 1 else " cell")
                      if missing else "")
        message = (f"the detections reach only {reach_phrase(short)} (at least {MIN_CORNER_REACH:.0%} toward each "
                   f"is wanted; farthest {r_cov * f:.0f} of {r_img * f:.0f} px){cells_note}: the distortion beyond is "
                   "extrapolated, so pointing at targets there may be off by more than the RMS says; add stations "
                   "that put the board in the image corners")
    else:
        message = (f"the detections reach {reach.min():.0%} to {reach.max():.0%} of the way toward the image corners "
                   f"({r_cov * f:.0f} of {r_img * f:.0f} px at most) and the distortion is monotonic over the image")
    return {"max_radius_norm": r_cov, "image_radius_norm": r_img, "radius_fraction": float(fraction),
            "max_radius_px": float(r_cov * f), "image_radius_px": float(r_img * f),
            "corner_reach": {name: float(x) for name, x in zip(CORNER_NAMES, reach)},
            "grid": grid.tolist(), "grid_fraction": float(grid.mean()), "corners_missing": missing,
            "distortion_limit_norm": None if not np.isfinite(r_lim) else float(r_lim),
            "distortion_limit_radius_norm": rd_lim, "distortion_monotonic_in_image": bool(monotonic),
            "ok": ok, "message": message}
