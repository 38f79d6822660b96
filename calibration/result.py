"""The calibration result file (spec section 4): build, validate, read and write.

The spec's fields are exact; the extras (per-station residuals, uncertainties,
the decoupled estimates, the axis model and the model check) ride along and are
validated only where present. Matrices are row-major nested lists, SI units.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .errors import ConfigError
from .model import HeadModel

FORMAT = "pantilt-calibration/1"


def utc_now_iso() -> str:
    """UTC time as ISO 8601 with a Z, to the second: "2026-12-13T10:00:00Z"."""
    return datetime.now(timezone.utc).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")


def _matrix(a) -> list:
    return [[float(v) for v in row] for row in np.asarray(a, dtype=float)]


def result_from_model(model: HeadModel, *, head: str = "", rms_px: float, stations: int, method: str = "joint",
                      created: str | None = None, **extras) -> dict:
    """The spec section 4 dict of ``model``, with ``extras`` appended (e.g. ``decoupled=...``)."""
    d = np.zeros(5)
    d[: min(5, model.dist.size)] = model.dist[:5]
    out = {
        "format": FORMAT,
        "head": str(head),
        "created": created or utc_now_iso(),
        "image_size": [int(model.image_size[0]), int(model.image_size[1])],
        "K": _matrix(model.K),
        "dist": [float(v) for v in d],
        "pan": {"scale": float(model.pan_scale), "offset": float(model.pan_offset)},
        "tilt": {"scale": float(model.tilt_scale), "offset": float(model.tilt_offset)},
        "T_tilt_cam": _matrix(model.T_tilt_cam),
        "T_base_world": _matrix(model.T_base_world),
        "rms_px": float(rms_px),
        "stations": int(stations),
        "method": str(method),
        "tilt_axis_offset": float(model.tilt_axis_offset),
        "tilt_axis_skew": float(model.tilt_axis_skew),
    }
    out.update(extras)
    return out


def model_from_result(result: dict) -> HeadModel:
    """The :class:`HeadModel` a (validated) result describes; refuses an invalid one."""
    validate_result(result)
    return HeadModel(
        K=np.array(result["K"], float), dist=np.array(result["dist"], float),
        image_size=tuple(result["image_size"]),
        pan_scale=float(result["pan"]["scale"]), tilt_scale=float(result["tilt"]["scale"]),
        pan_offset=float(result["pan"].get("offset", 0.0)), tilt_offset=float(result["tilt"].get("offset", 0.0)),
        T_tilt_cam=np.array(result["T_tilt_cam"], float), T_base_world=np.array(result["T_base_world"], float),
        tilt_axis_offset=float(result.get("tilt_axis_offset", 0.0)),
        tilt_axis_skew=float(result.get("tilt_axis_skew", 0.0)),
        extra={"coverage": result["coverage"]} if isinstance(result.get("coverage"), dict) else {})


#: Counts per half step in each step mode of a stepper head (a FLIR PTU powers up in half steps; its
#: driver divides a full step in 1, 2, 4 or 8; auto microsteps where it can and counts as eighth).
STEP_MODE_COUNTS = {"full": 0.5, "half": 1.0, "quarter": 2.0, "eighth": 4.0, "auto": 4.0}
#: How much finer or coarser one step mode counts than another (0.125 .. 8).
STEP_MODE_RATIOS = tuple(sorted({a / b for a in STEP_MODE_COUNTS.values() for b in STEP_MODE_COUNTS.values()
                                 if a != b}))
_RATIO_TOL = 1e-6


def at_resolution(result: dict, resolution) -> dict:
    """``result`` for a unit that now counts ``resolution`` (radians per step, ``.pan``/``.tilt``).

    A result records the unit's resolution when it was made (``unit_resolution``). When the unit's
    differs from it by a step mode's factor, the unit was put in another step mode: the angles it
    reaches are the same, only counted finer or coarser, so each axis's scale (radians per step) is
    multiplied by the new resolution over the old one and the offsets (radians at step 0) stay; the
    copy says so in ``rescaled_from``. Otherwise (same resolution, no record, or a ratio that no step
    mode explains: another unit, whose calibration this is not) ``result`` is returned as it is.
    """
    made_at = result.get("unit_resolution") if isinstance(result, dict) else None
    if not isinstance(made_at, dict) or resolution is None:
        return result
    ratios = {}
    for axis in ("pan", "tilt"):
        try:
            ratio = float(getattr(resolution, axis)) / float(made_at[axis])
        except (KeyError, TypeError, ValueError, ZeroDivisionError):
            return result
        if not any(abs(ratio / r - 1.0) < _RATIO_TOL for r in (1.0,) + STEP_MODE_RATIOS):
            return result
        ratios[axis] = ratio
    if all(abs(r - 1.0) < _RATIO_TOL for r in ratios.values()):
        return result
    out = dict(result)
    for axis, ratio in ratios.items():
        out[axis] = {**result[axis], "scale": float(result[axis]["scale"]) * ratio}
    out["unit_resolution"] = {"pan": float(resolution.pan), "tilt": float(resolution.tilt)}
    out["rescaled_from"] = {"unit_resolution": dict(made_at),
                            "pan_scale": float(result["pan"]["scale"]), "tilt_scale": float(result["tilt"]["scale"])}
    return out


# -- validation ---------------------------------------------------------------------------

# Plausibility bounds: generous, so that any real head and lens passes, but a value no calibration
# could produce (a 1e308 translation, a step of a radian) is refused when the result is uploaded or
# read, not later when pointing with it fails.
PP_MARGIN = 0.25            # the principal point may lie this fraction of the image size outside it
FOCAL_MAX = 1e4             # fx, fy at most this many times the image's larger side (a 0.006 deg view)
IMAGE_SIDE_MAX = 1_000_000  # pixels
# OpenCV's radial terms (k1 k2 k3, and k4 k5 k6 of the rational model, whose numerator and denominator
# terms are often tens each and cancel) and the rest (p1 p2 tangential, s1..s4 thin prism, tauX tauY
# sensor tilt in radians): real lenses give |k| < ~5 (wide angle, 5 terms) and |p|, |s|, |tau| < ~0.01.
DIST_RADIAL = frozenset({0, 1, 4, 5, 6, 7})
DIST_RADIAL_MAX = 100.0
DIST_OTHER_MAX = 1.0
SCALE_MIN, SCALE_MAX = 1e-7, 0.1   # |radians per step|: from 0.02 arcsec to 5.7 deg a step
OFFSET_MAX = 1e3                   # |radians|
ROTATION_TOL = 1e-6                # on R R^T = I and det R = +1
TRANSLATION_MAX = {"T_tilt_cam": 1.0, "T_base_world": 1000.0}   # metres


def _refuse(key: str, message: str):
    raise ConfigError(f"calibration result field '{key}' {message}", key)


def _num(v, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _refuse(key, f"must be a finite number, not {v!r}")
    try:
        f = float(v)
    except OverflowError:   # an int too large for a float
        f = math.inf
    if not math.isfinite(f):
        _refuse(key, f"must be a finite number, not {v!r}")
    return f


def _numbers_only(v, key: str) -> None:
    """Refuse a string ("1100"), a boolean or a null where a matrix holds numbers, naming the element:
    numpy would convert the first two, and the result would be stored and served back as the client sent it."""
    todo = [(v, key)]
    while todo:
        x, where = todo.pop()
        if isinstance(x, (list, tuple)):
            todo.extend((y, f"{where}[{i}]") for i, y in enumerate(x))
        elif isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
            _refuse(key, f"must hold numbers: {where} is {type(x).__name__} {str(x)[:40]!r}" if x is not None
                    else f"must hold numbers: {where} is null")


def _array(v, shape, key: str) -> np.ndarray:
    _numbers_only(v, key)
    try:
        a = np.array(v, dtype=float)
    except OverflowError:
        _refuse(key, f"has a number too large for a float: {v!r}")
    except (TypeError, ValueError):
        _refuse(key, f"must be numbers of shape {shape}")
    if a.shape != shape:
        _refuse(key, f"must have shape {shape}, got {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        i = tuple(int(x) for x in bad[0])
        _refuse(key, f"has a non-finite value {a[i]!r} at {list(i)}")
    return a


def _transform(v, key: str) -> None:
    T = _array(v, (4, 4), key)
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        _refuse(key, f"must end with the row [0, 0, 0, 1], not {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.max(np.abs(R @ R.T - np.eye(3))))
    det = float(np.linalg.det(R))
    if not err <= ROTATION_TOL or not abs(det - 1.0) <= 3 * ROTATION_TOL:
        _refuse(key, f"is not a rigid transform: its 3x3 part {R.tolist()} is not a rotation "
                     f"(max |R R^T - I| = {err:.3g}, det = {det:.9g}; tolerance {ROTATION_TOL:g})")
    t = T[:3, 3]
    norm, bound = math.hypot(*t), TRANSLATION_MAX[key]   # hypot: no overflow on 1e308
    if norm > bound:
        _refuse(key, f"has a translation {t.tolist()} of {norm:.6g} m, more than the {bound:g} m a "
                     "calibration can plausibly give")


def validate_result(result: dict) -> None:
    """Refuse anything that is not a usable spec section 4 result, naming the field and its value.

    Beyond the shape, the values must be plausible (see the bounds above): K with positive focal
    lengths and the principal point in or near the image, modest distortion, step scales between
    1e-7 and 0.1 rad, rotations orthonormal with det +1, translations under 1 m (T_tilt_cam) and
    1 km (T_base_world).

    Raises
    ------
    ConfigError
        with ``key`` the offending field (e.g. "K", "pan.scale", "T_tilt_cam").
    """
    if not isinstance(result, dict):
        raise ConfigError("a calibration result must be a JSON object", "")
    if result.get("format") != FORMAT:
        raise ConfigError(f"calibration result field 'format' must be {FORMAT!r}, not {result.get('format')!r}",
                          "format")
    for key in ("head", "created", "image_size", "K", "dist", "pan", "tilt", "T_tilt_cam", "T_base_world",
                "rms_px", "stations", "method"):
        if key not in result:
            raise ConfigError(f"calibration result is missing the field '{key}'", key)
    if not isinstance(result["head"], str):
        raise ConfigError("calibration result field 'head' must be a string", "head")
    created = result["created"]
    try:
        if not isinstance(created, str):
            raise ValueError
        datetime.fromisoformat(created.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"calibration result field 'created' must be an ISO 8601 time, not {created!r}",
                          "created") from None
    size = result["image_size"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= IMAGE_SIDE_MAX for v in size)):
        raise ConfigError(f"calibration result field 'image_size' must be [width, height] in pixels (each 1 to "
                          f"{IMAGE_SIDE_MAX}), not {size!r}", "image_size")
    K = _array(result["K"], (3, 3), "K")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        _refuse("K", f"has a non-positive focal length (fx={fx}, fy={fy})")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        _refuse("K", f"must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], not {K.tolist()}")
    w, h = size
    if max(fx, fy) > FOCAL_MAX * max(w, h):
        _refuse("K", f"has an implausible focal length (fx={fx}, fy={fy}) for a {w}x{h} image (at most "
                     f"{FOCAL_MAX:g} x {max(w, h)} px)")
    if abs(K[0, 1]) > fx:
        _refuse("K", f"has an implausible skew s={K[0, 1]} (more than fx={fx})")
    if not (-PP_MARGIN * w <= cx <= (1 + PP_MARGIN) * w and -PP_MARGIN * h <= cy <= (1 + PP_MARGIN) * h):
        _refuse("K", f"has its principal point (cx={cx}, cy={cy}) outside the {w}x{h} image (allowed: "
                     f"{-PP_MARGIN * w:g}..{(1 + PP_MARGIN) * w:g}, {-PP_MARGIN * h:g}..{(1 + PP_MARGIN) * h:g})")
    dist = result["dist"]
    if not isinstance(dist, list) or len(dist) not in (4, 5, 8, 12, 14):
        raise ConfigError("calibration result field 'dist' must be a list of 5 numbers k1 k2 p1 p2 k3 (or OpenCV's "
                          f"4, 8, 12 or 14), not {dist!r}", "dist")
    for i, v in enumerate(dist):
        d = _num(v, f"dist[{i}]")
        bound = DIST_RADIAL_MAX if i in DIST_RADIAL else DIST_OTHER_MAX
        if abs(d) >= bound:
            _refuse(f"dist[{i}]", f"is {d!r}: no lens distorts that much (|coefficient| must be under {bound:g})")
    for axis in ("pan", "tilt"):
        a = result[axis]
        if not isinstance(a, dict) or "scale" not in a:
            raise ConfigError(f"calibration result field '{axis}' must be {{\"scale\": ..., \"offset\": ...}}, "
                              f"not {a!r}", axis)
        scale = _num(a["scale"], f"{axis}.scale")
        if scale == 0:
            _refuse(f"{axis}.scale", "must not be zero")
        if not SCALE_MIN <= abs(scale) <= SCALE_MAX:
            _refuse(f"{axis}.scale", f"is {scale!r} rad/step: |scale| must be between {SCALE_MIN:g} and "
                                     f"{SCALE_MAX:g} rad/step")
        offset = _num(a.get("offset", 0.0), f"{axis}.offset")
        if abs(offset) > OFFSET_MAX:
            _refuse(f"{axis}.offset", f"is {offset!r} rad: |offset| must be at most {OFFSET_MAX:g} rad")
    _transform(result["T_tilt_cam"], "T_tilt_cam")
    _transform(result["T_base_world"], "T_base_world")
    if _num(result["rms_px"], "rms_px") < 0:
        _refuse("rms_px", f"must not be negative, not {result['rms_px']!r}")
    st = result["stations"]
    if isinstance(st, bool) or not isinstance(st, int) or st < 0:
        raise ConfigError(f"calibration result field 'stations' must be a whole number >= 0, not {st!r}", "stations")
    if not isinstance(result["method"], str):
        raise ConfigError(f"calibration result field 'method' must be a string, not {result['method']!r}", "method")
    for key, bound, unit in (("tilt_axis_offset", 1.0, "m"), ("tilt_axis_skew", 1.0, "rad")):
        if key in result and abs(v := _num(result[key], key)) > bound:
            _refuse(key, f"is {v!r} {unit}: it must be at most {bound:g} {unit} in size")
    if "unit_resolution" in result:
        r = result["unit_resolution"]
        if not isinstance(r, dict) or set(r) != {"pan", "tilt"}:
            raise ConfigError("calibration result field 'unit_resolution' must be {\"pan\": rad/step, \"tilt\": "
                              f"rad/step}}, not {r!r}", "unit_resolution")
        for axis in ("pan", "tilt"):
            if not SCALE_MIN <= _num(r[axis], f"unit_resolution.{axis}") <= SCALE_MAX:
                _refuse(f"unit_resolution.{axis}", f"is {r[axis]!r} rad/step: it must be between {SCALE_MIN:g} "
                                                   f"and {SCALE_MAX:g}")
    if "axis_model" in result and result["axis_model"] not in ("paper", "extended"):
        raise ConfigError("calibration result field 'axis_model' must be 'paper' or 'extended'", "axis_model")


# -- files --------------------------------------------------------------------------------

def jsonable(x):
    """numpy arrays/scalars -> lists/floats and non-finite floats -> None, so a result can be JSON.

    A NaN (e.g. the standard deviation of a parameter the data can't determine) becomes null
    rather than failing the write after a whole run.
    """
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_result(path, result: dict) -> None:
    """Validate and write ``result`` as JSON atomically (temp file in the same directory + os.replace)."""
    result = jsonable(result)
    validate_result(result)
    path = Path(path)
    text = json.dumps(result, indent=2, allow_nan=False)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def read_result(path) -> dict:
    """Read and validate a result file; a missing or malformed file is a :class:`ConfigError`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"calibration file {path} does not exist", "path") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"calibration file {path} is not valid JSON: {e}", "path") from None
    validate_result(data)
    return data
