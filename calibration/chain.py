"""The head model's kinematic chain as plain arithmetic: world -> base -> joint angles -> camera -> pixel.

The same steps as :class:`calibration.model.HeadModel` (MODEL.md: ``P_C = inv(T_base_tilt(pan, tilt)
@ T_tilt_cam) @ T_base_world @ P_W``, then OpenCV's distortion and K), written component by component
with nothing but arithmetic, and with their analytic derivatives along pan and tilt. So one code runs
on Python floats (one target: no numpy call overhead) and on numpy arrays (many targets at once);
``xp`` is the matching set of functions, :data:`SCALAR` or :data:`ARRAY`.

:mod:`calibration.reposition` inverts this chain (which joint angles put a point on a pixel).
"""

from __future__ import annotations

import math
import operator

import numpy as np

from .model import HeadModel, distorted_radius, tilt_axis


class ScalarMath:
    """The chain's functions on Python floats, for one target."""

    cos, sin, sqrt, acos, hypot, atan2 = math.cos, math.sin, math.sqrt, math.acos, math.hypot, math.atan2
    floor, isfinite = math.floor, math.isfinite
    any, not_ = staticmethod(bool), staticmethod(operator.not_)

    @staticmethod
    def clip(x, lo, hi):
        return lo if x < lo else hi if x > hi else x

    @staticmethod
    def maximum(a, b):
        return a if a > b else b

    @staticmethod
    def minimum(a, b):
        return a if a < b else b

    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    @staticmethod
    def pick(cond, new: tuple, old: tuple) -> tuple:
        """``new`` where ``cond`` holds, else ``old``: :meth:`where` over tuples of values."""
        return new if cond else old

    @staticmethod
    def indices(mask):
        """The targets where ``mask`` holds: the one target (``None``) or none."""
        return (None,) if mask else ()

    @staticmethod
    def at(a, i):
        return a

    @staticmethod
    def put(a, i, value):
        return value

    @staticmethod
    def ray_cam(model: HeadModel, u, v):
        """Unit camera ray (x, y, z) through pixel (u, v); the principal point's is the optical axis."""
        if u == model.K[0, 2] and v == model.K[1, 2]:
            return 0.0, 0.0, 1.0
        r = model.ray_cam(np.array([[u, v]]))[0]
        return float(r[0]), float(r[1]), float(r[2])


class ArrayMath:
    """The chain's functions on numpy arrays (N,), for N targets at once."""

    cos, sin, sqrt, acos, hypot, atan2 = np.cos, np.sin, np.sqrt, np.arccos, np.hypot, np.arctan2
    floor, isfinite = np.floor, np.isfinite
    any, not_ = staticmethod(np.any), staticmethod(np.logical_not)
    clip, maximum, minimum, where = (staticmethod(np.clip), staticmethod(np.maximum), staticmethod(np.minimum),
                                     staticmethod(np.where))

    @staticmethod
    def pick(cond, new: tuple, old: tuple) -> tuple:
        return tuple(np.where(cond, a, b) for a, b in zip(new, old))

    @staticmethod
    def indices(mask):
        return np.nonzero(mask)[0]

    @staticmethod
    def at(a, i):
        return float(a[i])

    @staticmethod
    def put(a, i, value):
        a[i] = value
        return a

    @staticmethod
    def ray_cam(model: HeadModel, u, v):
        pixels = np.stack([u, v], axis=1)
        rays = np.zeros((len(pixels), 3))
        rays[:, 2] = 1.0
        other = np.any(pixels != model.principal_point, axis=1)
        if other.any():
            rays[other] = model.ray_cam(pixels[other])
        return rays[:, 0], rays[:, 1], rays[:, 2]


SCALAR, ARRAY = ScalarMath, ArrayMath


class Chain:
    """A model's constants as plain floats, unpacked once for the inner loops."""

    def __init__(self, model: HeadModel):
        self.model = model
        T8 = model.T_tilt_cam.tolist()
        self.R8 = [row[:3] for row in T8[:3]]
        self.t8 = [row[3] for row in T8[:3]]
        u = tilt_axis(model.tilt_axis_skew)
        self.ux, self.uz = float(u[0]), float(u[2])
        self.d = float(model.tilt_axis_offset)
        K = model.K.tolist()
        self.fx, self.skew_, self.cx = K[0]
        self.fy, self.cy = K[1][1], K[1][2]
        dd = model.dist[:5].tolist() + [0.0] * 5
        self.k1, self.k2, self.p1, self.p2, self.k3 = dd[:5]
        self.pan_scale, self.tilt_scale = float(model.pan_scale), float(model.tilt_scale)
        self.pan_offset, self.tilt_offset = float(model.pan_offset), float(model.tilt_offset)
        self.principal_point = (self.cx, self.cy)
        T6 = model.T_base_world.tolist()
        self.R6 = [row[:3] for row in T6[:3]]
        self.t6 = [row[3] for row in T6[:3]]
        # Distorted normalised radii: past valid_rd the distortion turns back (the model is invalid);
        # past covered_rd the calibration's detections did not reach (extrapolated, flagged).
        r_lim = model.distortion_limit
        self.valid_rd = float(distorted_radius(r_lim, model.dist)) if math.isfinite(r_lim) else math.inf
        cov = model.extra.get("coverage") if isinstance(model.extra, dict) else None
        rc = cov.get("max_radius_norm") if isinstance(cov, dict) else None
        self.covered_rd = float(rc) if rc is not None else math.inf
        # t8 seen from the camera, for the closed-form start: R8^T t8
        self.R8t_t8 = [sum(self.R8[i][j] * self.t8[i] for i in range(3)) for j in range(3)]

    # -- steps and pixels ------------------------------------------------------------------

    def angles(self, pan_steps, tilt_steps):
        return self.pan_scale * pan_steps + self.pan_offset, self.tilt_scale * tilt_steps + self.tilt_offset

    def steps(self, pan, tilt):
        return (pan - self.pan_offset) / self.pan_scale, (tilt - self.tilt_offset) / self.tilt_scale

    def norm_radius(self, u, v):
        """Distorted normalised radius of pixel (u, v) (floats or arrays)."""
        y = (v - self.cy) / self.fy
        x = (u - self.cx - self.skew_ * y) / self.fx
        return (x * x + y * y) ** 0.5

    def beyond_model_message(self, u, v) -> str:
        """Why pixel (u, v), past the radius where the distortion turns back, is refused."""
        f = min(self.fx, self.fy)
        return (f"pixel ({u:.1f}, {v:.1f}) is {self.norm_radius(u, v) * f:.0f} px from the principal point, beyond "
                f"the {self.valid_rd * f:.0f} px where the calibrated distortion stops increasing: the model is "
                "invalid there (recalibrate with stations that put the board in the image corners)")

    # -- the forward chain -----------------------------------------------------------------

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

    # -- the closed-form inverse (start of the repositioning) -------------------------------

    def starts(self, X, Y, Z, rx, ry, rz, xp):
        """Closed-form (pan, tilt) of both branches for base point(s) and unit camera ray(s).

        The camera only rotates about (nearly) the base origin, so the point must lie on the ray at
        the depth where the ray is ``|P_base|`` from the origin (a quadratic); that fixes the point in
        the tilt frame, and the tilt then the pan follow in closed form, twice ("pan + pi with the tilt
        mirrored"). Exact for the paper's ideal axes; the tilt-axis offset only moves the start.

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


def outside_image_message(u, v, w, h) -> str:
    return f"pixel ({u:.1f}, {v:.1f}) is outside the {w}x{h} image"


def pixel_jacobian(model: HeadModel, point_world, pan: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (2,) of a world point (3,) at joint angles, and its analytic Jacobian (2, 2).

    Columns are d pixel / d pan and d pixel / d tilt, in px per radian (multiply by
    the scales for px per step).
    """
    c = Chain(model)
    X, Y, Z = c.base_from_world(*(float(v) for v in np.asarray(point_world, dtype=float).reshape(3)))
    uv, (jp, jt), _ = c.pixel_jac(X, Y, Z, float(pan), float(tilt), SCALAR)
    return np.array(uv), np.array([[jp[0], jt[0]], [jp[1], jt[1]]])
