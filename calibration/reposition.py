"""Target repositioning (paper section 4): which (pan, tilt) puts a world point on a pixel.

Solves eq. 23-24, ``min |p - pixel(pan, tilt)|^2``, with the full head model
(T8's translation, distortion, both step maps, the extended tilt axis of
MODEL.md), then rounds to whole steps.

How:

1. Closed-form start (:meth:`calibration.chain.Chain.starts`): two branches,
   "pan + pi with the tilt mirrored", exact for the paper's ideal axes.
2. Gauss-Newton on the 2x2 system with the analytic Jacobian
   (:func:`pixel_jacobian`), from both starts;
   ``scipy.optimize.least_squares`` only for the few that do not converge.
3. Each converged branch is repeated every 2 pi on each axis; those outside
   the hard (then soft) limits are dropped, the nearest to the current
   position wins (distance: the larger of the two joint angle changes, which
   is what the move takes when both axes run at once; ties by the sum).
4. Rounding: of the four neighbouring step pairs (floor/ceil on each axis),
   the one whose predicted pixel is nearest the target.

One solver does it for one target (:func:`solve`, on Python floats: no numpy
call overhead) and for N at once (:func:`solve_batch`, on numpy arrays): the
same code, given :data:`calibration.chain.SCALAR` or :data:`~calibration.chain.ARRAY`.

Radians and metres throughout; limits in the unit's steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .chain import ARRAY, SCALAR, Chain, outside_image_message, pixel_jacobian  # noqa: F401 - the solver's Jacobian
from .errors import PointingError
from .model import HeadModel
from .sight import center_target, ray_world_at  # noqa: F401 - pointing's other half, for callers of this module

#: GN stops when the pixel residual is below this (px): far below any step quantisation.
TOL_PX = 1e-7
#: A branch whose best pixel error is larger than this (px) does not reach the target.
REACH_TOL_PX = 1e-3
MAX_GN_ITER = 12
#: Points nearer the optical centre than this (m) can't be imaged at all.
MIN_DISTANCE = 1e-3
_WRAPS = (-2, -1, 0, 1, 2)     # 2 pi copies considered on each axis
_EPS_STEPS = 1e-9


@dataclass
class Solution:
    """A pose that brings a world point to a pixel, rounded to whole steps.

    ``pan``/``tilt`` are the joint angles (radians) of the rounded steps;
    ``predicted_pixel`` is where the model says the point will be seen there,
    ``error_px`` its distance from the target. ``branch`` is "upright"
    (cos tilt >= 0) or "flipped" (the pan + pi, tilt-mirrored solution).
    ``exact_steps`` are the unrounded (pan, tilt) steps of the continuous optimum.
    """

    pan_steps: int
    tilt_steps: int
    pan: float
    tilt: float
    predicted_pixel: np.ndarray
    error_px: float
    branch: str
    exact_steps: tuple[float, float] = (math.nan, math.nan)
    target_pixel: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    #: the target pixel is farther from the principal point than the calibration's detections reached
    #: (the model's ``extra["coverage"]``): its distortion there is extrapolated
    outside_coverage: bool = False

    def as_dict(self) -> dict:
        return {"pan_steps": int(self.pan_steps), "tilt_steps": int(self.tilt_steps),
                "pan": float(self.pan), "tilt": float(self.tilt),
                "predicted_pixel": [float(x) for x in self.predicted_pixel],
                "error_px": float(self.error_px), "branch": self.branch,
                "target_pixel": [float(x) for x in self.target_pixel],
                "outside_coverage": bool(self.outside_coverage)}


@dataclass
class BatchSolution:
    """:func:`solve_batch`'s answer: arrays over N targets.

    ``ok[i]`` is False where target i has no solution; ``reasons[i]`` then says why
    (and the numeric fields are NaN / 0 there).
    """

    pan_steps: np.ndarray        # (N,) int64
    tilt_steps: np.ndarray       # (N,) int64
    pan: np.ndarray              # (N,) radians
    tilt: np.ndarray
    predicted_pixel: np.ndarray  # (N, 2)
    error_px: np.ndarray         # (N,)
    branch: np.ndarray           # (N,) str
    exact_steps: np.ndarray      # (N, 2) float
    target_pixel: np.ndarray     # (N, 2)
    ok: np.ndarray               # (N,) bool
    reasons: list
    outside_coverage: np.ndarray | None = None   # (N,) bool, see Solution.outside_coverage

    def __len__(self) -> int:
        return len(self.ok)

    def solution(self, i: int) -> Solution:
        """Target i as a :class:`Solution`; :class:`PointingError` with its reason when it has none."""
        if not self.ok[i]:
            raise PointingError(self.reasons[i])
        return Solution(int(self.pan_steps[i]), int(self.tilt_steps[i]), float(self.pan[i]), float(self.tilt[i]),
                        self.predicted_pixel[i].copy(), float(self.error_px[i]), str(self.branch[i]),
                        (float(self.exact_steps[i, 0]), float(self.exact_steps[i, 1])),
                        self.target_pixel[i].copy(),
                        bool(self.outside_coverage[i]) if self.outside_coverage is not None else False)


# -- limits and messages ------------------------------------------------------------------

def _limit_pairs(limits, what: str):
    """((pan_lo, pan_hi), (tilt_lo, tilt_hi)) in steps from a Limits-like object or pair of pairs; None stays."""
    if limits is None:
        return None
    if hasattr(limits, "pan") and hasattr(limits, "tilt"):
        pan, tilt = limits.pan, limits.tilt
    else:
        try:
            pan, tilt = limits
        except (TypeError, ValueError):
            raise PointingError(f"{what} must be ((pan_min, pan_max), (tilt_min, tilt_max)) in steps, "
                                f"not {limits!r}") from None
    out = []
    for name, pair in (("pan", pan), ("tilt", tilt)):
        if pair is None:
            out.append((-math.inf, math.inf))
            continue
        try:
            lo, hi = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise PointingError(f"{what}: {name} limits must be (min, max) steps, not {pair!r}") from None
        if not lo <= hi:
            raise PointingError(f"{what}: {name} limits {pair!r} are inverted (min > max)")
        out.append((lo, hi))
    return tuple(out)


def _within(s, pair):
    """Steps ``s`` (float or array) inside (lo, hi); everywhere when ``pair`` is None."""
    return True if pair is None else (s >= pair[0] - _EPS_STEPS) & (s <= pair[1] + _EPS_STEPS)


def _msg_unreachable(u, v, miss_a, miss_b):
    miss = min(m if math.isfinite(m) else math.inf for m in (miss_a, miss_b))
    return (f"no pose puts the point on pixel ({u:.1f}, {v:.1f}): the ray of that pixel can't be turned "
            f"onto it (best miss {miss:.1f} px)")


def _msg_limits(kind, pairs, pan_a, tilt_a, reached_a, pan_b, tilt_b, reached_b):
    need = "; ".join(f"pan {math.degrees(_wrap(p)):.2f} deg, tilt {math.degrees(_wrap(t)):.2f} deg"
                     for p, t, r in ((pan_a, tilt_a, reached_a), (pan_b, tilt_b, reached_b)) if r)
    return (f"no solution branch is within the {kind} (pan steps [{pairs[0][0]:g}, {pairs[0][1]:g}], "
            f"tilt steps [{pairs[1][0]:g}, {pairs[1][1]:g}]); the point needs {need}")


def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class _Raise:
    """One target's failures: the first raises :class:`PointingError` with its reason."""

    bad = False

    def __call__(self, mask, message, *args):
        if mask:
            raise PointingError(message(*args))


class _Collect:
    """N targets' failures: each target keeps the reason it failed first; ``bad`` (N,) marks them."""

    def __init__(self, n: int):
        self.bad = np.zeros(n, dtype=bool)
        self.reasons: list = [None] * n

    def __call__(self, mask, message, *args):
        for i in np.nonzero(mask & ~self.bad)[0]:
            self.reasons[i] = message(*(a[i] for a in args))
        self.bad |= mask


# -- the solver: one code for one target (floats) and for N (arrays) ---------------------------

def _gauss_newton(c: Chain, X, Y, Z, tu, tv, pan, tilt, xp):
    """GN from one start per target: (pan, tilt, miss_px, z, converged).

    A target leaves the iteration when it converges or a step makes no progress (the fallback then
    takes over).
    """
    (u, v), (jp, jt), z = c.pixel_jac(X, Y, Z, pan, tilt, xp)
    ru, rv = tu - u, tv - v
    err = xp.hypot(ru, rv)
    active = xp.isfinite(err) & (err > TOL_PX)
    for _ in range(MAX_GN_ITER):
        if not xp.any(active):
            break
        det = jp[0] * jt[1] - jt[0] * jp[1]
        ok = abs(det) > 1e-12
        det = xp.where(ok, det, 1.0)
        dpan = (jt[1] * ru - jt[0] * rv) / det
        dtilt = (-jp[1] * ru + jp[0] * rv) / det
        # a step of more than ~30 degrees is no longer in the linear range: shorten it
        n = xp.maximum(xp.hypot(dpan, dtilt) / 0.5, 1.0)
        npan, ntilt = pan + dpan / n, tilt + dtilt / n
        (u2, v2), (jp2, jt2), z2 = c.pixel_jac(X, Y, Z, npan, ntilt, xp)
        ru2, rv2 = tu - u2, tv - v2
        e2 = xp.hypot(ru2, rv2)
        better = active & ok & (e2 < err)
        pan, tilt, z, err, ru, rv, jp0, jp1, jt0, jt1 = xp.pick(
            better, (npan, ntilt, z2, e2, ru2, rv2, jp2[0], jp2[1], jt2[0], jt2[1]),
            (pan, tilt, z, err, ru, rv, jp[0], jp[1], jt[0], jt[1]))
        jp, jt = (jp0, jp1), (jt0, jt1)
        active = better & (err > TOL_PX)
    return pan, tilt, err, z, xp.isfinite(err) & (err <= TOL_PX)


def _least_squares_fallback(c: Chain, X, Y, Z, tu, tv, pan, tilt):
    """One target by scipy's trust-region solver (for the few GN could not finish)."""
    xp = SCALAR

    def fun(x):
        try:
            (u, v), _ = c.pixel(X, Y, Z, x[0], x[1], xp)
        except ZeroDivisionError:
            return np.array([1e6, 1e6])
        return np.array([u - tu, v - tv])

    def jac(x):
        try:
            _, (jp, jt), _ = c.pixel_jac(X, Y, Z, x[0], x[1], xp)
        except ZeroDivisionError:
            return np.zeros((2, 2))
        return np.array([[jp[0], jt[0]], [jp[1], jt[1]]])

    with np.errstate(all="ignore"):
        sol = least_squares(fun, np.array([pan, tilt]), jac=jac, method="trf", xtol=1e-15, ftol=1e-15,
                            gtol=1e-15, max_nfev=200)
    p, t = float(sol.x[0]), float(sol.x[1])
    try:
        (u, v), z = c.pixel(X, Y, Z, p, t, xp)
    except ZeroDivisionError:
        return p, t, math.inf, 0.0
    return p, t, math.hypot(u - tu, v - tv), z


def _branches(c: Chain, X, Y, Z, tu, tv, ray, bad, xp):
    """Both branches' continuous optima: ((pan, tilt, miss_px, z), (pan, tilt, miss_px, z))."""
    out = []
    for pan0, tilt0 in c.starts(X, Y, Z, *ray, xp):
        try:
            pan, tilt, err, z, conv = _gauss_newton(c, X, Y, Z, tu, tv, pan0, tilt0, xp)
        except ZeroDivisionError:      # floats only: a pose with the point in the camera's plane
            pan, tilt, err, z, conv = pan0, tilt0, math.inf, 0.0, False
        for i in xp.indices(xp.not_(conv | bad)):
            p, t, e, zz = _least_squares_fallback(c, xp.at(X, i), xp.at(Y, i), xp.at(Z, i), xp.at(tu, i),
                                                  xp.at(tv, i), xp.at(pan, i), xp.at(tilt, i))
            pan, tilt, err, z = xp.put(pan, i, p), xp.put(tilt, i, t), xp.put(err, i, e), xp.put(z, i, zz)
        out.append((pan, tilt, err, z))
    return out


def _nearest_copy(a0, cur, scale, offset, hard, soft, free, xp):
    """Of the 2 pi copies of joint angle ``a0`` (the copy nearest ``cur``), the nearest to ``cur`` in the limits.

    Limits are per axis, and the move's cost grows with each axis's change, so each axis picks its own
    copy. Returns (some copy is within the hard limits, and the distance (inf for none), angle and steps of
    the nearest within the hard and soft limits). ``free``: no limits at all, so only the nearest copy
    (within pi) counts.
    """
    h_lo, h_hi = (-math.inf, math.inf) if hard is None else (hard[0] - _EPS_STEPS, hard[1] + _EPS_STEPS)
    s_lo, s_hi = (-math.inf, math.inf) if soft is None else (soft[0] - _EPS_STEPS, soft[1] + _EPS_STEPS)
    any_hard, best = False, (math.inf, 0.0, 0.0)
    for k in _WRAPS:
        a = a0 + 2.0 * math.pi * k
        s = (a - offset) / scale
        d = abs(a - cur)
        in_hard = (d <= math.pi + 1e-12) if free else (s >= h_lo) & (s <= h_hi)
        any_hard = any_hard | in_hard
        best = xp.pick(in_hard & (s >= s_lo) & (s <= s_hi) & (d < best[0]), (d, a, s), best)
    return (any_hard, *best)


def _select(c: Chain, branches, reached, cur_pan, cur_tilt, hard, soft, xp):
    """The nearest 2 pi copy of a reached branch within the limits with the point in front of the camera.

    Returns (any_hard, any_soft, any_front, (tilt, pan_steps, tilt_steps) of the pick).
    """
    free = hard is None and soft is None
    any_hard = any_soft = any_front = False
    best_cost, bt, bsp, bst = math.inf, 0.0, 0.0, 0.0
    for (pan, tilt, _, z), ok in zip(branches, reached):
        hp, dp, _, sp = _nearest_copy(cur_pan + _wrap(pan - cur_pan), cur_pan, c.pan_scale, c.pan_offset,
                                      None if hard is None else hard[0], None if soft is None else soft[0], free, xp)
        ht, dt, at, st = _nearest_copy(cur_tilt + _wrap(tilt - cur_tilt), cur_tilt, c.tilt_scale, c.tilt_offset,
                                       None if hard is None else hard[1], None if soft is None else soft[1], free, xp)
        in_hard = ok & hp & ht
        in_soft = in_hard & (dp < math.inf) & (dt < math.inf)
        front = in_soft & (z > 0)
        any_hard, any_soft, any_front = any_hard | in_hard, any_soft | in_soft, any_front | front
        cost = xp.where(front, xp.maximum(dp, dt) + 1e-6 * (dp + dt), math.inf)
        best_cost, bt, bsp, bst = xp.pick(cost < best_cost, (cost, at, sp, st), (best_cost, bt, bsp, bst))
    return any_hard, any_soft, any_front, (bt, bsp, bst)


def _pixel(c: Chain, X, Y, Z, pan, tilt, xp):
    try:
        return c.pixel(X, Y, Z, pan, tilt, xp)
    except ZeroDivisionError:          # floats only: the point in the camera's plane
        return (math.nan, math.nan), 0.0


def _round(c: Chain, X, Y, Z, tu, tv, sp, st, hard, soft, xp):
    """Of the four whole-step neighbours of (sp, st) within the limits with the point in front, the one
    whose predicted pixel is nearest the target: (pan_steps, tilt_steps, pan, tilt, u, v, error_px)."""
    fp, ft = xp.floor(sp), xp.floor(st)
    best = (0.0,) * 6 + (math.inf,)
    for dp, dt in ((0, 0), (1, 0), (0, 1), (1, 1)):
        nsp, nst = fp + dp, ft + dt
        ok = True
        for pairs in (hard, soft):
            if pairs is not None:
                ok = ok & _within(nsp, pairs[0]) & _within(nst, pairs[1])
        na, nb = c.angles(nsp, nst)
        (u, v), z = _pixel(c, X, Y, Z, na, nb, xp)
        e = xp.hypot(u - tu, v - tv)
        best = xp.pick(ok & (z > 0) & xp.isfinite(e) & (e < best[6]), (nsp, nst, na, nb, u, v, e), best)
    return best


def _solve(model: HeadModel, c: Chain, x, y, z, tu, tv, cur_ps, cur_ts, hard, soft, fail, xp):
    """The whole repositioning of world point(s) (x, y, z) onto pixel(s) (tu, tv) from steps (cur_ps, cur_ts).

    ``fail`` records (or raises) each target's first failure. Returns (picked tilt angle, exact pan/tilt
    steps, the rounded pick (:func:`_round`), the target's distorted normalised radius).
    """
    w, h = model.image_size
    finite = xp.isfinite(x) & xp.isfinite(y) & xp.isfinite(z) & xp.isfinite(tu) & xp.isfinite(tv)
    fail(xp.not_(finite), lambda: "the world point and the pixel must be finite numbers")
    fail(xp.not_((tu >= -0.5) & (tu <= w - 0.5) & (tv >= -0.5) & (tv <= h - 0.5)),
         lambda u, v: outside_image_message(u, v, w, h), tu, tv)
    rt = c.norm_radius(tu, tv)
    fail(rt >= c.valid_rd, c.beyond_model_message, tu, tv)
    X, Y, Z = c.base_from_world(xp.where(finite, x, 0.0), xp.where(finite, y, 0.0), xp.where(finite, z, 0.0))
    cur_pan, cur_tilt = c.angles(cur_ps, cur_ts)
    ox, oy, oz = c.centre_base(cur_pan, cur_tilt, xp)
    fail(xp.sqrt((X - ox) ** 2 + (Y - oy) ** 2 + (Z - oz) ** 2) < MIN_DISTANCE,
         lambda: f"the point is at the camera's optical centre (less than {MIN_DISTANCE * 1e3:.0f} mm from it): "
                 "it can't be imaged")

    # targets that failed already go on with the principal point, so that nothing below is undefined
    su, sv = xp.where(fail.bad, c.cx, tu), xp.where(fail.bad, c.cy, tv)
    branches = _branches(c, X, Y, Z, su, sv, xp.ray_cam(model, su, sv), fail.bad, xp)
    reached = [xp.isfinite(err) & (err < REACH_TOL_PX) for _, _, err, _ in branches]
    (pa, ta, ea, _), (pb, tb, eb, _) = branches
    fail(xp.not_(reached[0] | reached[1]), _msg_unreachable, tu, tv, ea, eb)
    any_hard, any_soft, any_front, (bt, bsp, bst) = _select(c, branches, reached, cur_pan, cur_tilt, hard, soft, xp)
    fail(xp.not_(any_hard), lambda *a: _msg_limits("limits", hard, *a), pa, ta, reached[0], pb, tb, reached[1])
    fail(xp.not_(any_soft), lambda *a: _msg_limits("soft limits", soft, *a), pa, ta, reached[0], pb, tb, reached[1])
    fail(xp.not_(any_front), lambda: "the point is behind the camera at every reachable pose")
    pick = _round(c, X, Y, Z, su, sv, bsp, bst, hard, soft, xp)
    fail(xp.not_(xp.isfinite(pick[6])),
         lambda: "no whole-step pose next to the solution is within the limits with the point in front")
    return bt, (bsp, bst), pick, rt


def solve(model: HeadModel, point_world, pixel=None, *, current_steps=None, limits=None,
          soft_limits=None) -> Solution:
    """Whole-step (pan, tilt) that bring ``point_world`` (3,) to ``pixel`` (2,), default the principal point.

    Parameters
    ----------
    model : the calibrated head.
    point_world : (3,) metres in the world (board) frame.
    pixel : (2,) target pixel (u, v); None for the principal point.
    current_steps : (pan_steps, tilt_steps) now; the nearest solution branch to it wins (default (0, 0)).
    limits : the unit's hard limits in steps (``drivers.unit.Limits`` or ((pan_lo, pan_hi), (tilt_lo, tilt_hi))).
    soft_limits : optional narrower limits, same form.

    Raises
    ------
    PointingError naming the reason: pixel outside the image, point at the optical centre, no pose
    reaches it, no branch within the (soft) limits, behind the camera at every reachable pose.
    """
    try:
        P = np.asarray(point_world, dtype=float)
        px = model.principal_point if pixel is None else np.asarray(pixel, dtype=float)
        cur = (0.0, 0.0) if current_steps is None else np.asarray(current_steps, dtype=float)
    except (TypeError, ValueError):
        raise PointingError("the world point, pixel and current steps must be numbers") from None
    if P.shape != (3,):
        raise PointingError(f"the world point must be three numbers (x, y, z), not shape {P.shape}")
    if px.shape != (2,):
        raise PointingError(f"the pixel must be two numbers (u, v), not shape {px.shape}")
    if np.shape(cur) != (2,):
        raise PointingError(f"current_steps must be (pan_steps, tilt_steps), not shape {np.shape(cur)}")
    c = Chain(model)
    (x, y, z), (tu, tv), (cps, cts) = P.tolist(), px.tolist(), (float(cur[0]), float(cur[1]))
    bt, exact, (nsp, nst, na, nb, u, v, e), rt = _solve(
        model, c, x, y, z, tu, tv, cps, cts, _limit_pairs(limits, "limits"), _limit_pairs(soft_limits, "soft_limits"),
        _Raise(), SCALAR)
    return Solution(int(nsp), int(nst), na, nb, np.array([u, v]), e,
                    "upright" if math.cos(bt) >= 0 else "flipped", exact, np.array([tu, tv]),
                    bool(rt > c.covered_rd))


def solve_batch(model: HeadModel, points_world, pixels=None, *, current_steps=None, limits=None,
                soft_limits=None, errors: str = "raise") -> BatchSolution:
    """:func:`solve` for N targets at once, vectorised with numpy.

    ``points_world`` (N, 3); ``pixels`` (N, 2) or (2,) or None; ``current_steps`` (2,) or (N, 2).
    ``errors="raise"`` raises :class:`PointingError` for the first target without a solution (naming
    its index); ``errors="mask"`` returns them with ``ok`` False and the reason in ``reasons``.
    """
    if errors not in ("raise", "mask"):
        raise ValueError(f"errors must be 'raise' or 'mask', not {errors!r}")
    P = np.asarray(points_world, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise PointingError(f"world points must have shape (N, 3), not {P.shape}")
    N = len(P)
    try:
        target = np.array(np.broadcast_to(
            model.principal_point if pixels is None else np.asarray(pixels, dtype=float), (N, 2)), dtype=float)
        cur = np.array(np.broadcast_to(np.zeros(2) if current_steps is None
                                       else np.asarray(current_steps, dtype=float), (N, 2)), dtype=float)
    except ValueError as e:
        raise PointingError(f"pixels must be (2,) or (N, 2) and current_steps (2,) or (N, 2): {e}") from None
    hard, soft = _limit_pairs(limits, "limits"), _limit_pairs(soft_limits, "soft_limits")
    c = Chain(model)
    fail = _Collect(N)
    with np.errstate(all="ignore"):
        bt, (bsp, bst), (nsp, nst, na, nb, u, v, e), rt = _solve(
            model, c, P[:, 0], P[:, 1], P[:, 2], target[:, 0], target[:, 1], cur[:, 0], cur[:, 1], hard, soft,
            fail, ARRAY)
    ok = ~fail.bad
    nan = np.nan
    out = BatchSolution(
        pan_steps=np.where(ok, nsp, 0).astype(np.int64), tilt_steps=np.where(ok, nst, 0).astype(np.int64),
        pan=np.where(ok, na, nan), tilt=np.where(ok, nb, nan),
        predicted_pixel=np.where(ok[:, None], np.stack([u, v], 1), nan), error_px=np.where(ok, e, nan),
        branch=np.where(ok, np.where(np.cos(bt) >= 0, "upright", "flipped"), ""),
        exact_steps=np.where(ok[:, None], np.stack([bsp, bst], axis=1), nan),
        target_pixel=target, ok=ok, reasons=fail.reasons, outside_coverage=ok & (rt > c.covered_rd))
    if errors == "raise" and not ok.all():
        i = int(np.nonzero(~ok)[0][0])
        raise PointingError(f"target {i}: {out.reasons[i]}")
    return out


# -- what the target pixel's distortion rests on --------------------------------------------

def pixel_outside_coverage(model: HeadModel, pixel) -> bool:
    """Whether ``pixel`` (u, v) lies farther from the principal point than the calibration's detections
    reached (the model's ``extra["coverage"]``), so the distortion there is extrapolated."""
    c = Chain(model)
    return bool(c.norm_radius(float(pixel[0]), float(pixel[1])) > c.covered_rd)
