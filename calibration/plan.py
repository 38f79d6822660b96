"""Where a calibration run stops the head: station plans from joint ranges, and what makes one impossible.

A plan (MODEL.md, paper 3.2-3.3) has a reference station, pan-only stations at
its tilt, tilt-only stations at its pan (the step-to-angle fits), then stations
that move both axes (they fix the camera-to-tilt translation). Angles are
radians here; a plan is a list of whole (pan_steps, tilt_steps) pairs.

The solver (:mod:`calibration.solve`), the automated run
(``pantilt_service.core.runs.calibration_procedure``), the tests and the benchmark share these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import coverage
from .chain import ARRAY, Chain
from .coverage import GRID
from .errors import CalibrationError

#: Fewest stations on each single-axis sweep (with the shared reference): the step fit needs three.
MIN_AXIS_STATIONS = 3
#: Narrowest joint range per axis a plan may cover (camera-to-tilt is undetermined below it).
MIN_RANGE_DEG = 5.0
#: Fewest stations of a plan: 3 pan-only, 3 tilt-only and 3 mixed.
MIN_PLAN_STATIONS = 9
#: The default plan's size.
DEFAULT_STATIONS = 25
# Wide ranges keep T8's translation apart from the step scales (the weak spot of a head that only
# rotates): on the example PTU, +-40/+-30 deg gives a correlation of 0.12 where +-10/+-7 gives 0.89
# (bench/calibration_accuracy.py --plan-study).
DEFAULT_PAN_RANGE_DEG = (-40.0, 40.0)
DEFAULT_TILT_RANGE_DEG = (-30.0, 30.0)
DEFAULT_PAN_RANGE = tuple(math.radians(a) for a in DEFAULT_PAN_RANGE_DEG)
DEFAULT_TILT_RANGE = tuple(math.radians(a) for a in DEFAULT_TILT_RANGE_DEG)


def scales_from_nominal(nominal) -> tuple[float, float] | None:
    """(pan, tilt) radians per step from what a caller knows of the unit, None for nothing.

    ``nominal``: a ``drivers.unit.Resolution`` (``.pan``/``.tilt``), a model (``.pan_scale``/``.tilt_scale``),
    a dict with either pair of keys, or a (pan, tilt) pair.
    """
    if nominal is None:
        return None
    if isinstance(nominal, dict):
        return (float(nominal.get("pan_scale", nominal.get("pan"))),
                float(nominal.get("tilt_scale", nominal.get("tilt"))))
    if hasattr(nominal, "pan_scale"):
        return float(nominal.pan_scale), float(nominal.tilt_scale)
    if hasattr(nominal, "pan") and hasattr(nominal, "tilt"):
        return float(nominal.pan), float(nominal.tilt)
    p, t = nominal
    return float(p), float(t)


def reference_index(pan, tilt) -> int:
    """Index of the station that shares its tilt with the most stations plus its pan with the most.

    ``pan``, ``tilt`` : (N,) the stations' steps (or angles).
    """
    pan, tilt = np.asarray(pan), np.asarray(tilt)
    score = [np.sum(tilt == tilt[i]) + np.sum(pan == pan[i]) for i in range(len(pan))]
    return int(np.argmax(score))


def reference_station(pairs) -> tuple[int, int]:
    """The reference of a list of (pan_steps, tilt_steps): the station :func:`reference_index` picks."""
    pairs = list(pairs)
    return pairs[reference_index([p for p, _ in pairs], [t for _, t in pairs])]


def check_range(name: str, r, *, degrees: bool = False) -> tuple[float, float]:
    """A joint range (min, max), radians (or ``degrees``), as radians; CalibrationError saying why it can't
    calibrate (not two finite numbers, inverted, narrower than :data:`MIN_RANGE_DEG`)."""
    unit = " in degrees" if degrees else ""
    try:
        lo, hi = (float(v) for v in r)
    except (TypeError, ValueError):
        raise CalibrationError(f"the {name} range must be two numbers (min, max){unit}, not {r!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise CalibrationError(f"the {name} range must be finite, not {r!r}")
    dlo, dhi = (lo, hi) if degrees else (math.degrees(lo), math.degrees(hi))
    if hi < lo:
        raise CalibrationError(f"the {name} range ({dlo:g}, {dhi:g}) is inverted: give (min, max)")
    if dhi - dlo < MIN_RANGE_DEG - (0.0 if degrees else 1e-9):
        raise CalibrationError(f"the {name} range ({dlo:g}, {dhi:g}) deg spans {dhi - dlo:.2f} deg; calibration "
                               f"needs at least {MIN_RANGE_DEG:.0f} deg on each axis: widen the {name} range")
    return (math.radians(lo), math.radians(hi)) if degrees else (lo, hi)


def default_ranges(limits, scales, *, degrees: bool = False) -> tuple[tuple[float, float], tuple[float, float]]:
    """The default plan's (pan, tilt) ranges in radians (or ``degrees``), narrowed to what the unit's limits allow.

    ``limits``: ``.pan``/``.tilt`` (min, max) steps (``drivers.unit.Limits``); ``scales``: radians per
    step (anything :func:`scales_from_nominal` takes). Only defaults are narrowed: a range a caller
    gives is checked, never changed.
    """
    sp, st = scales_from_nominal(scales)
    defaults = (DEFAULT_PAN_RANGE_DEG, DEFAULT_TILT_RANGE_DEG) if degrees else (DEFAULT_PAN_RANGE, DEFAULT_TILT_RANGE)
    out = []
    for (lo, hi), (slo, shi), scale in zip(defaults, (limits.pan, limits.tilt), (sp, st)):
        step = math.degrees(scale) if degrees else scale
        out.append((max(lo, (slo + 1) * step), min(hi, (shi - 1) * step)))
    return out[0], out[1]


def _halton(i: int, base: int) -> float:
    f, r = 1.0, 0.0
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def layout(pan_range, tilt_range, stations: int):
    """The plan's joint angles: reference, pan sweep, tilt sweep and a Halton spread of mixed stations.

    Parameters
    ----------
    pan_range, tilt_range : (min, max) joint angles, radians
    stations : total number of stations (>= 9)

    Returns
    -------
    (reference, pan_only, tilt_only, mixed): the reference (0, 0) when 0 lies in both ranges (else the
    ranges' midpoints) and lists of (pan, tilt) radians; the sweeps share the reference's tilt / pan.
    """
    stations = int(stations)
    if stations < MIN_PLAN_STATIONS:
        raise CalibrationError(f"a plan needs at least {MIN_PLAN_STATIONS} stations (3 pan-only, 3 tilt-only, "
                               f"3 mixed), not {stations}")
    (p0, p1), (t0, t1) = sorted(map(float, pan_range)), sorted(map(float, tilt_range))
    ref_p = 0.0 if p0 <= 0.0 <= p1 else 0.5 * (p0 + p1)
    ref_t = 0.0 if t0 <= 0.0 <= t1 else 0.5 * (t0 + t1)
    n_axis = max(3, stations // 4)
    n_mix = stations - 1 - 2 * n_axis
    if n_mix < 2:
        n_axis, n_mix = 3, stations - 7
    pan_only = [(a, ref_t) for a in np.linspace(p0, p1, n_axis + 1) if a != ref_p][:n_axis]
    tilt_only = [(ref_p, b) for b in np.linspace(t0, t1, n_axis + 1) if b != ref_t][:n_axis]
    mixed = [(p0 + (p1 - p0) * _halton(k, 2), t0 + (t1 - t0) * _halton(k, 3)) for k in range(2, n_mix + 2)]
    return (ref_p, ref_t), pan_only, tilt_only, mixed


def plan_steps(pan_range, tilt_range, stations: int, pan_scale: float, tilt_scale: float):
    """A station plan in steps: pan only, then tilt only, then both (the :func:`layout`).

    Parameters
    ----------
    pan_range, tilt_range : (min, max) joint angles, radians
    stations : total number of stations (>= 9)
    pan_scale, tilt_scale : radians per step (nominal is fine)

    Returns
    -------
    list of (pan_steps, tilt_steps) int pairs, the reference first, then the pan-only stations
    (sharing its tilt), the tilt-only ones (sharing its pan) and the mixed ones, which fill the
    rectangle with a Halton sequence so they cover it evenly and deterministically.
    """
    ref, pan_only, tilt_only, mixed = layout(pan_range, tilt_range, stations)
    return [(int(round(a / pan_scale)), int(round(b / tilt_scale))) for a, b in [ref, *pan_only, *tilt_only, *mixed]]


def motion_problems(stations, reference, scales) -> list[str]:
    """What is missing for a calibration from these stations (empty when nothing).

    ``stations``: (pan_steps, tilt_steps) pairs; ``reference``: the pair the sweeps share;
    ``scales``: the unit's nominal radians per step (anything :func:`scales_from_nominal` takes), to check
    the ranges in degrees; None checks only the structure.
    """
    ref_p, ref_t = reference
    pan_only = sorted({p for p, t in stations if t == ref_t})
    tilt_only = sorted({t for p, t in stations if p == ref_p})
    mixed = [(p, t) for p, t in stations if p != ref_p and t != ref_t]
    problems = []
    scales = scales_from_nominal(scales)
    for name, values, k in (("pan", pan_only, 0), ("tilt", tilt_only, 1)):
        other = "tilt" if name == "pan" else "pan"
        if len(values) < MIN_AXIS_STATIONS:
            if len(values) <= 1:
                problems.append(f"the {name} axis never moves alone (no {name}-only stations at the reference "
                                f"{other} {reference[1 - k]} steps): add {name}-only stations, or give a {name} range")
            else:
                problems.append(f"only {len(values)} distinct {name} positions at the reference {other} "
                                f"(at least {MIN_AXIS_STATIONS} needed): add {name}-only stations")
        if scales is not None and len(values) >= 2:
            span = math.degrees((values[-1] - values[0]) * scales[k])
            if span < MIN_RANGE_DEG:
                problems.append(f"the {name} range is only {span:.2f} deg (at least {MIN_RANGE_DEG:.0f} deg needed): "
                                f"widen the {name} range")
    if not problems and not mixed:
        problems.append("no station moves both axes at once: add mixed stations (they fix the camera-to-tilt "
                        "translation)")
    return problems


# -- stations that put the board in every part of the image --------------------------------------
#
# The distortion is only fitted where the detections are (calibration/coverage.py); a Halton spread
# of stations that move both axes leaves the image corners to chance. Once the single-axis sweeps have
# been seen, their decoupled model (calibration.solve.decoupled_model) predicts where the board will be
# at any other station, and the stations that move both axes are chosen to put it in every cell of the
# coverage grid and as far as it goes into each image corner; the rest are spread as before.

#: The planner aims the detections this far toward each image corner (coverage.corner_reach; the
#: calibration warns below coverage.MIN_CORNER_REACH), or as far as the ranges let the board go.
REACH_GOAL = 0.95
#: A station the planner expects to see fewer board corners than this is no use to it (the run skips
#: stations below 12; the prediction is from a rough model).
MIN_PLAN_CORNERS = 16
#: Board points closer than this to the image border (px) are taken as not seen (a margin for the
#: model's error: a marker cut by the border loses its corners).
EDGE_MARGIN_PX = 3.0
#: Candidate stations: a grid over the ranges about this far apart (radians); around the best station
#: toward each image corner, one this many times finer.
CANDIDATE_SPACING = math.radians(1.0)
REFINE = 10


@lru_cache(maxsize=16)
def _board_points(board):
    """The board points whose view decides which corners the detector finds: (points (P, 3), the inner
    corners' count N (the first N points), needs (N, R) indices of the points each corner needs in view).

    A ChArUco corner is interpolated from the markers on the squares touching it: it needs itself and
    their corners. A chessboard is found whole or not at all: every corner needs every square's corner.
    """
    corners = board.corners_world()
    n = len(corners)
    if board.type == "chessboard":
        cols, rows = board.squares
        gx, gy = np.meshgrid(np.arange(cols + 1), np.arange(rows + 1))
        outline = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) * board.square_length
        return np.vstack([corners, outline]), n, np.tile(np.arange(n + len(outline)), (n, 1))
    markers = np.asarray(board.cv_board().getObjPoints(), dtype=float).reshape(-1, 4, 3)
    centres = markers.mean(axis=1)[:, :2]
    near = np.linalg.norm(corners[:, None, :2] - centres[None, :, :], axis=2) < 0.75 * board.square_length
    width = 1 + 4 * int(near.sum(axis=1).max())
    needs = np.empty((n, width), dtype=int)
    for i, row in enumerate(near):
        own = np.concatenate([[i], (n + 4 * np.flatnonzero(row)[:, None] + np.arange(4)).ravel()])
        needs[i] = np.pad(own, (0, width - len(own)), mode="edge")
    return np.vstack([corners, markers.reshape(-1, 3)]), n, needs


def _visible(model, board, pan_steps, tilt_steps, margin_px: float):
    """Which inner corners ``model`` expects found at each of K stations: (seen (K, N) bool, pixels (K, N, 2))."""
    points, n, needs = _board_points(board)
    c = Chain(model)
    xp = ARRAY
    X, Y, Z = c.base_from_world(points[:, 0], points[:, 1], points[:, 2])
    pan, tilt = c.angles(np.asarray(pan_steps, float)[:, None], np.asarray(tilt_steps, float)[:, None])
    P = c.cam(X, Y, Z, xp.cos(pan), xp.sin(pan), xp.cos(tilt), xp.sin(tilt))
    w, h = model.image_size
    with np.errstate(all="ignore"):
        (u, v), _ = c.project(P)
        ok = P[2] > 0
        r_max = model.distortion_limit
        if np.isfinite(r_max):     # past the fold the polynomial maps points back into the image: not seen
            ok &= np.hypot(P[0], P[1]) < r_max * P[2]
        ok &= (u >= margin_px) & (u <= w - 1 - margin_px) & (v >= margin_px) & (v <= h - 1 - margin_px)
    return ok[:, needs].all(axis=2), np.stack([u[:, :n], v[:, :n]], axis=2)


def predicted_detection(model, board, pan_steps, tilt_steps, margin_px: float = EDGE_MARGIN_PX):
    """The board corners ``model`` expects the detector to find at these steps: (ids (N,), pixels (N, 2)).

    A ChArUco corner counts when it and the markers of the squares touching it are in the image, whole
    (the detector interpolates it from them); a chessboard is found whole or not at all.
    """
    seen, px = _visible(model, board, [pan_steps], [tilt_steps], margin_px)
    ids = np.flatnonzero(seen[0])
    return ids, px[0, ids]


@dataclass
class CoveragePlan:
    """:func:`coverage_plan`'s stations and what they are expected to cover, with what was seen before."""

    stations: list            # (pan_steps, tilt_steps) of the stations that move both axes
    grid: np.ndarray          # (rows, cols) of coverage.GRID: 1 where a detection is expected
    reach: np.ndarray         # (4,) expected reach toward each image corner (coverage.CORNER_NAMES)
    unreachable: list         # (column, row) cells no station within the ranges puts the board in
    left_out: list            # (column, row) cells that more stations would have covered
    message: str              # why the plan can't cover the whole image ("" when it can)

    def as_dict(self) -> dict:
        return {"grid": self.grid.tolist(), "reach": [round(float(r), 3) for r in self.reach],
                "unreachable_cells": [list(c) for c in self.unreachable],
                "left_out_cells": [list(c) for c in self.left_out], "message": self.message}


class _Candidates:
    """Stations and what each is expected to add: cells (K, cells) bool, reach (K, 4), corners seen (K,)."""

    def __init__(self, model, board, steps, min_corners: int):
        steps = np.asarray(steps, dtype=int).reshape(-1, 2)
        seen, px = _visible(model, board, steps[:, 0], steps[:, 1], EDGE_MARGIN_PX)
        keep = seen.sum(axis=1) >= min_corners
        self.steps, seen, px = steps[keep], seen[keep], px[keep]
        self.count = seen.sum(axis=1)
        w, h = model.image_size
        gx, gy = GRID
        col = np.clip((px[..., 0] + 0.5) / w * gx, 0, gx - 1).astype(int)
        row = np.clip((px[..., 1] + 0.5) / h * gy, 0, gy - 1).astype(int)
        self.cells = np.zeros((len(self.steps), gx * gy), dtype=bool)
        k, i = np.nonzero(seen)
        self.cells[k, row[k, i] * gx + col[k, i]] = True
        # reach toward each image corner, as coverage.corner_reach measures it
        K = model.K
        y = (px[..., 1] - K[1, 2]) / K[1, 1]
        x = (px[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        r = np.hypot(x, y)
        ic = coverage.image_corners(model.image_size)
        cy = (ic[:, 1] - K[1, 2]) / K[1, 1]
        cx = (ic[:, 0] - K[0, 2] - K[0, 1] * cy) / K[0, 0]
        self.reach = np.zeros((len(self.steps), 4))
        for q in range(4):
            mine = seen & (np.sign(x) == np.sign(cx[q])) & (np.sign(y) == np.sign(cy[q]))
            self.reach[:, q] = np.where(mine, r, 0.0).max(axis=1, initial=0.0) / np.hypot(cx[q], cy[q])


def _cell_names(cells) -> str:
    gx, gy = GRID
    corner = {(0, 0): "top-left", (gx - 1, 0): "top-right", (0, gy - 1): "bottom-left",
              (gx - 1, gy - 1): "bottom-right"}
    return ", ".join(f"({c}, {r})" + (f" {corner[(c, r)]}" if (c, r) in corner else "") for c, r in cells)


def coverage_plan(model, board, pan_range, tilt_range, count: int, scales, *, seen=(),
                  min_corners: int = MIN_PLAN_CORNERS) -> CoveragePlan:
    """``count`` stations moving both axes, within the ranges, that complete the coverage of the image.

    Parameters
    ----------
    model : a HeadModel good enough to predict the board's projection (the sweeps' decoupled model)
    board : the BoardSpec
    pan_range, tilt_range : (min, max) joint angles, radians, as the plan was made with
    count : how many stations to plan
    scales : the unit's nominal radians per step (anything :func:`scales_from_nominal` takes): steps are
        computed through them, as the rest of the plan's were, so the stations stay inside its ranges
    seen : (M, 2) pixels already detected (the sweeps)
    min_corners : stations expected to see fewer corners are not chosen

    First the stations that reach furthest toward the image corners still short of :data:`REACH_GOAL`,
    then those that cover the most grid cells still empty, the rest a Halton spread (as :func:`layout`)
    of stations expected to see the board. What no station within the ranges can cover is named in
    ``message``.
    """
    sp, st = scales_from_nominal(scales)
    (p0, p1), (t0, t1) = sorted(map(float, pan_range)), sorted(map(float, tilt_range))
    (rp, rt), _, _, _ = layout(pan_range, tilt_range, MIN_PLAN_STATIONS)
    ref = (int(round(rp / sp)), int(round(rt / st)))
    lo, hi = (math.ceil(p0 / sp), math.ceil(t0 / st)), (math.floor(p1 / sp), math.floor(t1 / st))

    def mixed(a, b):
        """Steps (K, 2) of angles, clipped to the ranges, without the ones on the reference's axes."""
        s = np.stack([np.clip(np.round(np.ravel(a) / sp), lo[0], hi[0]),
                      np.clip(np.round(np.ravel(b) / st), lo[1], hi[1])], axis=1).astype(int)
        s = s[(s[:, 0] != ref[0]) & (s[:, 1] != ref[1])]
        return s[np.sort(np.unique(s, axis=0, return_index=True)[1])]

    a, b = np.meshgrid(np.linspace(p0, p1, int(math.ceil((p1 - p0) / CANDIDATE_SPACING)) + 1),
                       np.linspace(t0, t1, int(math.ceil((t1 - t0) / CANDIDATE_SPACING)) + 1), indexing="ij")
    cand = _Candidates(model, board, mixed(a, b), min_corners)
    seen = np.asarray(seen, dtype=float).reshape(-1, 2)
    covered = coverage.cells(model.image_size, seen).astype(bool).ravel()
    reach = coverage.corner_reach(model, seen)
    if len(cand.steps):   # toward each corner, finer around the station that gets nearest
        fine = np.linspace(-CANDIDATE_SPACING, CANDIDATE_SPACING, 2 * REFINE + 1)
        extra = []
        for q in range(4):
            ps, ts = cand.steps[int(np.argmax(cand.reach[:, q]))]
            da, db = np.meshgrid(ps * sp + fine, ts * st + fine, indexing="ij")
            extra.append(mixed(da, db))
        more = _Candidates(model, board, np.vstack(extra), min_corners)
        known = {tuple(s) for s in cand.steps}
        new = np.array([tuple(s) not in known for s in more.steps], dtype=bool)
        for name in ("steps", "count", "cells", "reach"):
            setattr(cand, name, np.concatenate([getattr(cand, name), getattr(more, name)[new]]))
    possible = covered | (cand.cells.any(axis=0) if len(cand.steps) else False)
    best_reach = cand.reach.max(axis=0) if len(cand.steps) else np.zeros(4)
    achievable = np.maximum(best_reach, reach)
    # toward a corner that no station reaches REACH_GOAL in, as far as the best one goes
    goal = np.minimum(REACH_GOAL, achievable) - 1e-9

    chosen: list = []
    free = np.ones(len(cand.steps), dtype=bool)
    while len(chosen) < count and free.any():
        reach_gain = ((cand.reach >= goal) & (reach < goal)).sum(axis=1)
        cell_gain = (cand.cells & ~covered).sum(axis=1)
        score = np.where(free, (reach_gain * 10_000 + cell_gain) * 10_000 + np.minimum(cand.count, 9_999), -1)
        k = int(np.argmax(score))
        if reach_gain[k] == 0 and cell_gain[k] == 0:
            break
        chosen.append(tuple(int(v) for v in cand.steps[k]))
        free[k] = False
        covered |= cand.cells[k]
        reach = np.maximum(reach, cand.reach[k])

    # the rest spread evenly, as the range plan does, where the board is expected to be seen
    n_spare = count - len(chosen)
    if n_spare > 0:
        ks = np.arange(2, 2 + 20 * n_spare + 20)
        halton = mixed(p0 + (p1 - p0) * np.array([_halton(int(k), 2) for k in ks]),
                       t0 + (t1 - t0) * np.array([_halton(int(k), 3) for k in ks]))
        looked = _Candidates(model, board, halton, min_corners)
        spare = [s for s in map(tuple, looked.steps.tolist()) if s not in chosen][:n_spare]
        spare += [s for s in map(tuple, halton.tolist()) if s not in chosen and s not in spare][:n_spare - len(spare)]
        chosen += spare

    gx, gy = GRID
    cells = [(i % gx, i // gx) for i in range(gx * gy)]
    unreachable = [c for i, c in enumerate(cells) if not covered[i] and not possible[i]]
    left_out = [c for i, c in enumerate(cells) if not covered[i] and possible[i]]
    ranges = (f"the pan {math.degrees(p0):g}..{math.degrees(p1):g} deg and tilt {math.degrees(t0):g}.."
              f"{math.degrees(t1):g} deg ranges")
    problems = []
    if unreachable:
        problems.append(f"{ranges} can't put the board in image cells {_cell_names(unreachable)} (column, row of "
                        "the 8 x 6 coverage grid): the distortion there will be extrapolated; widen the ranges or "
                        "move the board")
    if left_out:
        problems.append(f"{count} stations moving both axes are too few to put the board in image cells "
                        f"{_cell_names(left_out)}: add stations")
    want = coverage.MIN_CORNER_REACH
    short = [(name, x) for name, x in zip(coverage.CORNER_NAMES, reach) if x < want]
    if np.any(achievable < want):
        problems.append(f"within {ranges} the board's corners can be seen only {coverage.reach_phrase(short)} "
                        f"(the calibration wants {want:.0%} toward each)")
    elif short:
        problems.append(f"{count} stations moving both axes are too few to see the board's corners more than "
                        f"{coverage.reach_phrase(short)} (the calibration wants {want:.0%} toward each): add stations")
    return CoveragePlan(chosen[:count], covered.reshape(gy, gx).astype(int), reach, unreachable, left_out,
                        "; ".join(problems))
