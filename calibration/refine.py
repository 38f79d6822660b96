"""Joint refinement of the whole head model (what the paper's discussion asks for).

Minimises the reprojection error of every detected corner in every station,

    pixel_k ~ project(K, dist, inv(T_base_tilt(alpha_i, beta_i) @ T8) @ T6 @ P_k),
    alpha_i = pan_scale * pan_steps_i + pan_offset,  beta_i likewise        (eq. 8, 24)

over intrinsics (fx, fy, cx, cy), distortion (k1 k2 p1 p2 [k3]), both step
scales, T8 and T6 (Rodrigues vector and translation each) and, for the extended
model, the tilt axis offset d and skew s (MODEL.md, "Beyond the paper"), started
from the decoupled estimates. ``scipy.optimize.least_squares`` with a robust
loss (a few bad corners must not drag the answer); 1-sigma uncertainties from
the Jacobian at the solution, sigma^2 (J^T J)^-1.

There are no per-station unknowns (the head's angles come from its steps), so
every residual depends on every parameter and the Jacobian is dense and small
(~25 columns); finite differences on the vectorised residual are cheap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .errors import CalibrationError
from .model import HeadModel, T_base_pan, T_pan_tilt, project_cam
from .transforms import T_from_rotvec_t, invert, rotvec_t_from_T, skew

INTRINSICS = ("fx", "fy", "cx", "cy")
DISTORTION = ("k1", "k2", "p1", "p2", "k3")
HEAD = ("pan_scale", "tilt_scale", "T8_r0", "T8_r1", "T8_r2", "T8_t0", "T8_t1", "T8_t2",
        "T6_r0", "T6_r1", "T6_r2", "T6_t0", "T6_t1", "T6_t2")
AXES = ("d", "s")


def layout(*, intrinsics: bool = True, fix_k3: bool = True, fix_tangential: bool = False,
           extended: bool = True) -> tuple[str, ...]:
    """Names of the free parameters, in the order of the parameter vector."""
    names: list[str] = []
    if intrinsics:
        names += INTRINSICS
        names += [n for n in DISTORTION
                  if not (fix_k3 and n == "k3") and not (fix_tangential and n in ("p1", "p2"))]
    names += HEAD
    if extended:
        names += AXES
    return tuple(names)


def _values(model: HeadModel) -> dict[str, float]:
    r8, t8 = rotvec_t_from_T(model.T_tilt_cam)
    r6, t6 = rotvec_t_from_T(model.T_base_world)
    d = np.zeros(5)
    d[: min(5, model.dist.size)] = model.dist[:5]
    v = {"fx": model.K[0, 0], "fy": model.K[1, 1], "cx": model.K[0, 2], "cy": model.K[1, 2],
         "pan_scale": model.pan_scale, "tilt_scale": model.tilt_scale,
         "d": model.tilt_axis_offset, "s": model.tilt_axis_skew}
    v.update(zip(DISTORTION, d))
    v.update({f"T8_r{i}": r8[i] for i in range(3)} | {f"T8_t{i}": t8[i] for i in range(3)})
    v.update({f"T6_r{i}": r6[i] for i in range(3)} | {f"T6_t{i}": t6[i] for i in range(3)})
    return {k: float(x) for k, x in v.items()}


def pack(model: HeadModel, names) -> np.ndarray:
    """Parameter vector (len(names),) of ``model`` for the free parameters ``names``."""
    v = _values(model)
    return np.array([v[n] for n in names])


def unpack(x: np.ndarray, names, template: HeadModel) -> HeadModel:
    """The model with the free parameters ``names`` taken from ``x``, the rest from ``template``."""
    v = _values(template)
    v.update(zip(names, map(float, x)))
    K = np.array([[v["fx"], template.K[0, 1], v["cx"]], [0.0, v["fy"], v["cy"]], [0.0, 0.0, 1.0]])
    return template.copy(
        K=K, dist=np.array([v[n] for n in DISTORTION]),
        pan_scale=v["pan_scale"], tilt_scale=v["tilt_scale"],
        T_tilt_cam=T_from_rotvec_t([v["T8_r0"], v["T8_r1"], v["T8_r2"]], [v["T8_t0"], v["T8_t1"], v["T8_t2"]]),
        T_base_world=T_from_rotvec_t([v["T6_r0"], v["T6_r1"], v["T6_r2"]], [v["T6_t0"], v["T6_t1"], v["T6_t2"]]),
        tilt_axis_offset=v["d"], tilt_axis_skew=v["s"])


@dataclass
class RefineData:
    """Every corner of every station, flattened, plus what the parameter vector means."""

    pan_steps: np.ndarray      # (S,)
    tilt_steps: np.ndarray     # (S,)
    station: np.ndarray        # (M,) station index of each corner
    points_world: np.ndarray   # (M, 3)
    pixels: np.ndarray         # (M, 2) detected
    names: tuple[str, ...]     # free parameters (see :func:`layout`)
    template: HeadModel        # values of the fixed parameters

    @classmethod
    def from_stations(cls, stations, names, template: HeadModel) -> "RefineData":
        """From :class:`calibration.solve.Station` objects (each with a detection)."""
        obj, px, idx = [], [], []
        for i, s in enumerate(stations):
            o = np.asarray(s.detection.object_points, float).reshape(-1, 3)
            obj.append(o)
            px.append(np.asarray(s.detection.pixels, float).reshape(-1, 2))
            idx.append(np.full(len(o), i))
        return cls(np.array([s.pan_steps for s in stations], float), np.array([s.tilt_steps for s in stations], float),
                   np.concatenate(idx), np.concatenate(obj), np.concatenate(px), tuple(names), template)

    def with_names(self, names, template: HeadModel | None = None) -> "RefineData":
        return RefineData(self.pan_steps, self.tilt_steps, self.station, self.points_world, self.pixels,
                          tuple(names), self.template if template is None else template)


def predict(model: HeadModel, data: RefineData) -> np.ndarray:
    """Projected pixels (M, 2) of every corner at its station's steps."""
    pan, tilt = model.angles_from_steps(data.pan_steps, data.tilt_steps)
    T_base_cam = T_base_pan(pan) @ T_pan_tilt(tilt, model.tilt_axis_offset, model.tilt_axis_skew) @ model.T_tilt_cam
    T_cam_world = invert(T_base_cam) @ model.T_base_world             # (S, 4, 4)
    R = T_cam_world[data.station, :3, :3]
    t = T_cam_world[data.station, :3, 3]
    P = np.einsum("mij,mj->mi", R, data.points_world) + t
    # A parameter step that puts a corner behind the camera must not give a finite, wrong pixel.
    P[:, 2] = np.maximum(P[:, 2], 1e-6)
    return project_cam(P, model.K, model.dist)


def residuals(x: np.ndarray, data: RefineData) -> np.ndarray:
    """Pixel errors, predicted - detected, flattened (2M,) for parameter vector ``x``."""
    return (predict(unpack(x, data.names, data.template), data) - data.pixels).ravel()


@dataclass
class Refined:
    """The outcome of one joint refinement."""

    model: HeadModel
    names: tuple[str, ...]
    x: np.ndarray
    std: dict[str, float]        # 1-sigma per free parameter
    cov: np.ndarray              # (n, n)
    errors: np.ndarray           # (M, 2) predicted - detected pixels
    rms_px: float                # sqrt(mean(du^2 + dv^2)) over all corners
    sigma_px: float              # fitted per-coordinate noise, sqrt(sum r^2 / (2M - n))
    nfev: int
    outliers: int                # corners beyond 3 f_scale after the fit
    extra: dict = field(default_factory=dict)

    def correlation(self, a: str, b: str) -> float:
        i, j = self.names.index(a), self.names.index(b)
        return float(self.cov[i, j] / np.sqrt(self.cov[i, i] * self.cov[j, j]))

    def body_rotation_cov(self, prefix: str = "T8") -> tuple[np.ndarray, tuple[str, ...]]:
        """The covariance with ``prefix``'s Rodrigues-vector rows replaced by small rotations about
        the transform's own (body) axes, named ``{prefix}_b0..2``.

        For T8 = ``T_tilt_cam`` the body axes are the camera's: b0, b1 (about x, y) are what a
        principal point shift mimics, b2 is about the optical axis. A Rodrigues vector near 90 deg
        (a camera bolted forward) is not these angles, so its own sigmas mislead.

        Returns
        -------
        cov : (n, n), names : (n,) with the three rotation names changed
        """
        idx = [self.names.index(f"{prefix}_r{k}") for k in range(3)]
        A = np.eye(len(self.names))
        A[np.ix_(idx, idx)] = right_jacobian(self.x[idx])
        names = tuple(f"{prefix}_b{n[-1]}" if i in idx else n for i, n in enumerate(self.names))
        return A @ self.cov @ A.T, names

    def body_rotation_std_given(self, given, prefix: str = "T8") -> list[float] | None:
        """1-sigma (3,) of ``prefix``'s rotation about its body axes (see :meth:`body_rotation_cov`) had
        the parameters ``given`` been known (held fixed) in the same data; None when none of them is free.

        The conditional covariance, the inverse of the information matrix without ``given``'s rows
        and columns: what the data could say of the rotation with a separate calibration of those.
        """
        cov, names = self.body_rotation_cov(prefix)
        fixed = [i for i, n in enumerate(names) if n in set(given)]
        if not fixed:
            return None
        free = [i for i in range(len(names)) if i not in fixed]
        # On the correlation matrix: the parameters' scales (fx ~ 1e3 px, p1 ~ 1e-4) span too much for
        # inverting the covariance itself.
        d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
        info = np.linalg.inv(cov / np.outer(d, d))
        cond = np.linalg.inv(info[np.ix_(free, free)])
        sub = [names[i] for i in free]
        out = []
        for k in range(3):
            j = sub.index(f"{prefix}_b{k}")
            out.append(float(d[names.index(f"{prefix}_b{k}")] * np.sqrt(max(cond[j, j], 0.0))))
        return out


def right_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """J (3, 3) with Exp(r + dr) = Exp(r) @ Exp(J @ dr) to first order (SO(3)'s right Jacobian)."""
    r = np.asarray(rotvec, float)
    th = float(np.linalg.norm(r))
    S = skew(r)
    if th < 1e-6:
        return np.eye(3) - 0.5 * S
    return np.eye(3) - (1 - np.cos(th)) / th ** 2 * S + (th - np.sin(th)) / th ** 3 * (S @ S)


def refine(model0: HeadModel, data: RefineData, *, loss: str = "soft_l1", f_scale: float = 1.0,
           max_nfev: int = 200) -> Refined:
    """Least-squares refinement of ``data.names`` from ``model0``.

    Parameters
    ----------
    model0 : starting values (the decoupled estimates); parameters not in ``data.names`` stay at
        ``data.template``'s values
    loss, f_scale : robust loss and its scale in pixels (a corner error well under ``f_scale``
        counts quadratically, one far beyond it only linearly)
    """
    x0 = pack(model0, data.names)
    n, m = len(x0), 2 * len(data.pixels)
    if m <= n + 10:
        raise CalibrationError(f"joint refinement needs more corners than unknowns: {m // 2} corners "
                               f"for {n} parameters; add stations that see the board")
    r0 = residuals(x0, data)
    if not np.all(np.isfinite(r0)):
        raise CalibrationError("the decoupled estimates put board corners behind the camera; "
                               "the pose or hand-eye step failed")
    sol = least_squares(residuals, x0, args=(data,), loss=loss, f_scale=f_scale, x_scale="jac",
                        method="trf", max_nfev=max_nfev, xtol=1e-12, ftol=1e-12, gtol=1e-10)
    model = unpack(sol.x, data.names, data.template)
    r = residuals(sol.x, data)
    errors = r.reshape(-1, 2)
    sigma2 = float(r @ r) / max(m - n, 1)
    J = sol.jac
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = sigma2 * np.linalg.pinv(J.T @ J)
    std = {name: float(np.sqrt(max(cov[i, i], 0.0))) for i, name in enumerate(data.names)}
    rms = float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1))))
    outliers = int(np.sum(np.linalg.norm(errors, axis=1) > 3 * f_scale))
    return Refined(model, tuple(data.names), sol.x, std, cov, errors, rms, float(np.sqrt(sigma2)), int(sol.nfev),
                   outliers)


#: chi-square(2 dof) at 99 %: (d, s) closer to zero than this (in their own covariance) are noise.
AXIS_CHI2 = 9.21


def refine_with_axis_model(model0: HeadModel, data: RefineData, *, chi2: float = AXIS_CHI2, **kw):
    """Refine with the extended axes (d, s); fall back to the paper's (d = s = 0) when the data
    can't tell them from zero.

    "Can't tell" is a joint test: the Mahalanobis distance of (d, s) from 0 under their 2x2
    covariance, squared, below ``chi2`` (99 % for 2 dof; roughly |d| < 2 sigma_d and
    |s| < 2 sigma_s, without the 9 % false alarms of two separate 2-sigma tests).
    ``data.names`` should not contain "d"/"s"; they are added here.

    Returns
    -------
    (Refined, axis_model) with axis_model "extended" or "paper"; ``Refined.extra["extended"]``
    holds the extended fit's d, s, their sigmas and the test statistic either way.
    """
    base = tuple(n for n in data.names if n not in AXES)
    ext = refine(model0, data.with_names(base + AXES), **kw)
    d, s = ext.model.tilt_axis_offset, ext.model.tilt_axis_skew
    i, j = ext.names.index("d"), ext.names.index("s")
    C = ext.cov[np.ix_([i, j], [i, j])]
    v = np.array([d, s])
    stat = float(v @ np.linalg.pinv(C) @ v)
    info = {"d": d, "s": s, "std_d": ext.std["d"], "std_s": ext.std["s"], "chi2": stat, "chi2_limit": chi2}
    if stat < chi2:
        start = model0.copy(tilt_axis_offset=0.0, tilt_axis_skew=0.0)
        paper = refine(start, data.with_names(base, data.template.copy(tilt_axis_offset=0.0, tilt_axis_skew=0.0)),
                       **kw)
        paper.extra["extended"] = info
        return paper, "paper"
    ext.extra["extended"] = info
    return ext, "extended"
