"""Which part of the image the calibration's detections covered, and where the distortion model holds.

The distortion polynomial (k1, k2[, p1, p2, k3]) is fitted to the corners the stations saw; beyond the
farthest of them it is extrapolated, and past :func:`calibration.model.distortion_limit` it is not
even monotonic (it folds far off-axis points back into the image). The calibration result carries
this record as ``coverage`` (spec section 4 allows extra fields) and its model check says when the
image corners, where pointing targets may be asked for, lie outside it.
"""

from __future__ import annotations

import numpy as np

from .model import HeadModel, distorted_radius

#: Coverage grid over the image (columns, rows).
GRID = (8, 6)
#: The detections should reach this fraction of the distance from the principal point to the
#: farthest image corner; short of it, the distortion at the image's edge is extrapolated.
MIN_RADIUS_FRACTION = 0.9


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
    fraction of the farthest image corner's; ``grid`` marks the cells (rows top to bottom) with a detection.
    """
    w, h = model.image_size
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    r = np.hypot(*_normalised(model, px).T)
    rc = np.hypot(*_normalised(model, image_corners(model.image_size)).T)
    r_cov, r_img = float(r.max()) if len(r) else 0.0, float(rc.max())
    gx, gy = GRID
    cells = np.zeros((gy, gx), dtype=int)
    if len(px):
        i = np.clip((px[:, 0] + 0.5) / w * gx, 0, gx - 1).astype(int)
        j = np.clip((px[:, 1] + 0.5) / h * gy, 0, gy - 1).astype(int)
        cells[j, i] = 1
    r_lim = model.distortion_limit
    rd_lim = float(distorted_radius(r_lim, model.dist)) if np.isfinite(r_lim) else None
    monotonic = rd_lim is None or rd_lim > r_img
    fraction = r_cov / r_img if r_img > 0 else 0.0
    corners = {"top-left": cells[0, 0], "top-right": cells[0, -1], "bottom-left": cells[-1, 0],
               "bottom-right": cells[-1, -1]}
    missing = [k for k, v in corners.items() if not v]
    ok = bool(monotonic and fraction >= MIN_RADIUS_FRACTION)
    f = min(model.K[0, 0], model.K[1, 1])
    if not monotonic:
        message = (f"the fitted distortion {np.round(model.dist, 5).tolist()} stops increasing "
                   f"{rd_lim * f:.0f} px from the principal point, inside the image (its corners are {r_img * f:.0f} px "
                   "out): the model is invalid there and pixels beyond it are refused; recalibrate with stations that "
                   "put the board in the image corners")
    elif not ok:
        message = (f"the detections reach {fraction:.0%} of the way from the principal point to the image corners "
                   f"({r_cov * f:.0f} of {r_img * f:.0f} px){'; no corner seen in the ' + ', '.join(missing) + (' cells' if len(missing) > 1 else ' cell') if missing else ''}"
                   ": the distortion beyond is extrapolated, so pointing at targets there may be off by more than the "
                   "RMS says; add stations that put the board in the image corners")
    else:
        message = (f"the detections reach {fraction:.0%} of the way to the image corners ({r_cov * f:.0f} of "
                   f"{r_img * f:.0f} px) and the distortion is monotonic over the image")
    return {"max_radius_norm": r_cov, "image_radius_norm": r_img, "radius_fraction": float(fraction),
            "max_radius_px": float(r_cov * f), "image_radius_px": float(r_img * f),
            "grid": cells.tolist(), "grid_fraction": float(cells.mean()), "corners_missing": missing,
            "distortion_limit_norm": None if not np.isfinite(r_lim) else float(r_lim),
            "distortion_limit_radius_norm": rd_lim, "distortion_monotonic_in_image": bool(monotonic),
            "ok": ok, "message": message}
