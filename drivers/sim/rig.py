"""The rig file (spec section 1): the ground truth of a simulated head.

Every key is read and honoured; unknown keys and values that make no sense
are refused with a :class:`ConfigError` naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.board import BoardSpec, board_spec_from_mapping
from calibration.errors import ConfigError, reject_unknown_keys
from calibration.model import HeadModel
from calibration.transforms import T_from_rotvec_t
from drivers.pelco_d.options import Behaviour, unit_behaviour
from drivers.tomlfile import load_toml, number_at as _num
from drivers.unit import check_option_keys

PROTOCOLS = ("flir-ptu", "pelco-d", "visca")

_CAMERA_KEYS = {"width", "height", "K", "dist", "noise", "blur", "exposure_s", "latency_s", "stamps"}
_HEAD_KEYS = {"protocol", "pan_scale", "tilt_scale", "pan_offset", "tilt_offset", "nominal_resolution_arcsec",
              "pan_limits", "tilt_limits", "max_speed", "acceleration", "tilt_axis_offset", "tilt_axis_skew",
              "address", "baudrate", "settle_s", "options", "backlash"}
_FAULT_KEYS = {"drop_rate", "corrupt_rate", "latency_ms", "disconnect_after_s",
               "datagram_loss", "datagram_duplicate", "datagram_reorder", "reorder_ms"}
_SCENE_KEYS = {"texture", "seed", "distance", "targets"}
_TOP_KEYS = {"camera", "head", "T_tilt_cam", "T_base_world", "board", "faults", "scene"}


@dataclass
class CameraRig:
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    noise: float = 0.0
    blur: float = 0.0
    exposure_s: float = 0.01     # how long each frame is exposed (the motion blur of a moving head)
    latency_s: float = 0.0       # from the middle of a frame's exposure to the frame being handed out
    stamps: bool = True          # each frame says when it was exposed (X-Exposure-Time); false: a camera that doesn't


@dataclass
class HeadRig:
    protocol: str
    pan_scale: float
    tilt_scale: float
    pan_limits: tuple[int, int]
    tilt_limits: tuple[int, int]
    max_speed: float
    acceleration: float
    nominal_resolution_arcsec: float
    pan_offset: float = 0.0
    tilt_offset: float = 0.0
    tilt_axis_offset: float = 0.0
    tilt_axis_skew: float = 0.0
    address: int = 1
    baudrate: int = 9600
    settle_s: float = 0.05
    options: Behaviour = field(default_factory=Behaviour)    # [head.options]: how a Pelco-D unit counts, answers
    backlash: tuple[float, float] = (0.0, 0.0)   # [pan, tilt] steps of dead band when an axis reverses


@dataclass
class Faults:
    drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    latency_ms: float = 0.0
    disconnect_after_s: float = 0.0
    # VISCA over IP (drivers/sim/visca_ip.py), per datagram each way: lost, delivered twice, held back
    # up to reorder_ms so that later ones overtake it
    datagram_loss: float = 0.0
    datagram_duplicate: float = 0.0
    datagram_reorder: float = 0.0
    reorder_ms: float = 30.0

    @property
    def any(self) -> bool:
        return bool(self.drop_rate or self.corrupt_rate or self.latency_ms or self.disconnect_after_s
                    or self.datagram_loss or self.datagram_duplicate or self.datagram_reorder)


@dataclass
class SceneRig:
    """What the camera sees besides the board (an extension of spec section 1, ``[scene]``).

    ``texture``: a seeded, procedurally drawn surrounding on a sphere of radius ``distance`` metres
    about the base's origin (``inf``: at infinity, so two views differ by a pure rotation exactly);
    without it the board hangs in front of a uniform grey wall.
    """

    texture: bool = False
    seed: int = 0
    distance: float = 50.0
    targets: tuple = ()      # [[scene.targets]]: moving markers (drivers.sim.targets.Target)


@dataclass
class Rig:
    camera: CameraRig
    head: HeadRig
    T_tilt_cam: np.ndarray
    T_base_world: np.ndarray
    board: BoardSpec
    faults: Faults = field(default_factory=Faults)
    source: str = "<rig>"
    scene: SceneRig = field(default_factory=SceneRig)

    def model(self) -> HeadModel:
        """The true head model this rig simulates."""
        h = self.head
        return HeadModel(K=self.camera.K, dist=self.camera.dist, image_size=(self.camera.width, self.camera.height),
                         pan_scale=h.pan_scale, tilt_scale=h.tilt_scale, pan_offset=h.pan_offset,
                         tilt_offset=h.tilt_offset, T_tilt_cam=self.T_tilt_cam, T_base_world=self.T_base_world,
                         tilt_axis_offset=h.tilt_axis_offset, tilt_axis_skew=h.tilt_axis_skew)


def load_rig(path: str | Path) -> Rig:
    """Read and validate a rig TOML file."""
    rig = rig_from_mapping(load_toml(path, "rig file"))
    rig.source = str(path)
    return rig


def rig_from_mapping(data: dict) -> Rig:
    """Validate a parsed rig table; every error names its key."""
    reject_unknown_keys(data, _TOP_KEYS, "")
    for name in ("camera", "head", "T_tilt_cam", "T_base_world", "board"):
        if name not in data:
            raise ConfigError(f"rig is missing the [{name}] table", name)
        if not isinstance(data[name], dict):
            raise ConfigError(f"[{name}] must be a table", name)
    camera = _camera(data["camera"])
    head = _head(data["head"])
    T8 = _transform(data["T_tilt_cam"], "T_tilt_cam")
    T6 = _transform(data["T_base_world"], "T_base_world")
    board = board_spec_from_mapping(data["board"], "board")
    faults = _faults(data.get("faults", {}))
    rig = Rig(camera, head, T8, T6, board, faults, scene=_scene(data.get("scene", {})))
    _check_board_visible(rig)
    return rig


# -- tables -------------------------------------------------------------------------------

def _camera(t: dict) -> CameraRig:
    reject_unknown_keys(t, _CAMERA_KEYS, "camera")
    w = _num(t, "width", "camera", positive=True, integer=True)
    h = _num(t, "height", "camera", positive=True, integer=True)
    if "K" not in t:
        raise ConfigError("missing key 'camera.K'", "camera.K")
    try:
        K = np.array(t["K"], dtype=float)
    except (TypeError, ValueError):
        raise ConfigError("camera.K must be a 3x3 matrix of numbers", "camera.K") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ConfigError(f"camera.K must be a 3x3 matrix, got shape {K.shape}", "camera.K")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"camera.K focal lengths must be positive, got fx={K[0,0]}, fy={K[1,1]}", "camera.K")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ConfigError("camera.K must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]", "camera.K")
    if not (0 <= K[0, 2] < w and 0 <= K[1, 2] < h):
        raise ConfigError(f"camera.K principal point ({K[0,2]}, {K[1,2]}) lies outside the {w}x{h} image",
                          "camera.K")
    dist = np.array(t.get("dist", [0.0] * 5), dtype=float).ravel() if _is_numbers(t.get("dist", [0.0])) else None
    if dist is None or dist.size not in (4, 5, 8) or not np.all(np.isfinite(dist)):
        raise ConfigError("camera.dist must be 4, 5 or 8 numbers in OpenCV order (k1 k2 p1 p2 [k3 ...])",
                          "camera.dist")
    if dist.size == 4:
        dist = np.append(dist, 0.0)
    noise = _num(t, "noise", "camera", 0.0, nonneg=True)
    blur = _num(t, "blur", "camera", 0.0, nonneg=True)
    exposure = _num(t, "exposure_s", "camera", 0.01, nonneg=True)
    latency = _num(t, "latency_s", "camera", 0.0, nonneg=True)
    stamps = t.get("stamps", True)
    if not isinstance(stamps, bool):
        raise ConfigError(f"camera.stamps must be true or false, not {stamps!r}", "camera.stamps")
    return CameraRig(w, h, K, dist, noise, blur, exposure, latency, stamps)


def _is_numbers(v) -> bool:
    return isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)


def _limits(t, key) -> tuple[int, int]:
    full = f"head.{key}"
    v = t.get(key)
    if v is None:
        raise ConfigError(f"missing key '{full}'", full)
    if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
        raise ConfigError(f"{full} must be two whole step counts [min, max], not {v!r}", full)
    if v[0] >= v[1]:
        raise ConfigError(f"{full} is inverted or empty: min {v[0]} must be below max {v[1]}", full)
    return int(v[0]), int(v[1])


def _head(t: dict) -> HeadRig:
    reject_unknown_keys(t, _HEAD_KEYS, "head")
    protocol = t.get("protocol")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"head.protocol must be one of {', '.join(PROTOCOLS)}, not {protocol!r}", "head.protocol")
    pan_scale = _num(t, "pan_scale", "head", positive=True)
    tilt_scale = _num(t, "tilt_scale", "head", positive=True)
    default_res = math.degrees(pan_scale) * 3600.0
    head = HeadRig(
        protocol=protocol, pan_scale=pan_scale, tilt_scale=tilt_scale,
        pan_limits=_limits(t, "pan_limits"), tilt_limits=_limits(t, "tilt_limits"),
        max_speed=_num(t, "max_speed", "head", positive=True),
        acceleration=_num(t, "acceleration", "head", positive=True),
        nominal_resolution_arcsec=_num(t, "nominal_resolution_arcsec", "head", default_res, positive=True),
        pan_offset=_num(t, "pan_offset", "head", 0.0), tilt_offset=_num(t, "tilt_offset", "head", 0.0),
        tilt_axis_offset=_num(t, "tilt_axis_offset", "head", 0.0),
        tilt_axis_skew=_num(t, "tilt_axis_skew", "head", 0.0),
        address=_num(t, "address", "head", 1, integer=True),
        baudrate=_num(t, "baudrate", "head", 9600, positive=True, integer=True),
        settle_s=_num(t, "settle_s", "head", 0.05, nonneg=True),
    )
    head.options = _head_options(t.get("options", {}), head)
    head.backlash = _backlash(t)
    if abs(head.tilt_axis_skew) > math.radians(10):
        raise ConfigError(f"head.tilt_axis_skew {head.tilt_axis_skew} rad is more than 10 degrees off perpendicular",
                          "head.tilt_axis_skew")
    if abs(head.tilt_axis_offset) > 0.5:
        raise ConfigError(f"head.tilt_axis_offset {head.tilt_axis_offset} m is implausibly large (> 0.5 m)",
                          "head.tilt_axis_offset")
    if not 1 <= head.address <= 255:
        raise ConfigError(f"head.address must be 1..255, not {head.address}", "head.address")
    if protocol == "visca" and not 1 <= head.address <= 7:
        raise ConfigError(f"head.address of a VISCA camera must be 1..7 (a daisy chain), not {head.address}",
                          "head.address")
    for axis in ("pan", "tilt"):
        lo, hi = getattr(head, f"{axis}_limits")
        span = (hi - lo) * getattr(head, f"{axis}_scale")
        if span > 4 * math.pi:
            raise ConfigError(f"head.{axis}_limits span {math.degrees(span):.0f} degrees at this scale: "
                              f"more than two turns", f"head.{axis}_limits")
    return head


def _backlash(t: dict) -> tuple[float, float]:
    """``head.backlash = [pan_steps, tilt_steps]`` (spec section 1): the gears' dead band per axis."""
    v = t.get("backlash", [0.0, 0.0])
    if not (isinstance(v, list) and len(v) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0 for x in v)):
        raise ConfigError(f"head.backlash must be [pan_steps, tilt_steps], each a number of steps >= 0, not {v!r}",
                          "head.backlash")
    return float(v[0]), float(v[1])


def _head_options(t, head: HeadRig) -> Behaviour:
    """``[head.options]``: the keys of a service's ``[heads.options]`` that say how the unit itself
    behaves (a sub-table because ``head.tilt_offset`` already is the true angle at step 0)."""
    if head.protocol != "pelco-d":
        check_option_keys(t, (), "head.options", head.protocol)
        return Behaviour()
    ways = unit_behaviour(t, "head.options")
    sendable = ways.tilt.sendable()
    lo, hi = head.tilt_limits
    if sendable is not None and not (sendable[0] <= lo and hi <= sendable[1]):
        with_dir = " (with tilt_direction -1)" if ways.tilt.direction == -1 else ""
        raise ConfigError(f"head.options.tilt_offset {ways.tilt.offset}{with_dir} can't write head.tilt_limits "
                          f"[{lo}, {hi}]: the wire's 0..35999 covers {sendable[0]}..{sendable[1]}",
                          "head.options.tilt_offset")
    return ways


def _transform(t: dict, where: str) -> np.ndarray:
    reject_unknown_keys(t, {"rotvec", "t", "R"}, where)
    if "R" in t and "rotvec" in t:
        raise ConfigError(f"[{where}] gives both R and rotvec; give one", f"{where}.R")
    if "R" in t:
        try:
            R = np.array(t["R"], dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}.R must be a 3x3 rotation matrix", f"{where}.R") from None
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ConfigError(f"{where}.R is not a rotation matrix (orthonormal, det +1)", f"{where}.R")
        rv = None
    else:
        if "rotvec" not in t:
            raise ConfigError(f"missing key '{where}.rotvec'", f"{where}.rotvec")
        rv = t["rotvec"]
        if not (_is_numbers(rv) and len(rv) == 3) or not all(math.isfinite(x) for x in rv):
            raise ConfigError(f"{where}.rotvec must be three numbers (Rodrigues vector, radians)", f"{where}.rotvec")
    tt = t.get("t")
    if tt is None:
        raise ConfigError(f"missing key '{where}.t'", f"{where}.t")
    if not (_is_numbers(tt) and len(tt) == 3) or not all(math.isfinite(x) for x in tt):
        raise ConfigError(f"{where}.t must be three numbers (metres)", f"{where}.t")
    if rv is None:
        from calibration.transforms import T_from_R_t
        return T_from_R_t(R, tt)
    return T_from_rotvec_t(np.array(rv, dtype=float), np.array(tt, dtype=float))


def _faults(t: dict) -> Faults:
    if not isinstance(t, dict):
        raise ConfigError("[faults] must be a table", "faults")
    reject_unknown_keys(t, _FAULT_KEYS, "faults")
    f = Faults(drop_rate=_num(t, "drop_rate", "faults", 0.0, nonneg=True),
               corrupt_rate=_num(t, "corrupt_rate", "faults", 0.0, nonneg=True),
               latency_ms=_num(t, "latency_ms", "faults", 0.0, nonneg=True),
               disconnect_after_s=_num(t, "disconnect_after_s", "faults", 0.0, nonneg=True),
               datagram_loss=_num(t, "datagram_loss", "faults", 0.0, nonneg=True),
               datagram_duplicate=_num(t, "datagram_duplicate", "faults", 0.0, nonneg=True),
               datagram_reorder=_num(t, "datagram_reorder", "faults", 0.0, nonneg=True),
               reorder_ms=_num(t, "reorder_ms", "faults", 30.0, nonneg=True))
    for key in ("drop_rate", "corrupt_rate", "datagram_loss", "datagram_duplicate", "datagram_reorder"):
        if getattr(f, key) > 1:
            raise ConfigError(f"faults.{key} is a probability in [0, 1], not {getattr(f, key)}", f"faults.{key}")
    return f


def _scene(t: dict) -> SceneRig:
    if not isinstance(t, dict):
        raise ConfigError("[scene] must be a table", "scene")
    reject_unknown_keys(t, _SCENE_KEYS, "scene")
    texture = t.get("texture", False)
    if not isinstance(texture, bool):
        raise ConfigError(f"scene.texture must be true or false, not {texture!r}", "scene.texture")
    seed = _num(t, "seed", "scene", 0, nonneg=True, integer=True)
    distance = t.get("distance", 50.0)
    if isinstance(distance, bool) or not isinstance(distance, (int, float)) or math.isnan(distance) or distance < 1.0:
        # within a metre the head's own lever arms (centimetres) make the views far from a pure rotation
        raise ConfigError(f"scene.distance must be a number of metres >= 1 (or inf), not {distance!r}",
                          "scene.distance")
    from .targets import parse_targets
    targets = parse_targets(t.get("targets", []), "scene.targets")
    return SceneRig(texture, int(seed), float(distance), targets)


def _check_board_visible(rig: Rig) -> None:
    """Refuse a rig whose board no pose within the limits can see (a rig that can't calibrate)."""
    model = rig.model()
    w, h = rig.camera.width, rig.camera.height
    bw, bh = rig.board.size
    samples = np.array([[x, y, 0.0] for x in np.linspace(0, bw, 5) for y in np.linspace(0, bh, 5)])
    pans = np.linspace(*rig.head.pan_limits, 25)
    tilts = np.linspace(*rig.head.tilt_limits, 15)
    for ps in pans:
        for ts in tilts:
            px = model.project_steps(samples, ps, ts)
            ok = np.isfinite(px).all(axis=1) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
            if ok.sum() >= 3:
                return
    raise ConfigError("the board is outside every view: no pan/tilt within the limits sees it "
                      "(check T_base_world and T_tilt_cam)", "T_base_world")
