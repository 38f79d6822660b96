"""Triangulation: the world point two or more calibrated heads see at their pixels (docs/triangulation.md).

Every head is a :class:`View`: its calibrated :class:`~calibration.model.HeadModel` (all heads in
the one world frame of the board their calibrations saw), the per-coordinate noise of its pixels
and, where the calibration recorded it, the covariance of its parameters. A head's camera pose
comes from its steps (``T_cam_world`` at ``model.angles_from_steps``).

The estimate is the optimal one: the world point minimising the weighted reprojection error

    sum_h |pixel_h - project(K_h, dist_h, T_cam_world_h @ X)|^2 / sigma_h^2

through each lens's distortion, by Levenberg-Marquardt on the three coordinates (analytic
Jacobian), started from the midpoint of the undistorted rays (the point nearest all of them in
the least-squares sense). Its covariance, to first order, is

    Sigma_X = G Sigma_e G^T,   G = (J^T W J)^-1 J^T W,
    Sigma_e = diag(sigma_h^2) + J_theta Sigma_theta J_theta^T     (pixel noise + calibration error)

with ``J`` the pixels' Jacobian in X and ``J_theta`` (finite differences) in each head's
calibration parameters. The residual ``r = (I - J G) e`` then has the covariance
``(I - J G) Sigma_e (I - J G)^T`` of rank 2H - 3, and ``r^T Sigma_r^+ r`` is chi-square with
2H - 3 degrees of freedom when the pixels really are one point: the test that refuses rays that
miss each other.

Refusals (:class:`~calibration.errors.PointingError`, naming the heads): a pixel outside its
image or where its lens model folds back; rays nearly parallel (no pair of lines crossing at
``min_angle_deg`` or more); the point behind a camera; residuals beyond the chi-square quantile.

What a head brings (its :class:`~calibration.head_views.View`, the noise assumed of its pixels) is
:mod:`calibration.head_views`; one head's pixel seen from another (the epipolar curve, where to aim
along a ray) is :mod:`calibration.epipolar`.

Radians and metres; pixels (u, v) as OpenCV's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2 as _chi2

from . import refine
from .errors import ConfigError, PointingError
from .head_views import View
from .model import HeadModel, distorted_radius, project_cam
from .transforms import matrix_from_rotvec, rotvec_t_from_T

#: two lines crossing at less than this (degrees) fix the depth too poorly to call it a point
MIN_ANGLE_DEG = 1.0
#: the chi-square test refuses residuals this improbable for one point (1 - confidence)
CONFIDENCE = 0.999
#: a point nearer a camera centre than this (m), or behind it, is no observation
MIN_RANGE_M = 1e-3
MAX_ITER = 30
METHOD = ("levenberg-marquardt on the reprojection error through each lens's distortion, "
          "from the midpoint of the undistorted rays")


# -- camera geometry, vectorised ------------------------------------------------------------------

def T_cam_world_at(model: HeadModel, steps) -> np.ndarray:
    """Camera poses (N, 4, 4) of ``model`` at ``steps`` (N, 2) (pan, tilt step counts)."""
    steps = np.asarray(steps, dtype=float).reshape(-1, 2)
    pan, tilt = model.angles_from_steps(steps[:, 0], steps[:, 1])
    return model.T_cam_world(pan, tilt)


def _dist5(dist) -> np.ndarray:
    d = np.zeros(5)
    dd = np.asarray(dist, dtype=float).ravel()[:5]
    d[: len(dd)] = dd
    return d


def project_and_jacobian(points_cam: np.ndarray, K: np.ndarray, dist) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of camera-frame points (N, 3) and their Jacobian d pixel / d point_cam (N, 2, 3).

    OpenCV's model with k1 k2 p1 p2 k3 (:func:`calibration.model.project_cam`), differentiated.
    """
    P = np.asarray(points_cam, dtype=float)
    k1, k2, p1, p2, k3 = _dist5(dist)
    z = P[..., 2]
    x, y = P[..., 0] / z, P[..., 1] / z
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)          # d rad / d r2
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    dxd_dx = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
    dxd_dy = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dx = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dy = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
    K = np.asarray(K, dtype=float)
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    uv = np.stack([fx * xd + s * yd + cx, fy * yd + cy], axis=-1)
    # d(x, y)/dP = [[1/z, 0, -x/z], [0, 1/z, -y/z]]
    inv_z = 1.0 / z
    dn = np.zeros(P.shape[:-1] + (2, 3))
    dn[..., 0, 0] = inv_z
    dn[..., 0, 2] = -x * inv_z
    dn[..., 1, 1] = inv_z
    dn[..., 1, 2] = -y * inv_z
    dd = np.empty(P.shape[:-1] + (2, 2))
    dd[..., 0, 0] = fx * dxd_dx + s * dyd_dx
    dd[..., 0, 1] = fx * dxd_dy + s * dyd_dy
    dd[..., 1, 0] = fy * dyd_dx
    dd[..., 1, 1] = fy * dyd_dy
    return uv, dd @ dn


def _pixels_at(model: HeadModel, points_world: np.ndarray, T_cam_world: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of points (N, 3) through poses (N, 4, 4), unmasked (for differences)."""
    P = np.einsum("nij,nj->ni", T_cam_world[:, :3, :3], points_world) + T_cam_world[:, :3, 3]
    return project_cam(P, model.K, model.dist)


def pixel_valid(model: HeadModel, pixels: np.ndarray) -> np.ndarray:
    """(N,) whether pixels (N, 2) lie in the image and inside the radius where the lens model is monotonic."""
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    w, h = model.image_size
    ok = np.isfinite(px).all(axis=1)
    with np.errstate(invalid="ignore"):
        ok &= (px[:, 0] >= -0.5) & (px[:, 0] <= w - 0.5) & (px[:, 1] >= -0.5) & (px[:, 1] <= h - 0.5)
    r_max = model.distortion_limit
    if np.isfinite(r_max):
        K = model.K
        yd = (px[:, 1] - K[1, 2]) / K[1, 1]
        xd = (px[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        with np.errstate(invalid="ignore"):
            ok &= np.hypot(xd, yd) < float(distorted_radius(r_max, model.dist))
    return ok


def midpoint(origins_world: np.ndarray, directions_world: np.ndarray) -> np.ndarray:
    """The point (..., 3) nearest, in the least-squares sense, all lines origin + s * direction.

    ``origins_world``, ``directions_world`` (..., H, 3), directions unit. For two lines it is the
    midpoint of their common perpendicular; minimises ``sum_h |(I - d_h d_h^T)(X - o_h)|^2``.
    """
    o = np.asarray(origins_world, dtype=float)
    d = np.asarray(directions_world, dtype=float)
    Pm = np.eye(3) - d[..., :, None] * d[..., None, :]            # (..., H, 3, 3) projections off the lines
    A = Pm.sum(axis=-3)
    b = np.einsum("...hij,...hj->...i", Pm, o)
    return np.linalg.solve(A, b[..., None])[..., 0]


def line_angle_deg(directions_world: np.ndarray) -> np.ndarray:
    """Widest angle (..., ) in degrees between any two of the lines with directions (..., H, 3).

    An angle between lines, in [0, 90]: two rays facing each other along one line are as useless
    for depth as two parallel ones.
    """
    d = np.asarray(directions_world, dtype=float)
    H = d.shape[-2]
    best = np.zeros(d.shape[:-2])
    for i in range(H):
        for j in range(i + 1, H):
            s = np.linalg.norm(np.cross(d[..., i, :], d[..., j, :]), axis=-1)
            best = np.maximum(best, np.degrees(np.arcsin(np.clip(s, 0.0, 1.0))))
    return best


# -- the batch solver -----------------------------------------------------------------------------

@dataclass
class Points:
    """:func:`triangulate_points`' answer: arrays over N points seen by H views.

    ``covariance = covariance_pixels + covariance_calibration`` (N, 3, 3), metres squared;
    ``residuals`` observed - predicted pixels (N, H, 2); ``chi2`` (N,) with ``dof`` = 2H - 3;
    ``angle_deg`` (N,) the widest crossing of the observed rays; ``depth`` (N, H) the estimate's z
    in each camera; ``linear`` (N, 3) the midpoint start; ``valid`` (N, H) pixel inside its image and
    lens model; ``behind`` (N, H) the midpoint or the estimate behind (or at) that camera.
    """
    world: np.ndarray
    covariance: np.ndarray
    covariance_pixels: np.ndarray
    covariance_calibration: np.ndarray
    residuals: np.ndarray
    chi2: np.ndarray
    dof: int
    angle_deg: np.ndarray
    depth: np.ndarray
    linear: np.ndarray
    valid: np.ndarray
    behind: np.ndarray
    iterations: np.ndarray
    sigma_px: np.ndarray                  # (H,)
    heads: tuple[str, ...]

    def chi2_limit(self, confidence: float = CONFIDENCE) -> float:
        return float(_chi2.ppf(confidence, self.dof)) if self.dof > 0 else math.inf

    def mahalanobis2(self, truth_world: np.ndarray) -> np.ndarray:
        """(N,) squared Mahalanobis distance of true points (N, 3) under the reported covariance."""
        e = np.asarray(truth_world, float) - self.world
        return np.einsum("ni,ni->n", e, np.linalg.solve(self.covariance, e[..., None])[..., 0])


def _residuals_and_jacobian(X, views, T_cw, obs):
    """Observed - predicted (N, H, 2), d predicted / dX (N, H, 2, 3), z in each camera (N, H)."""
    N, H = obs.shape[:2]
    r = np.empty((N, H, 2))
    J = np.empty((N, H, 2, 3))
    z = np.empty((N, H))
    for h, v in enumerate(views):
        R, t = T_cw[h][:, :3, :3], T_cw[h][:, :3, 3]
        P = np.einsum("nij,nj->ni", R, X) + t
        z[:, h] = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv, Jc = project_and_jacobian(P, v.model.K, v.model.dist)
        r[:, h] = obs[:, h] - uv
        J[:, h] = Jc @ R
    return r, J, z


def _cost(r, w, z):
    c = np.einsum("nhk,nh->n", r * r, w)
    return np.where((z > MIN_RANGE_M).all(axis=1) & np.isfinite(c), c, np.inf)


def _with_parameter(model: HeadModel, name: str, value: float, rotvecs: dict) -> HeadModel:
    """``model`` with one of refine's parameters (:func:`calibration.refine.pack`'s names) set to ``value``.

    ``rotvecs`` holds the model's T8 and T6 Rodrigues vectors (``{"T8": r8, "T6": r6}``), computed once.
    """
    if name in ("fx", "fy", "cx", "cy"):
        K = model.K.copy()
        K[{"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}[name]] = value
        return model.copy(K=K)
    if name in refine.DISTORTION:
        d = _dist5(model.dist)
        d[refine.DISTORTION.index(name)] = value
        return model.copy(dist=d)
    if name in ("pan_scale", "tilt_scale"):
        return model.copy(**{name: value})
    if name in ("d", "s"):
        return model.copy(**{"tilt_axis_offset" if name == "d" else "tilt_axis_skew": value})
    which, part, i = name[:2], name[3], int(name[4])
    attr = "T_tilt_cam" if which == "T8" else "T_base_world"
    T = getattr(model, attr).copy()
    if part == "t":
        T[i, 3] = value
    else:
        r = rotvecs[which].copy()
        r[i] = value
        T[:3, :3] = matrix_from_rotvec(r)
    return model.copy(**{attr: T})


def _calibration_jacobian(view: View, X, steps_h) -> np.ndarray:
    """d predicted pixel / d calibration parameter (N, 2, n) by central differences of one sigma."""
    pc = view.calibration
    model = view.model
    theta = refine.pack(model, pc.names)
    rotvecs = {"T8": rotvec_t_from_T(model.T_tilt_cam)[0], "T6": rotvec_t_from_T(model.T_base_world)[0]}
    T_cw = T_cam_world_at(model, steps_h)
    P_cam = np.einsum("nij,nj->ni", T_cw[:, :3, :3], X) + T_cw[:, :3, 3]
    out = np.zeros((len(X), 2, len(pc.names)))
    for i, (name, hstep) in enumerate(zip(pc.names, pc.std)):
        if not hstep > 0:
            continue
        pix = []
        for sgn in (1.0, -1.0):
            m = _with_parameter(model, name, theta[i] + sgn * hstep, rotvecs)
            if name in refine.INTRINSICS or name in refine.DISTORTION:    # the pose stays
                pix.append(project_cam(P_cam, m.K, m.dist))
            else:
                pix.append(_pixels_at(m, X, T_cam_world_at(m, steps_h)))
        out[:, :, i] = (pix[0] - pix[1]) / (2.0 * hstep)
    return out


def pixels_at_steps(model: HeadModel, points_world, steps) -> np.ndarray:
    """Pixels (N, 2) of points (N, 3), point n seen with the head at ``steps[n]`` (N, 2); NaN behind the camera
    or beyond where the lens model is valid (as :meth:`HeadModel.project`)."""
    X = np.asarray(points_world, dtype=float).reshape(-1, 3)
    T = T_cam_world_at(model, np.broadcast_to(np.asarray(steps, dtype=float), (len(X), 2)))
    P = np.einsum("nij,nj->ni", T[:, :3, :3], X) + T[:, :3, 3]
    ok = P[:, 2] > 0
    r_max = model.distortion_limit
    if np.isfinite(r_max):
        with np.errstate(invalid="ignore", divide="ignore"):
            ok &= np.hypot(P[:, 0], P[:, 1]) < r_max * P[:, 2]
    return project_cam(np.where(ok[:, None], P, np.nan), model.K, model.dist)


def triangulate_points(views, pixels, steps, *, max_iter: int = MAX_ITER) -> Points:
    """Triangulate N points, each seen by every one of the H views.

    Parameters
    ----------
    views : sequence of H :class:`View` (H >= 2), all in one world frame
    pixels : (N, H, 2) or (H, 2) observed pixels, view h's in column h
    steps : (N, H, 2) or (H, 2) each view's (pan, tilt) step counts when its pixel was seen

    Returns
    -------
    Points, with no refusal applied (see :func:`refusal` / :func:`triangulate`); where a view's
    pixel is not valid, or the rays give no finite start, the numbers are NaN.
    """
    views = list(views)
    H = len(views)
    if H < 2:
        raise ConfigError(f"triangulation needs two or more heads' pixels, got {H}", "observations")
    obs = np.asarray(pixels, dtype=float)
    if obs.ndim == 2:
        obs = obs[None]
    N = obs.shape[0]
    if obs.shape != (N, H, 2):
        raise ConfigError(f"pixels must be (N, {H}, 2), not {np.shape(pixels)}", "pixels")
    st = np.broadcast_to(np.asarray(steps, dtype=float), (N, H, 2)) if np.ndim(steps) == 3 else \
        np.broadcast_to(np.asarray(steps, dtype=float)[None], (N, H, 2))
    sigma = np.array([float(v.sigma_px) for v in views])
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise ConfigError(f"every view's sigma_px must be positive, got {sigma.tolist()}", "sigma_px")

    T_cw = [T_cam_world_at(v.model, st[:, h]) for h, v in enumerate(views)]
    valid = np.stack([pixel_valid(v.model, obs[:, h]) for h, v in enumerate(views)], axis=1)

    # 1. the midpoint of the undistorted rays
    origins = np.empty((N, H, 3))
    dirs = np.full((N, H, 3), np.nan)
    for h, v in enumerate(views):
        T_wc = np.linalg.inv(T_cw[h])
        origins[:, h] = T_wc[:, :3, 3]
        ok = valid[:, h]
        if ok.any():
            ray_cam = v.model.ray_cam(obs[ok, h])
            dirs[ok, h] = np.einsum("nij,nj->ni", T_wc[ok, :3, :3], ray_cam)
    angle = line_angle_deg(np.where(np.isfinite(dirs), dirs, 0.0))
    usable = valid.all(axis=1)
    X0 = np.full((N, 3), np.nan)
    if usable.any():
        with np.errstate(invalid="ignore"):
            try:
                X0[usable] = midpoint(origins[usable], dirs[usable])
            except np.linalg.LinAlgError:     # exactly parallel somewhere: one at a time
                for n in np.flatnonzero(usable):
                    try:
                        X0[n] = midpoint(origins[n], dirs[n])
                    except np.linalg.LinAlgError:
                        pass
    lam = np.einsum("nhi,nhi->nh", X0[:, None, :] - origins, dirs)
    behind_linear = ~(lam > MIN_RANGE_M)

    # 2. Levenberg-Marquardt on the three coordinates
    w = np.broadcast_to(1.0 / sigma ** 2, (N, H))
    X = X0.copy()
    run = usable & np.isfinite(X0).all(axis=1) & ~behind_linear.any(axis=1)
    iters = np.zeros(N, dtype=int)
    if run.any():
        idx = np.flatnonzero(run)
        Xa = X[idx]
        Ta = [T[idx] for T in T_cw]
        oa, wa = obs[idx], w[idx]
        r, J, z = _residuals_and_jacobian(Xa, views, Ta, oa)
        cost = _cost(r, wa, z)
        damp = np.full(len(idx), 1e-3)
        active = np.isfinite(cost)
        for it in range(max_iter):
            if not active.any():
                break
            iters[idx[active]] += 1
            A = np.einsum("nhki,nh,nhkj->nij", J, wa, J)
            g = np.einsum("nhki,nh,nhk->ni", J, wa, r)      # -gradient / 2 (r is observed - predicted)
            Ad = A + damp[:, None, None] * np.einsum("nii->ni", A)[:, :, None] * np.eye(3)
            with np.errstate(invalid="ignore"):
                try:
                    dX = np.linalg.solve(Ad, g[..., None])[..., 0]
                except np.linalg.LinAlgError:
                    dX = np.einsum("nij,nj->ni", np.linalg.pinv(Ad), g)
            dX[~active] = 0.0
            Xn = Xa + dX
            rn, Jn, zn = _residuals_and_jacobian(Xn, views, Ta, oa)
            cn = _cost(rn, wa, zn)
            better = active & (cn <= cost)
            Xa = np.where(better[:, None], Xn, Xa)
            r = np.where(better[:, None, None], rn, r)
            J = np.where(better[:, None, None, None], Jn, J)
            z = np.where(better[:, None], zn, z)
            small = np.linalg.norm(dX, axis=1) <= 1e-10 * (1.0 + np.linalg.norm(Xa, axis=1))
            settled = better & ((cost - cn) <= 1e-12 * (1.0 + cost))
            cost = np.where(better, cn, cost)
            damp = np.where(better, np.maximum(damp * 0.1, 1e-9), damp * 10.0)
            active &= ~(small | settled | (damp > 1e9))
        X[idx] = Xa

    # 3. covariance and the residual test
    r, J, z = _residuals_and_jacobian(np.where(np.isfinite(X), X, 0.0), views, T_cw, obs)
    J2 = J.reshape(N, 2 * H, 3)
    W2 = np.repeat(w, 2, axis=1)                                   # (N, 2H)
    noise = np.repeat(np.broadcast_to(sigma ** 2, (N, H)), 2, axis=1)
    S_cal = np.zeros((N, 2 * H, 2 * H))
    groups: dict[str, list[int]] = {}
    for h, v in enumerate(views):
        groups.setdefault(v.head, []).append(h)
    Xs = np.where(np.isfinite(X), X, 0.0)
    for head, hs in groups.items():
        v = views[hs[0]]
        if v.calibration is None:
            continue
        Jt = np.concatenate([_calibration_jacobian(views[h], Xs, st[:, h]) for h in hs], axis=1)
        rows = np.concatenate([[2 * h, 2 * h + 1] for h in hs])
        S_cal[np.ix_(np.arange(N), rows, rows)] += Jt @ v.calibration.matrix @ np.swapaxes(Jt, 1, 2)
    with np.errstate(invalid="ignore"):
        A = np.einsum("nki,nk,nkj->nij", J2, W2, J2)
        bad = ~np.isfinite(A).all(axis=(1, 2))
        A[bad] = np.eye(3)
        try:
            Ainv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            Ainv = np.linalg.pinv(A)
        G = Ainv @ (np.swapaxes(J2, 1, 2) * W2[:, None, :])        # (N, 3, 2H)
        cov_pix = G @ (noise[:, :, None] * np.swapaxes(G, 1, 2))
        cov_cal = G @ S_cal @ np.swapaxes(G, 1, 2)
        M = np.eye(2 * H) - J2 @ G
        S_e = S_cal + noise[:, :, None] * np.eye(2 * H)
        S_r = M @ S_e @ np.swapaxes(M, 1, 2)
        dof = 2 * H - 3
        ev, V = np.linalg.eigh(0.5 * (S_r + np.swapaxes(S_r, 1, 2)))
        ev, V = ev[:, -dof:], V[:, :, -dof:]
        proj = np.einsum("nkd,nk->nd", V, r.reshape(N, 2 * H))
        chi2 = np.sum(proj ** 2 / np.maximum(ev, 1e-300), axis=1)
    lost = ~np.isfinite(X).all(axis=1) | bad
    for a in (cov_pix, cov_cal):
        a[lost] = np.nan
    chi2[lost] = np.nan
    r[lost] = np.nan
    z[lost] = np.nan
    behind = behind_linear | ~(z > MIN_RANGE_M)
    return Points(world=X, covariance=cov_pix + cov_cal, covariance_pixels=cov_pix, covariance_calibration=cov_cal,
                  residuals=r, chi2=chi2, dof=dof, angle_deg=angle, depth=z, linear=X0, valid=valid,
                  behind=behind, iterations=iters, sigma_px=sigma, heads=tuple(v.head for v in views))


# -- one point, with its refusals -------------------------------------------------------------------

def _names(heads) -> str:
    """'head a', 'heads a and b', 'heads a, b and c' (each head once)."""
    heads = list(dict.fromkeys(heads))
    if len(heads) == 1:
        return f"head {heads[0]}"
    return "heads " + ", ".join(heads[:-1]) + " and " + heads[-1]


def refusal(points: Points, i: int = 0, *, min_angle_deg: float = MIN_ANGLE_DEG,
            confidence: float = CONFIDENCE) -> str | None:
    """Why point ``i`` is no triangulation (a message naming the heads), or None when it is one."""
    heads = points.heads
    bad = [heads[h] for h in np.flatnonzero(~points.valid[i])]
    if bad:
        return (f"the pixel of {_names(bad)} is outside its image or "
                "where its lens model is not valid")
    if not points.angle_deg[i] >= min_angle_deg:
        return (f"the rays of {_names(heads)} are nearly parallel (they cross at {points.angle_deg[i]:.2f} "
                f"deg at most, less than {min_angle_deg:g} deg): the depth along them is undetermined; use heads "
                "farther apart, or a target nearer them")
    behind = [heads[h] for h in np.flatnonzero(points.behind[i])]
    if behind:
        return (f"the rays meet behind {_names(behind)}: those pixels "
                "are not of one point in front of every camera (a different target, or a calibration from "
                "another place)")
    if not np.isfinite(points.world[i]).all():
        return f"the rays of {_names(heads)} give no finite point"
    limit = points.chi2_limit(confidence)
    if not points.chi2[i] <= limit:
        res = np.linalg.norm(points.residuals[i], axis=1)
        worst = sorted(range(len(heads)), key=lambda h: -res[h] / points.sigma_px[h])
        each = ", ".join(f"{heads[h]} {res[h]:.2f} px (noise {points.sigma_px[h]:.2f} px)" for h in worst)
        return (f"the rays of {_names(heads)} miss each other by more than the noise allows: residuals "
                f"{each}; chi-square {points.chi2[i]:.1f} > {limit:.1f} ({points.dof} dof, {100 * confidence:g} %). "
                "The pixels are not of the same target, or a head moved since its calibration")
    return None


@dataclass(frozen=True)
class Triangulation:
    """One triangulated point (world frame, metres) and how well it is known."""
    world: np.ndarray                     # (3,)
    covariance: np.ndarray                # (3, 3) m^2, pixel noise + calibrations
    covariance_pixels: np.ndarray         # (3, 3)
    covariance_calibration: np.ndarray    # (3, 3)
    residuals: np.ndarray                 # (H, 2) observed - predicted px
    chi2: float
    dof: int
    chi2_limit: float
    angle_deg: float
    ranges_m: np.ndarray                  # (H,) distance from each camera centre
    linear: np.ndarray                    # (3,) the midpoint start
    iterations: int
    heads: tuple[str, ...]
    sigma_px: np.ndarray                  # (H,)
    calibration_uncertainty: tuple[str, ...] = field(default=())   # per view: "covariance", "sigmas", "none"

    @property
    def residuals_px(self) -> np.ndarray:
        return np.linalg.norm(self.residuals, axis=1)

    @property
    def std_m(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    def as_dict(self) -> dict:
        """The REST answer (spec section 8), with the extras after the spec's four keys."""
        def m(a):
            return [[float(x) for x in row] for row in a]
        return {"world": [float(x) for x in self.world], "covariance": m(self.covariance),
                "residuals_px": [float(x) for x in self.residuals_px], "method": METHOD,
                "std_m": [float(x) for x in self.std_m],
                "covariance_pixels": m(self.covariance_pixels),
                "covariance_calibration": m(self.covariance_calibration),
                "residuals": m(self.residuals), "chi2": float(self.chi2), "dof": int(self.dof),
                "chi2_limit": float(self.chi2_limit), "angle_deg": float(self.angle_deg),
                "ranges_m": [float(x) for x in self.ranges_m], "linear": [float(x) for x in self.linear],
                "iterations": int(self.iterations), "heads": list(self.heads),
                "sigma_px": [float(x) for x in self.sigma_px],
                "calibration_uncertainty": list(self.calibration_uncertainty)}


def triangulate(views, pixels, steps, *, min_angle_deg: float = MIN_ANGLE_DEG,
                confidence: float = CONFIDENCE) -> Triangulation:
    """The world point H >= 2 views see at ``pixels`` (H, 2) with the heads at ``steps`` (H, 2).

    Raises
    ------
    PointingError naming the heads: a pixel outside its image or lens model, rays nearly parallel,
    the point behind a camera, residuals the noise can't explain (chi-square at ``confidence``).
    ConfigError: fewer than two views, wrong shapes, a non-positive sigma.
    """
    views = list(views)
    px = np.asarray(pixels, dtype=float)
    st = np.asarray(steps, dtype=float)
    if px.shape != (len(views), 2) or st.shape != (len(views), 2):
        raise ConfigError(f"pixels and steps must be ({len(views)}, 2), not {px.shape} and {st.shape}", "pixels")
    pts = triangulate_points(views, px[None], st[None])
    why = refusal(pts, 0, min_angle_deg=min_angle_deg, confidence=confidence)
    if why is not None:
        raise PointingError(why)
    X = pts.world[0]
    ranges = np.array([np.linalg.norm(X - np.linalg.inv(T_cam_world_at(v.model, st[h]))[0, :3, 3])
                       for h, v in enumerate(views)])
    return Triangulation(world=X, covariance=pts.covariance[0], covariance_pixels=pts.covariance_pixels[0],
                         covariance_calibration=pts.covariance_calibration[0], residuals=pts.residuals[0],
                         chi2=float(pts.chi2[0]), dof=pts.dof, chi2_limit=pts.chi2_limit(confidence),
                         angle_deg=float(pts.angle_deg[0]), ranges_m=ranges, linear=pts.linear[0],
                         iterations=int(pts.iterations[0]), heads=pts.heads, sigma_px=pts.sigma_px,
                         calibration_uncertainty=tuple("none" if v.calibration is None else v.calibration.source
                                                       for v in views))
