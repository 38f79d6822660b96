"""The whole calibration: detections at stations in, the result dict (spec section 4) out.

Pipeline (MODEL.md): intrinsics (unless given) -> camera pose T1 per station ->
step-to-angle per axis from the pan-only and tilt-only stations (paper 3.2) ->
T8 by the paper's Tsai-Lenz (3.3) -> T6 averaged over stations -> joint
refinement of everything (the paper's discussion), with the extended axis model
when the data can tell it from the paper's.

Also here, because tests, the benchmark and the automated run share them: a
default station plan (:func:`plan_steps`) and synthetic detections through a
known model (:func:`simulate_stations`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .board import BoardSpec
from .errors import CalibrationError

try:  # H4's detector record; the fields are the contract, so a stand-in is equivalent
    from .board import Detection  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - until calibration.board.Detection lands
    @dataclass
    class Detection:  # type: ignore[no-redef]
        ids: np.ndarray            # (N,) corner ids, id = row * (cols - 1) + col
        object_points: np.ndarray  # (N, 3) world (board) frame, metres
        pixels: np.ndarray         # (N, 2)


@dataclass
class Station:
    """One stop of the head: the unit's step counts and what the camera saw there."""

    pan_steps: int
    tilt_steps: int
    detection: Any   # ids (N,), object_points (N, 3), pixels (N, 2)


# -- the default plan ---------------------------------------------------------------------

def _halton(i: int, base: int) -> float:
    f, r = 1.0, 0.0
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def plan_steps(pan_range, tilt_range, stations: int, pan_scale: float, tilt_scale: float):
    """A station plan: pan only, then tilt only, then both (MODEL.md, paper 3.2-3.3).

    Parameters
    ----------
    pan_range, tilt_range : (min, max) joint angles, radians
    stations : total number of stations (>= 9)
    pan_scale, tilt_scale : radians per step (nominal is fine)

    Returns
    -------
    list of (pan_steps, tilt_steps) int pairs; the first is the reference (0, 0) when
    0 lies in both ranges (else the ranges' midpoints), the pan-only stations share
    its tilt and the tilt-only ones its pan; the mixed stations fill the rectangle
    with a Halton sequence so they cover it evenly and deterministically.
    """
    stations = int(stations)
    if stations < 9:
        raise CalibrationError(f"a plan needs at least 9 stations (3 pan-only, 3 tilt-only, 3 mixed), not {stations}")
    (p0, p1), (t0, t1) = sorted(map(float, pan_range)), sorted(map(float, tilt_range))
    ref_p = 0.0 if p0 <= 0.0 <= p1 else 0.5 * (p0 + p1)
    ref_t = 0.0 if t0 <= 0.0 <= t1 else 0.5 * (t0 + t1)
    n_axis = max(3, stations // 4)
    n_mix = stations - 1 - 2 * n_axis
    if n_mix < 2:
        n_axis, n_mix = 3, stations - 7
    out = [(ref_p, ref_t)]
    out += [(a, ref_t) for a in np.linspace(p0, p1, n_axis + 1) if a != ref_p][:n_axis]
    out += [(ref_p, b) for b in np.linspace(t0, t1, n_axis + 1) if b != ref_t][:n_axis]
    out += [(p0 + (p1 - p0) * _halton(k, 2), t0 + (t1 - t0) * _halton(k, 3)) for k in range(2, n_mix + 2)]
    steps = [(int(round(a / pan_scale)), int(round(b / tilt_scale))) for a, b in out]
    return steps


# -- synthetic detections (tests, benchmark) ----------------------------------------------

def simulate_stations(model, board: BoardSpec, steps, *, noise_px: float = 0.2, rng=None,
                      margin_px: float = 3.0, min_corners: int = 0):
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

    Returns
    -------
    list of :class:`Station`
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
        if ok.sum() < min_corners:
            continue
        noisy = px[ok] + rng.normal(scale=noise_px, size=(ok.sum(), 2))
        out.append(Station(int(ps), int(ts), Detection(ids=ids[ok], object_points=corners[ok].copy(), pixels=noisy)))
    return out
