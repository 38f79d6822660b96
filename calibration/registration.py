"""Registration: re-tie a moved head to the world (the board as it lies now).

A head that was moved (re-mounted, knocked on its stand, carried to the next room) keeps its lens
(K, dist), its step maps (eq. 8), T8 (``T_tilt_cam``) and its axis model; only T6
(``T_base_world``, where its base stands in the world) is stale. A registration estimates T6 alone
from a few stations:

1. the start: each station's camera pose T1 by PnP (:func:`calibration.pose.estimate_pose`) with the
   kept intrinsics, composed with the known chain, ``T6_i = T_base_tilt(pan_i, tilt_i) @ T8 @ T1_i``,
   averaged (chordal mean rotation, mean translation);
2. least squares on T6's six numbers (Rodrigues vector, translation) over every corner of every
   station, through the whole model (:mod:`calibration.refine` with only T6 free, robust loss).

Its covariance ``sigma^2 (J^T J)^-1`` is conditional on the rest of the model being exact; a
calibration that carries its own covariance gets it carried into T6 as well
(:func:`registered_result`): the new T6 absorbs the errors of the parameters it was fitted through.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import pose
from .errors import CalibrationError, ConfigError
from .handeye import T_base_world_from_stations
from .model import HeadModel
from .refine import RefineData, refine, residuals
from .result import utc_now_iso
from .transforms import invert, rotation_error_rad

T6_NAMES = ("T6_r0", "T6_r1", "T6_r2", "T6_t0", "T6_t1", "T6_t2")
#: a station counts when it sees this many corners (a pose from fewer is too weak to start from)
MIN_CORNERS = 8
#: fewest usable stations: one pose fixes T6, a second checks it and halves the noise
MIN_STATIONS = 2
#: the stations a registration run plans (the issue: "a few stations")
MIN_PLANNED, MAX_PLANNED, DEFAULT_PLANNED = 3, 6, 4


@dataclass
class Registration:
    """A registration's outcome: the new T6 and how well the stations determine it."""

    T_base_world: np.ndarray          # (4, 4) world to base, the new T6
    covariance: np.ndarray            # (6, 6) of T6_NAMES, the rest of the model held exact
    rms_px: float                     # RMS corner distance under the registered model
    sigma_px: float                   # fitted per-coordinate noise
    corners: int                      # corners used
    stations: list[int]               # indices (into the input) of the stations used
    station_rms_px: list[float]       # per used station
    skipped: dict[int, str]           # index -> why a station was not used
    start_spread_deg: float           # per-station T6 estimates from PnP: largest turn from their mean
    start_spread_m: float             # ... largest shift from their mean
    moved_deg: float                  # the new T6 against the model's old one: turn, degrees
    moved_m: float                    # ... and shift of the base's origin in the world, metres
    model: HeadModel                  # the model with the new T6
    outliers: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def std(self) -> dict[str, float]:
        return {n: float(np.sqrt(max(self.covariance[i, i], 0.0))) for i, n in enumerate(T6_NAMES)}

    def as_dict(self) -> dict:
        std = self.std
        return {"rms_px": self.rms_px, "sigma_px": self.sigma_px, "corners": self.corners,
                "stations": list(self.stations), "station_rms_px": list(self.station_rms_px),
                "skipped": {str(k): v for k, v in self.skipped.items()},
                "start_spread_deg": self.start_spread_deg, "start_spread_m": self.start_spread_m,
                "moved_deg": self.moved_deg, "moved_m": self.moved_m, "outliers": self.outliers,
                "T_base_world_rotvec_std": [std[f"T6_r{i}"] for i in range(3)],
                "T_base_world_t_std": [std[f"T6_t{i}"] for i in range(3)],
                "covariance": {"parameters": list(T6_NAMES),
                               "matrix": [[float(v) for v in row] for row in self.covariance]}}


def register(model: HeadModel, stations, *, min_corners: int = MIN_CORNERS,
             min_stations: int = MIN_STATIONS) -> Registration:
    """T_base_world of ``model``'s head from ``stations``, everything else of ``model`` kept.

    Parameters
    ----------
    model : the head's calibration (its T6 is only compared with, never a start)
    stations : sequence of :class:`calibration.solve.Station` (commanded steps + board detection)
    min_corners : a station seeing fewer corners is skipped
    min_stations : fewest usable stations

    Raises
    ------
    CalibrationError
        too few stations seeing the board with enough corners (naming how many did and what to do),
        or too few corners in all for six unknowns.
    """
    stations = list(stations)
    skipped: dict[int, str] = {}
    poses: dict[int, pose.Pose] = {}
    for i, s in enumerate(stations):
        n = 0 if s.detection is None else len(np.asarray(s.detection.pixels).reshape(-1, 2))
        if n < min_corners:
            skipped[i] = f"{n} board corners seen, fewer than {min_corners}"
            continue
        try:
            poses[i] = pose.estimate_pose(s.detection, model.K, model.dist)
        except CalibrationError as e:
            skipped[i] = f"no camera pose: {e}"
    used = sorted(poses)
    if len(used) < min_stations:
        why = "; ".join(f"station {i}: {r}" for i, r in skipped.items()) or "no stations given"
        raise CalibrationError(
            f"registration needs at least {min_stations} stations that each see {min_corners} or more board "
            f"corners, got {len(used)} of {len(stations)} ({why}): point the head at the board where it lies "
            "now, or move the board into view")
    ps = np.array([stations[i].pan_steps for i in used], float)
    ts = np.array([stations[i].tilt_steps for i in used], float)
    pan, tilt = model.angles_from_steps(ps, ts)
    T1 = np.array([poses[i].T_cam_world for i in used])
    T6_0, _, spread = T_base_world_from_stations(model.T_base_tilt(pan, tilt), model.T_tilt_cam, T1)

    chosen = [stations[i] for i in used]
    data = RefineData.from_stations(chosen, T6_NAMES, model)
    if 2 * len(data.pixels) <= len(T6_NAMES) + 10:
        raise CalibrationError(f"registration needs more corners: {len(data.pixels)} corners for 6 unknowns; "
                               "add stations that see more of the board")
    fit = refine(model.copy(T_base_world=T6_0), data)
    e2 = np.sum(fit.errors ** 2, axis=1)
    st_rms = np.sqrt(np.bincount(data.station, weights=e2, minlength=len(used))
                     / np.maximum(np.bincount(data.station, minlength=len(used)), 1))
    # only T6 from the fit: refine's unpack re-builds every transform from its Rodrigues vector, which
    # would change T8 in its last bits
    new = model.copy(T_base_world=fit.model.T_base_world.copy())
    old_base_in_world = invert(model.T_base_world)[:3, 3]
    new_base_in_world = invert(new.T_base_world)[:3, 3]
    return Registration(
        T_base_world=new.T_base_world.copy(), covariance=np.asarray(fit.cov, float), rms_px=fit.rms_px,
        sigma_px=fit.sigma_px, corners=int(len(data.pixels)), stations=[int(i) for i in used],
        station_rms_px=[float(v) for v in st_rms], skipped=skipped,
        start_spread_deg=float(np.degrees(spread[:, 0].max())), start_spread_m=float(spread[:, 1].max()),
        moved_deg=float(np.degrees(rotation_error_rad(new.T_base_world[:3, :3], model.T_base_world[:3, :3]))),
        moved_m=float(np.linalg.norm(new_base_in_world - old_base_in_world)), model=new, outliers=fit.outliers, extra={"data": data})


# -- the plan -----------------------------------------------------------------------------

def plan_registration(model: HeadModel, board, stations: int = DEFAULT_PLANNED, *, pan_limits=None,
                      tilt_limits=None, spread: float = 0.45) -> list[tuple[int, int]]:
    """Step positions (pan_steps, tilt_steps) that put the board across the image as ``model`` sees it.

    For the stations after the first (``model`` then holds the first station's provisional T6, so it
    sees the board where it lies now): the board centred, then moved ``spread`` of the half image
    towards the image's corners (:func:`calibration.verify.plan_verification`'s targets).

    Raises
    ------
    ConfigError : ``stations`` outside 1..MAX_PLANNED - 1 (key "stations").
    CalibrationError : the model puts the board in no view within the limits.
    """
    from .verify import MIN_STATIONS as VERIFY_MIN, plan_verification
    if isinstance(stations, bool) or not isinstance(stations, int) or not 1 <= stations < MAX_PLANNED:
        raise ConfigError(f"a registration plans 1 to {MAX_PLANNED - 1} stations after its first, not {stations!r}",
                          "stations")
    steps = plan_verification(model, board, max(VERIFY_MIN, stations), pan_limits=pan_limits,
                              tilt_limits=tilt_limits, spread=spread)
    return steps[:stations]


def check_station_count(stations) -> int:
    """The number of stations a registration run takes, refused unless MIN_PLANNED..MAX_PLANNED."""
    if stations is None:
        return DEFAULT_PLANNED
    if isinstance(stations, bool) or not isinstance(stations, int) or not MIN_PLANNED <= stations <= MAX_PLANNED:
        raise ConfigError(f"a registration takes {MIN_PLANNED} to {MAX_PLANNED} stations, not {stations!r}",
                          "stations")
    return stations


# -- the result ---------------------------------------------------------------------------

def registered_result(result: dict, reg: Registration, *, registered_from: str | None = None,
                      created: str | None = None) -> dict:
    """The calibration ``result`` (spec section 4) with ``reg``'s T_base_world, and the record of it.

    Everything else of the calibration is kept. Its ``covariance`` (when it has one, refine's names)
    gets the new T6's rows: ``Sigma_66 = Sigma_reg + G Sigma_oo G^T``, ``Sigma_6o = G Sigma_oo``, with
    ``G = d T6 / d others = -(J6^T J6)^-1 J6^T Jo`` at the registration's corners, so the new T6
    carries the errors of the lens and chain it was fitted through (triangulation propagates them).
    Its ``uncertainty`` T6 sigmas are updated to match.
    """
    out = dict(result)
    out["T_base_world"] = [[float(v) for v in row] for row in reg.T_base_world]
    out["created"] = created or utc_now_iso()
    if registered_from is not None:
        out["registered_from"] = registered_from
    out["registration"] = reg.as_dict()
    cov6 = reg.covariance
    full = _carried_covariance(result, reg)
    if full is not None:
        names, matrix = full
        out["covariance"] = {"parameters": names, "matrix": [[float(v) for v in row] for row in matrix]}
        idx = [names.index(n) for n in T6_NAMES]
        cov6 = matrix[np.ix_(idx, idx)]
    if isinstance(result.get("uncertainty"), dict):
        s = np.sqrt(np.maximum(np.diag(cov6), 0.0))
        out["uncertainty"] = {**result["uncertainty"], "T_base_world_rotvec": [float(v) for v in s[:3]],
                              "T_base_world_t": [float(v) for v in s[3:]]}
    return out


def _carried_covariance(result: dict, reg: Registration):
    """(names, matrix) of the calibration's covariance with the new T6 rows, or None when it has none."""
    c = result.get("covariance")
    if not isinstance(c, dict):
        return None
    try:
        names = [str(n) for n in c["parameters"]]
        S = np.array(c["matrix"], float)
    except (KeyError, TypeError, ValueError):
        return None
    if S.shape != (len(names), len(names)) or not all(n in names for n in T6_NAMES) or not np.all(np.isfinite(S)):
        return None
    data = reg.extra.get("data")
    if data is None:
        return None
    i6 = [names.index(n) for n in T6_NAMES]
    io = [i for i in range(len(names)) if i not in i6]
    others = [names[i] for i in io]
    model = reg.model
    J6 = _jacobian(data.with_names(T6_NAMES, model), None)
    Jo = _jacobian(data.with_names(others, model), np.sqrt(np.maximum(np.diag(S)[io], 0.0)))
    G = -np.linalg.lstsq(J6, Jo, rcond=None)[0]                    # (6, n_o)
    Soo = S[np.ix_(io, io)]
    out = S.copy()
    out[np.ix_(i6, i6)] = reg.covariance + G @ Soo @ G.T
    out[np.ix_(i6, io)] = G @ Soo
    out[np.ix_(io, i6)] = (G @ Soo).T
    return names, out


def _jacobian(data: RefineData, sigmas) -> np.ndarray:
    """d residuals / d parameters (2M, n) by central differences of one sigma (or a small step)."""
    from .refine import pack
    x0 = pack(data.template, data.names)
    n = len(x0)
    steps = np.full(n, 1e-6) if sigmas is None else np.where(np.asarray(sigmas) > 0, sigmas, 1e-9)
    steps = np.maximum(steps, 1e-9 * np.maximum(np.abs(x0), 1.0))
    cols = []
    for k in range(n):
        dx = np.zeros(n)
        dx[k] = steps[k]
        cols.append((residuals(x0 + dx, data) - residuals(x0 - dx, data)) / (2 * steps[k]))
    return np.stack(cols, axis=1)
