"""Target repositioning (paper section 4): which (pan, tilt) puts a world point on a pixel.

Solves eq. 23-24, ``min |p - pixel(pan, tilt)|^2``, with the full head model
(T8's translation, distortion, both step maps, the extended tilt axis of
MODEL.md), then rounds to whole steps.

How:

1. Closed-form start. The camera is moved only by rotations about (nearly)
   the base origin, so a point at distance ``|P_base|`` from it must lie on the
   ray of the target pixel at the depth ``lam`` where the ray, leaving the
   camera centre (``t8`` in the tilt frame), is ``|P_base|`` from the origin: a
   quadratic in ``lam``. That puts the point at a known place ``v`` in the
   tilt frame, and ``Rz(pan) @ Rot(u, tilt) @ v = P_base`` has two closed-form
   solutions (the z component fixes the tilt up to a mirror, the xy angle
   then fixes the pan): the two branches, "pan + pi with the tilt mirrored".
   Exact for the paper's ideal axes; the tilt-axis offset only moves the start.
2. Gauss-Newton on the 2x2 system with the analytic Jacobian
   (:func:`pixel_jacobian`), all targets and both branches at once;
   ``scipy.optimize.least_squares`` only for the few that do not converge.
3. Each converged branch is repeated every 2 pi on each axis; those outside
   the hard (then soft) limits are dropped, the nearest to the current
   position wins (distance: the larger of the two joint angle changes, which
   is what the move takes when both axes run at once; ties by the sum).
4. Rounding: of the four neighbouring step pairs (floor/ceil on each axis),
   the one whose predicted pixel is nearest the target.

Radians and metres throughout; limits in the unit's steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .errors import PointingError
from .model import HeadModel, distorted_radius, tilt_axis

#: GN stops when the pixel residual is below this (px): far below any step quantisation.
TOL_PX = 1e-7
#: A branch whose best pixel error is larger than this (px) does not reach the target.
REACH_TOL_PX = 1e-3
MAX_GN_ITER = 12
#: Points nearer the optical centre than this (m) can't be imaged at all.
MIN_DISTANCE = 1e-3
_WRAP_LIST = (-2, -1, 0, 1, 2)     # 2 pi copies considered on each axis
_WRAPS = np.array(_WRAP_LIST)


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


# -- the forward model and its analytic Jacobian -----------------------------------------
#
# Written component by component with nothing but arithmetic, so that the same
# code runs on Python floats (one target: no numpy call overhead) and on numpy
# arrays (many targets at once). ``xp`` is the matching set of functions.

class _ScalarMath:
    cos, sin, sqrt, acos, hypot, atan2 = math.cos, math.sin, math.sqrt, math.acos, math.hypot, math.atan2

    @staticmethod
    def clip(x, lo, hi):
        return lo if x < lo else hi if x > hi else x

    @staticmethod
    def maximum(a, b):
        return a if a > b else b


class _ArrayMath:
    cos, sin, sqrt, acos, hypot, atan2 = np.cos, np.sin, np.sqrt, np.arccos, np.hypot, np.arctan2
    clip, maximum = staticmethod(np.clip), staticmethod(np.maximum)


class _Chain:
    """The model's constants as plain floats, unpacked once for the inner loops."""

    def __init__(self, model: HeadModel):
        self.model = model
        R8 = model.T_tilt_cam[:3, :3]
        self.R8 = [[float(R8[i, j]) for j in range(3)] for i in range(3)]
        self.t8 = [float(v) for v in model.T_tilt_cam[:3, 3]]
        u = tilt_axis(model.tilt_axis_skew)
        self.ux, self.uz = float(u[0]), float(u[2])
        self.d = float(model.tilt_axis_offset)
        K = model.K
        self.fx, self.skew_, self.cx = float(K[0, 0]), float(K[0, 1]), float(K[0, 2])
        self.fy, self.cy = float(K[1, 1]), float(K[1, 2])
        dd = [float(v) for v in model.dist[:5]] + [0.0] * 5
        self.k1, self.k2, self.p1, self.p2, self.k3 = dd[:5]
        self.pan_scale, self.tilt_scale = float(model.pan_scale), float(model.tilt_scale)
        self.pan_offset, self.tilt_offset = float(model.pan_offset), float(model.tilt_offset)
        self.principal_point = (self.cx, self.cy)
        T6 = model.T_base_world
        self.R6 = [[float(T6[i, j]) for j in range(3)] for i in range(3)]
        self.t6 = [float(v) for v in T6[:3, 3]]
        # Distorted normalised radii: past valid_rd the distortion turns back (the model is invalid);
        # past covered_rd the calibration's detections did not reach (extrapolated, flagged).
        r_lim = model.distortion_limit
        self.valid_rd = float(distorted_radius(r_lim, model.dist)) if math.isfinite(r_lim) else math.inf
        cov = model.extra.get("coverage") if isinstance(model.extra, dict) else None
        rc = cov.get("max_radius_norm") if isinstance(cov, dict) else None
        self.covered_rd = float(rc) if rc is not None else math.inf
        # t8 seen from the camera, for the closed-form start: R8^T t8
        self.R8t_t8 = [sum(self.R8[i][j] * self.t8[i] for i in range(3)) for j in range(3)]

    def base_from_world(self, x, y, z):
        R, t = self.R6, self.t6
        return (R[0][0] * x + R[0][1] * y + R[0][2] * z + t[0],
                R[1][0] * x + R[1][1] * y + R[1][2] * z + t[1],
                R[2][0] * x + R[2][1] * y + R[2][2] * z + t[2])

    def _to_cam(self, x, y, z):
        R = self.R8
        return (x * R[0][0] + y * R[1][0] + z * R[2][0],
                x * R[0][1] + y * R[1][1] + z * R[2][1],
                x * R[0][2] + y * R[1][2] + z * R[2][2])

    def cam(self, X, Y, Z, ca, sa, cb, sb, jac=False):
        """Camera-frame point of a base point at a pose given by cos/sin of pan and tilt.

        Returns (x, y, z), and with ``jac`` also d/dpan and d/dtilt of it (each (x, y, z)).
        """
        ux, uz, d = self.ux, self.uz, self.d
        # the point in the pan frame, Rz(-pan) P_base, relative to the tilt axis's foot p = (0, d, 0)
        Qx = ca * X + sa * Y
        Qy = -sa * X + ca * Y
        Vy = Qy - d
        uV = ux * Qx + uz * Z
        omc = 1.0 - cb
        # Rot(u, -tilt) V by Rodrigues' formula
        Wx = Qx * cb + sb * uz * Vy + omc * uV * ux
        Wy = Vy * cb - sb * (uz * Qx - ux * Z)
        Wz = Z * cb - sb * ux * Vy + omc * uV * uz
        t8 = self.t8
        P = self._to_cam(Wx - t8[0], Wy + d - t8[1], Wz - t8[2])
        if not jac:
            return P
        # d Q / d pan = (Qy, -Qx, 0), then through Rot(u, -tilt); d W / d tilt = -u x W
        dQx, dQy = Qy, -Qx
        udQ = ux * dQx
        dA = self._to_cam(dQx * cb + sb * uz * dQy + omc * udQ * ux,
                          dQy * cb - sb * uz * dQx,
                          -sb * ux * dQy + omc * udQ * uz)
        dT = self._to_cam(uz * Wy, ux * Wz - uz * Wx, -ux * Wy)
        return P, dA, dT

    def project(self, P, dPs=()):
        """Pixel (u, v) of a camera point (OpenCV distortion), and d(u, v) along each of ``dPs``."""
        x3, y3, z3 = P
        iz = 1.0 / z3
        x, y = x3 * iz, y3 * iz
        k1, k2, k3, p1, p2 = self.k1, self.k2, self.k3, self.p1, self.p2
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        uv = (self.fx * xd + self.skew_ * yd + self.cx, self.fy * yd + self.cy)
        if not dPs:
            return uv, ()
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        dxd_dx = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        dxd_dy = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        dyd_dy = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        out = []
        for dx3, dy3, dz3 in dPs:
            dx = (dx3 - x * dz3) * iz
            dy = (dy3 - y * dz3) * iz
            dxd = dxd_dx * dx + dxd_dy * dy
            dyd = dxd_dy * dx + dyd_dy * dy          # d yd / dx equals d xd / dy for this model
            out.append((self.fx * dxd + self.skew_ * dyd, self.fy * dyd))
        return uv, tuple(out)

    def pixel(self, X, Y, Z, pan, tilt, xp):
        """((u, v), camera depth z) of a base point at angles (pan, tilt)."""
        P = self.cam(X, Y, Z, xp.cos(pan), xp.sin(pan), xp.cos(tilt), xp.sin(tilt))
        return self.project(P)[0], P[2]

    def pixel_jac(self, X, Y, Z, pan, tilt, xp):
        """((u, v), ((du/dpan, dv/dpan), (du/dtilt, dv/dtilt)), z) at angles (pan, tilt) radians."""
        P, dA, dT = self.cam(X, Y, Z, xp.cos(pan), xp.sin(pan), xp.cos(tilt), xp.sin(tilt), jac=True)
        uv, (jp, jt) = self.project(P, (dA, dT))
        return uv, (jp, jt), P[2]

    def centre_base(self, pan, tilt, xp):
        """The optical centre in the base frame at angles (pan, tilt)."""
        ux, uz, d = self.ux, self.uz, self.d
        cb, sb, ca, sa = xp.cos(tilt), xp.sin(tilt), xp.cos(pan), xp.sin(pan)
        x, y, z = self.t8[0], self.t8[1] - d, self.t8[2]
        uV = ux * x + uz * z
        # Rot(u, +tilt) (t8 - p) + p, then Rz(pan)
        wx = x * cb - sb * uz * y + (1.0 - cb) * uV * ux
        wy = y * cb + sb * (uz * x - ux * z) + d
        wz = z * cb + sb * ux * y + (1.0 - cb) * uV * uz
        return ca * wx - sa * wy, sa * wx + ca * wy, wz

    def starts(self, X, Y, Z, rx, ry, rz, xp):
        """Closed-form (pan, tilt) of both branches for base point(s) and unit camera ray(s).

        Returns ((pan_a, tilt_a), (pan_b, tilt_b)).
        """
        b = rx * self.R8t_t8[0] + ry * self.R8t_t8[1] + rz * self.R8t_t8[2]
        t8 = self.t8
        PP = X * X + Y * Y + Z * Z
        cc = t8[0] * t8[0] + t8[1] * t8[1] + t8[2] * t8[2] - PP
        # the ray never gets |P_base| from the origin: its closest approach (GN then shows the miss)
        lam = -b + xp.sqrt(xp.maximum(b * b - cc, 0.0))
        R = self.R8
        vx = lam * (R[0][0] * rx + R[0][1] * ry + R[0][2] * rz) + t8[0]     # the point in the tilt frame
        vy = lam * (R[1][0] * rx + R[1][1] * ry + R[1][2] * rz) + t8[1]
        vz = lam * (R[2][0] * rx + R[2][1] * ry + R[2][2] * rz) + t8[2]
        vn = xp.maximum(xp.sqrt(vx * vx + vy * vy + vz * vz), 1e-300)
        vx, vy, vz = vx / vn, vy / vn, vz / vn
        dn = xp.maximum(xp.sqrt(PP), 1e-300)
        dx, dy, dz = X / dn, Y / dn, Z / dn
        ux, uz = self.ux, self.uz
        uv = ux * vx + uz * vz
        cx_, cy_, cz_ = -uz * vy, uz * vx - ux * vz, ux * vy        # u x v
        # z of Rot(u, tilt) v is E + A cos(tilt) + B sin(tilt); it must be the z of P_base's direction
        E = uv * uz
        A = vz - uv * uz
        B = cz_
        phi = xp.atan2(B, A)
        delta = xp.acos(xp.clip((dz - E) / xp.maximum(xp.hypot(A, B), 1e-300), -1.0, 1.0))
        out = []
        az = xp.atan2(dy, dx)
        for tilt in (phi + delta, phi - delta):
            cb, sb = xp.cos(tilt), xp.sin(tilt)
            wx = uv * ux + cb * (vx - uv * ux) + sb * cx_
            wy = cb * vy + sb * cy_
            out.append((az - xp.atan2(wy, wx), tilt))
        return out[0], out[1]


def pixel_jacobian(model: HeadModel, point_world, pan: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (2,) of a world point (3,) at joint angles, and its analytic Jacobian (2, 2).

    Columns are d pixel / d pan and d pixel / d tilt, in px per radian (multiply by
    the scales for px per step).
    """
    c = _Chain(model)
    X, Y, Z = c.base_from_world(*(float(v) for v in np.asarray(point_world, dtype=float).reshape(3)))
    uv, (jp, jt), _ = c.pixel_jac(X, Y, Z, float(pan), float(tilt), _ScalarMath)
    return np.array(uv), np.array([[jp[0], jt[0]], [jp[1], jt[1]]])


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


_EPS_STEPS = 1e-9


def _msg_outside(u, v, w, h):
    return f"pixel ({u:.1f}, {v:.1f}) is outside the {w}x{h} image"


def _norm_radius(c, u, v):
    """Distorted normalised radius of pixel (u, v) (floats or arrays)."""
    y = (v - c.cy) / c.fy
    x = (u - c.cx - c.skew_ * y) / c.fx
    return (x * x + y * y) ** 0.5


def _msg_invalid(c, u, v):
    f = min(c.fx, c.fy)
    return (f"pixel ({u:.1f}, {v:.1f}) is {_norm_radius(c, u, v) * f:.0f} px from the principal point, beyond the "
            f"{c.valid_rd * f:.0f} px where the calibrated distortion stops increasing: the model is invalid there "
            "(recalibrate with stations that put the board in the image corners)")


def _msg_centre():
    return (f"the point is at the camera's optical centre (less than {MIN_DISTANCE * 1e3:.0f} mm from it): "
            "it can't be imaged")


def _msg_unreachable(u, v, miss):
    return (f"no pose puts the point on pixel ({u:.1f}, {v:.1f}): the ray of that pixel can't be turned "
            f"onto it (best miss {miss:.1f} px)")


def _msg_limits(kind, pairs, branches):
    need = "; ".join(f"pan {math.degrees(p):.2f} deg, tilt {math.degrees(t):.2f} deg" for p, t in branches)
    return (f"no solution branch is within the {kind} (pan steps [{pairs[0][0]:g}, {pairs[0][1]:g}], "
            f"tilt steps [{pairs[1][0]:g}, {pairs[1][1]:g}]); the point needs {need}")


def _msg_behind():
    return "the point is behind the camera at every reachable pose"


def _msg_rounding():
    return "no whole-step pose next to the solution is within the limits with the point in front"


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _wrap1(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _in(x, pair):
    return pair[0] - _EPS_STEPS <= x <= pair[1] + _EPS_STEPS


# -- one target: pure Python floats ------------------------------------------------------

def _gn_one(c: _Chain, X, Y, Z, tu, tv, pan, tilt):
    """Gauss-Newton for one target from one start: (pan, tilt, miss_px, z, converged)."""
    xp = _ScalarMath
    (u, v), (jp, jt), z = c.pixel_jac(X, Y, Z, pan, tilt, xp)
    ru, rv = tu - u, tv - v
    err = math.hypot(ru, rv)
    for _ in range(MAX_GN_ITER):
        if not err > TOL_PX:
            break
        det = jp[0] * jt[1] - jt[0] * jp[1]
        if abs(det) <= 1e-12:
            break
        dpan = (jt[1] * ru - jt[0] * rv) / det
        dtilt = (-jp[1] * ru + jp[0] * rv) / det
        # a step of more than ~30 degrees is no longer in the linear range: shorten it
        n = max(math.hypot(dpan, dtilt) / 0.5, 1.0)
        npan, ntilt = pan + dpan / n, tilt + dtilt / n
        (u2, v2), (jp2, jt2), z2 = c.pixel_jac(X, Y, Z, npan, ntilt, xp)
        e2 = math.hypot(tu - u2, tv - v2)
        if not e2 < err:
            break                      # no progress: GN has failed here, the fallback takes over
        pan, tilt, jp, jt, z, err = npan, ntilt, jp2, jt2, z2, e2
        ru, rv = tu - u2, tv - v2
    return pan, tilt, err, z, err <= TOL_PX


def _least_squares_fallback(c: _Chain, X, Y, Z, tu, tv, pan, tilt):
    """One target by scipy's trust-region solver (for the few GN could not finish)."""
    xp = _ScalarMath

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


def _solve_branches_one(c, X, Y, Z, tu, tv, ray):
    """Both branches' continuous optima for one target: list of (pan, tilt, miss_px, z)."""
    out = []
    for pan0, tilt0 in c.starts(X, Y, Z, ray[0], ray[1], ray[2], _ScalarMath):
        try:
            pan, tilt, err, z, ok = _gn_one(c, X, Y, Z, tu, tv, pan0, tilt0)
        except ZeroDivisionError:
            pan, tilt, ok = pan0, tilt0, False
        if not ok:
            pan, tilt, err, z = _least_squares_fallback(c, X, Y, Z, tu, tv, pan, tilt)
        out.append((pan, tilt, err, z))
    return out


def _ray_cam(model: HeadModel, pixels: np.ndarray) -> np.ndarray:
    """Unit camera rays (N, 3) through pixels (N, 2); the principal point's is the optical axis."""
    rays = np.zeros((len(pixels), 3))
    rays[:, 2] = 1.0
    other = np.any(pixels != model.principal_point, axis=1)
    if other.any():
        rays[other] = model.ray_cam(pixels[other])
    return rays


def _solve_one(model, c, P_world, target, cur_steps, hard, soft) -> Solution:
    w, h = model.image_size
    tu, tv = float(target[0]), float(target[1])
    if not (math.isfinite(tu) and math.isfinite(tv) and all(math.isfinite(float(x)) for x in P_world)):
        raise PointingError("the world point and the pixel must be finite numbers")
    if not (-0.5 <= tu <= w - 0.5 and -0.5 <= tv <= h - 0.5):
        raise PointingError(_msg_outside(tu, tv, w, h))
    rt = _norm_radius(c, tu, tv)
    if rt >= c.valid_rd:
        raise PointingError(_msg_invalid(c, tu, tv))
    X, Y, Z = c.base_from_world(*(float(x) for x in P_world))
    cps, cts = float(cur_steps[0]), float(cur_steps[1])
    cur_pan = c.pan_scale * cps + c.pan_offset
    cur_tilt = c.tilt_scale * cts + c.tilt_offset
    ox, oy, oz = c.centre_base(cur_pan, cur_tilt, _ScalarMath)
    if math.sqrt((X - ox) ** 2 + (Y - oy) ** 2 + (Z - oz) ** 2) < MIN_DISTANCE:
        raise PointingError(_msg_centre())
    ray = (0.0, 0.0, 1.0) if (tu, tv) == c.principal_point else \
        tuple(float(x) for x in model.ray_cam(np.array([[tu, tv]]))[0])
    branches = _solve_branches_one(c, X, Y, Z, tu, tv, ray)
    reached = [b for b in branches if math.isfinite(b[2]) and b[2] < REACH_TOL_PX]
    if not reached:
        raise PointingError(_msg_unreachable(tu, tv, min(b[2] for b in branches)))
    best = None
    any_hard = any_soft = False
    two_pi = 2.0 * math.pi
    for pan, tilt, err, z in reached:
        # copies counted from the current position, so that k = 0 is the nearest
        a0, b0 = cur_pan + _wrap1(pan - cur_pan), cur_tilt + _wrap1(tilt - cur_tilt)
        for kp in _WRAP_LIST:
            cp = a0 + two_pi * kp
            sp = (cp - c.pan_offset) / c.pan_scale
            if hard is None and soft is None and not abs(cp - cur_pan) <= math.pi + 1e-12:
                continue
            hard_p = hard is None or _in(sp, hard[0])
            soft_p = soft is None or _in(sp, soft[0])
            for kt in _WRAP_LIST:
                ct = b0 + two_pi * kt
                st = (ct - c.tilt_offset) / c.tilt_scale
                if hard is None and soft is None and not abs(ct - cur_tilt) <= math.pi + 1e-12:
                    continue
                if not (hard_p and (hard is None or _in(st, hard[1]))):
                    continue
                any_hard = True
                if not (soft_p and (soft is None or _in(st, soft[1]))):
                    continue
                any_soft = True
                if not z > 0:
                    continue
                dp, dt = abs(cp - cur_pan), abs(ct - cur_tilt)
                cost = max(dp, dt) + 1e-6 * (dp + dt)
                if best is None or cost < best[0]:
                    best = (cost, cp, ct, sp, st)
    if best is None:
        needs = [(_wrap1(b[0]), _wrap1(b[1])) for b in reached]
        if not any_hard:
            raise PointingError(_msg_limits("limits", hard, needs))
        if not any_soft:
            raise PointingError(_msg_limits("soft limits", soft, needs))
        raise PointingError(_msg_behind())
    _, bp, bt, bsp, bst = best
    fp, ft = math.floor(bsp), math.floor(bst)
    pick = None
    for nsp, nst in ((fp, ft), (fp + 1, ft), (fp, ft + 1), (fp + 1, ft + 1)):
        if not all(pairs is None or (_in(nsp, pairs[0]) and _in(nst, pairs[1])) for pairs in (hard, soft)):
            continue
        na = c.pan_scale * nsp + c.pan_offset
        nb = c.tilt_scale * nst + c.tilt_offset
        try:
            (u, v), z = c.pixel(X, Y, Z, na, nb, _ScalarMath)
        except ZeroDivisionError:
            continue
        e = math.hypot(u - tu, v - tv)
        if z > 0 and math.isfinite(e) and (pick is None or e < pick[0]):
            pick = (e, nsp, nst, na, nb, u, v)
    if pick is None:
        raise PointingError(_msg_rounding())
    e, nsp, nst, na, nb, u, v = pick
    return Solution(int(nsp), int(nst), na, nb, np.array([u, v]), e,
                    "upright" if math.cos(bt) >= 0 else "flipped", (bsp, bst), np.array([tu, tv]),
                    bool(rt > c.covered_rd))


# -- many targets: numpy arrays -----------------------------------------------------------

def _gauss_newton(c: _Chain, X, Y, Z, tu, tv, pan, tilt):
    """Vectorised GN over arrays (N,); returns (pan, tilt, miss_px, z, converged)."""
    xp = _ArrayMath
    pan, tilt = pan.copy(), tilt.copy()
    with np.errstate(all="ignore"):
        (u, v), (jp, jt), z = c.pixel_jac(X, Y, Z, pan, tilt, xp)
        J = np.stack([np.stack([jp[0], jt[0]], -1), np.stack([jp[1], jt[1]], -1)], -2)
        res = np.stack([tu - u, tv - v], -1)
        err = np.hypot(res[:, 0], res[:, 1])
        active = np.isfinite(err) & (err > TOL_PX)
        for _ in range(MAX_GN_ITER):
            if not active.any():
                break
            idx = np.nonzero(active)[0]
            Ji, ri = J[idx], res[idx]
            det = Ji[:, 0, 0] * Ji[:, 1, 1] - Ji[:, 0, 1] * Ji[:, 1, 0]
            ok = np.abs(det) > 1e-12
            det = np.where(ok, det, 1.0)
            dpan = (Ji[:, 1, 1] * ri[:, 0] - Ji[:, 0, 1] * ri[:, 1]) / det
            dtilt = (-Ji[:, 1, 0] * ri[:, 0] + Ji[:, 0, 0] * ri[:, 1]) / det
            n = np.maximum(np.hypot(dpan, dtilt) / 0.5, 1.0)
            new_pan, new_tilt = pan[idx] + dpan / n, tilt[idx] + dtilt / n
            (u_i, v_i), (jp_i, jt_i), z_i = c.pixel_jac(X[idx], Y[idx], Z[idx], new_pan, new_tilt, xp)
            res_i = np.stack([tu[idx] - u_i, tv[idx] - v_i], -1)
            err_i = np.hypot(res_i[:, 0], res_i[:, 1])
            better = ok & np.isfinite(err_i) & (err_i < err[idx])
            take = idx[better]
            pan[take], tilt[take], z[take] = new_pan[better], new_tilt[better], z_i[better]
            J[take] = np.stack([np.stack([jp_i[0], jt_i[0]], -1), np.stack([jp_i[1], jt_i[1]], -1)], -2)[better]
            res[take], err[take] = res_i[better], err_i[better]
            active[idx[~better]] = False
            active[take] = err[take] > TOL_PX
    converged = np.isfinite(err) & (err <= TOL_PX)
    return pan, tilt, err, z, converged


def _solve_core(model: HeadModel, points_world, pixels, current_steps, limits, soft_limits) -> BatchSolution:
    c = _Chain(model)
    xp = _ArrayMath
    P_world = np.asarray(points_world, dtype=float)
    if P_world.ndim != 2 or P_world.shape[1] != 3:
        raise PointingError(f"world points must have shape (N, 3), not {P_world.shape}")
    N = len(P_world)
    try:
        target = np.array(np.broadcast_to(
            model.principal_point if pixels is None else np.asarray(pixels, dtype=float), (N, 2)), dtype=float)
        cur = np.array(np.broadcast_to(np.zeros(2) if current_steps is None
                                       else np.asarray(current_steps, dtype=float), (N, 2)), dtype=float)
    except ValueError as e:
        raise PointingError(f"pixels must be (2,) or (N, 2) and current_steps (2,) or (N, 2): {e}") from None
    hard = _limit_pairs(limits, "limits")
    soft = _limit_pairs(soft_limits, "soft_limits")
    cur_pan = c.pan_scale * cur[:, 0] + c.pan_offset
    cur_tilt = c.tilt_scale * cur[:, 1] + c.tilt_offset

    reasons: list = [None] * N
    bad = np.zeros(N, dtype=bool)

    def fail(mask, why):
        for i in np.nonzero(mask & ~bad)[0]:
            reasons[i] = why(i)
        bad[:] |= mask

    finite = np.isfinite(P_world).all(axis=1) & np.isfinite(target).all(axis=1)
    fail(~finite, lambda i: "the world point and the pixel must be finite numbers")
    w, h = model.image_size
    tu, tv = target[:, 0], target[:, 1]
    inside = (tu >= -0.5) & (tu <= w - 0.5) & (tv >= -0.5) & (tv <= h - 0.5)
    fail(~inside, lambda i: _msg_outside(tu[i], tv[i], w, h))
    with np.errstate(invalid="ignore"):
        rt = _norm_radius(c, tu, tv)
    fail(rt >= c.valid_rd, lambda i: _msg_invalid(c, tu[i], tv[i]))
    Pw = np.where(finite[:, None], P_world, 0.0)
    X, Y, Z = c.base_from_world(Pw[:, 0], Pw[:, 1], Pw[:, 2])
    ox, oy, oz = c.centre_base(cur_pan, cur_tilt, xp)
    fail(np.sqrt((X - ox) ** 2 + (Y - oy) ** 2 + (Z - oz) ** 2) < MIN_DISTANCE, lambda i: _msg_centre())

    safe = np.where(bad[:, None], model.principal_point, target)
    ray = _ray_cam(model, safe)
    # both branches of every target in one GN run
    with np.errstate(all="ignore"):
        (pa, ta), (pb, tb) = c.starts(X, Y, Z, ray[:, 0], ray[:, 1], ray[:, 2], xp)
    X2, Y2, Z2 = (np.repeat(a, 2) for a in (X, Y, Z))
    tu2, tv2 = np.repeat(safe[:, 0], 2), np.repeat(safe[:, 1], 2)
    pan2, tilt2, err2, z2, conv2 = _gauss_newton(c, X2, Y2, Z2, tu2, tv2, np.stack([pa, pb], 1).ravel(),
                                                 np.stack([ta, tb], 1).ravel())
    for j in np.nonzero(~conv2 & ~np.repeat(bad, 2))[0]:
        pan2[j], tilt2[j], err2[j], z2[j] = _least_squares_fallback(
            c, float(X2[j]), float(Y2[j]), float(Z2[j]), float(tu2[j]), float(tv2[j]), float(pan2[j]),
            float(tilt2[j]))
    pan2, tilt2 = pan2.reshape(N, 2), tilt2.reshape(N, 2)
    err2, z2 = err2.reshape(N, 2), z2.reshape(N, 2)
    reached = np.isfinite(err2) & (err2 < REACH_TOL_PX)
    fail(~reached.any(axis=1), lambda i: _msg_unreachable(tu[i], tv[i], np.nanmin(np.where(
        np.isfinite(err2[i]), err2[i], np.inf))))

    # every 2 pi copy of both branches: (N, 2 branches, pan wraps, tilt wraps)
    nw = len(_WRAPS)
    shape = (N, 2, nw, nw)
    a0 = cur_pan[:, None] + _wrap(pan2 - cur_pan[:, None])
    b0 = cur_tilt[:, None] + _wrap(tilt2 - cur_tilt[:, None])
    cp = np.broadcast_to(a0[:, :, None, None] + 2 * np.pi * _WRAPS[None, None, :, None], shape)
    ct = np.broadcast_to(b0[:, :, None, None] + 2 * np.pi * _WRAPS[None, None, None, :], shape)
    sp = (cp - c.pan_offset) / c.pan_scale
    st = (ct - c.tilt_offset) / c.tilt_scale
    cand = np.broadcast_to(reached[:, :, None, None], shape)
    if hard is None and soft is None:
        # no limits: one copy per branch, the wrap nearest the current position
        cand = cand & (np.abs(cp - cur_pan[:, None, None, None]) <= np.pi + 1e-12) & \
            (np.abs(ct - cur_tilt[:, None, None, None]) <= np.pi + 1e-12)

    def within(s, pair):
        return (s >= pair[0] - _EPS_STEPS) & (s <= pair[1] + _EPS_STEPS)

    in_hard = cand if hard is None else cand & within(sp, hard[0]) & within(st, hard[1])
    in_soft = in_hard if soft is None else in_hard & within(sp, soft[0]) & within(st, soft[1])
    front = in_soft & (z2[:, :, None, None] > 0)

    def needs(i):
        return [(_wrap1(float(pan2[i, k])), _wrap1(float(tilt2[i, k]))) for k in range(2) if reached[i, k]]

    fail(~in_hard.any(axis=(1, 2, 3)), lambda i: _msg_limits("limits", hard, needs(i)))
    fail(~in_soft.any(axis=(1, 2, 3)), lambda i: _msg_limits("soft limits", soft, needs(i)))
    fail(~front.any(axis=(1, 2, 3)), lambda i: _msg_behind())

    # nearest to the current position: the longer of the two moves, then their sum
    dp = np.abs(cp - cur_pan[:, None, None, None])
    dt = np.abs(ct - cur_tilt[:, None, None, None])
    cost = np.where(front, np.maximum(dp, dt) + 1e-6 * (dp + dt), np.inf).reshape(N, -1)
    best = np.argmin(cost, axis=1)
    rows = np.arange(N)
    ok = ~bad
    bt = np.where(ok, ct.reshape(N, -1)[rows, best], 0.0)
    bsp = np.where(ok, sp.reshape(N, -1)[rows, best], 0.0)
    bst = np.where(ok, st.reshape(N, -1)[rows, best], 0.0)

    # rounding: the best of the four neighbouring step pairs
    fl_p, fl_t = np.floor(bsp), np.floor(bst)
    nsp = np.stack([fl_p, fl_p + 1, fl_p, fl_p + 1], axis=1)
    nst = np.stack([fl_t, fl_t, fl_t + 1, fl_t + 1], axis=1)
    ok_n = np.ones(nsp.shape, dtype=bool)
    for pairs in (hard, soft):
        if pairs is not None:
            ok_n &= within(nsp, pairs[0]) & within(nst, pairs[1])
    na = c.pan_scale * nsp + c.pan_offset
    nb = c.tilt_scale * nst + c.tilt_offset
    with np.errstate(all="ignore"):
        (nu, nv), nz = c.pixel(X[:, None], Y[:, None], Z[:, None], na, nb, xp)
        nerr = np.hypot(nu - tu[:, None], nv - tv[:, None])
    nerr = np.where(ok_n & (nz > 0) & np.isfinite(nerr), nerr, np.inf)
    pick = np.argmin(nerr, axis=1)
    fail(~np.isfinite(nerr[rows, pick]), lambda i: _msg_rounding())
    ok = ~bad
    nan = np.nan
    return BatchSolution(
        pan_steps=np.where(ok, nsp[rows, pick], 0).astype(np.int64),
        tilt_steps=np.where(ok, nst[rows, pick], 0).astype(np.int64),
        pan=np.where(ok, na[rows, pick], nan), tilt=np.where(ok, nb[rows, pick], nan),
        predicted_pixel=np.where(ok[:, None], np.stack([nu[rows, pick], nv[rows, pick]], 1), nan),
        error_px=np.where(ok, nerr[rows, pick], nan),
        branch=np.where(ok, np.where(np.cos(bt) >= 0, "upright", "flipped"), ""),
        exact_steps=np.where(ok[:, None], np.stack([bsp, bst], axis=1), nan),
        target_pixel=target, ok=ok, reasons=reasons, outside_coverage=ok & (rt > c.covered_rd))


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
    return _solve_one(model, _Chain(model), P, px, cur, _limit_pairs(limits, "limits"),
                      _limit_pairs(soft_limits, "soft_limits"))


def solve_batch(model: HeadModel, points_world, pixels=None, *, current_steps=None, limits=None,
                soft_limits=None, errors: str = "raise") -> BatchSolution:
    """:func:`solve` for N targets at once, vectorised with numpy.

    ``points_world`` (N, 3); ``pixels`` (N, 2) or (2,) or None; ``current_steps`` (2,) or (N, 2).
    ``errors="raise"`` raises :class:`PointingError` for the first target without a solution (naming
    its index); ``errors="mask"`` returns them with ``ok`` False and the reason in ``reasons``.
    """
    if errors not in ("raise", "mask"):
        raise ValueError(f"errors must be 'raise' or 'mask', not {errors!r}")
    out = _solve_core(model, points_world, pixels, current_steps, limits, soft_limits)
    if errors == "raise" and not out.ok.all():
        i = int(np.nonzero(~out.ok)[0][0])
        raise PointingError(f"target {i}: {out.reasons[i]}")
    return out


# -- inverse helpers ----------------------------------------------------------------------

def _check_pixel(model: HeadModel, pixel) -> np.ndarray:
    px = np.asarray(pixel, dtype=float)
    if px.shape != (2,) or not np.isfinite(px).all():
        raise PointingError(f"the pixel must be two finite numbers (u, v), not {pixel!r}")
    w, h = model.image_size
    if not (-0.5 <= px[0] <= w - 0.5 and -0.5 <= px[1] <= h - 0.5):
        raise PointingError(f"pixel ({px[0]:.1f}, {px[1]:.1f}) is outside the {w}x{h} image")
    c = _Chain(model)
    if _norm_radius(c, float(px[0]), float(px[1])) >= c.valid_rd:
        raise PointingError(_msg_invalid(c, float(px[0]), float(px[1])))
    return px


def pixel_outside_coverage(model: HeadModel, pixel) -> bool:
    """Whether ``pixel`` (u, v) lies farther from the principal point than the calibration's detections
    reached (the model's ``extra["coverage"]``), so the distortion there is extrapolated."""
    c = _Chain(model)
    return bool(_norm_radius(c, float(pixel[0]), float(pixel[1])) > c.covered_rd)


def ray_world_at(model: HeadModel, pixel, pan_steps, tilt_steps) -> tuple[np.ndarray, np.ndarray]:
    """(origin_world (3,), unit direction_world (3,)) of the ray seen at ``pixel`` with the head at these steps."""
    px = _check_pixel(model, pixel)
    pan, tilt = model.angles_from_steps(pan_steps, tilt_steps)
    origin, d = model.ray_world(px[None, :], float(pan), float(tilt))
    return origin, d[0]


def center_target(model: HeadModel, pixel, pan_steps, tilt_steps, *, depth=None, plane=None) -> np.ndarray:
    """The world point (3,) seen at ``pixel`` with the head at these steps.

    ``depth``: its distance in metres from the optical centre along the ray (``inf`` for a point
    so far away that only the direction matters). ``plane``: ``(normal_world (3,), d)`` for the
    plane ``normal . X = d``, or ``"board"`` for the board plane z = 0; the point is where the
    ray meets it. Exactly one of the two. :func:`solve` then brings it to the principal point.
    """
    if (depth is None) == (plane is None):
        raise PointingError("give exactly one of depth (metres along the ray) or plane to say how far "
                            "away the thing seen at the pixel is")
    origin, d = ray_world_at(model, pixel, pan_steps, tilt_steps)
    if depth is not None:
        depth = float(depth)
        if math.isnan(depth) or depth <= 0:
            raise PointingError(f"depth must be a positive number of metres, not {depth!r}")
        if math.isinf(depth):
            # far enough that T8's few centimetres change the answer by well under a step
            depth = 1e6
        return origin + depth * d
    if isinstance(plane, str):
        if plane != "board":
            raise PointingError(f"plane must be 'board' or (normal_world, d), not {plane!r}")
        n, off = np.array([0.0, 0.0, 1.0]), 0.0
    else:
        try:
            n, off = plane
            n = np.asarray(n, dtype=float).reshape(3)
            off = float(off)
        except (TypeError, ValueError):
            raise PointingError(f"plane must be 'board' or (normal_world (3,), d), not {plane!r}") from None
        norm = np.linalg.norm(n)
        if not np.isfinite(norm) or norm == 0:
            raise PointingError("the plane's normal must be a non-zero vector")
        n, off = n / norm, off / norm
    denom = float(n @ d)
    if abs(denom) < 1e-12:
        raise PointingError("the ray through that pixel is parallel to the plane: it never meets it")
    s = (off - float(n @ origin)) / denom
    if s <= 0:
        raise PointingError("the plane is behind the camera along the ray through that pixel")
    return origin + s * d
