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


# -- validation ---------------------------------------------------------------------------

def _num(v, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"calibration result field '{key}' must be a finite number, not {v!r}", key)
    return float(v)


def _array(v, shape, key: str) -> np.ndarray:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"calibration result field '{key}' must be numbers of shape {shape}", key) from None
    if a.shape != shape:
        raise ConfigError(f"calibration result field '{key}' must have shape {shape}, got {a.shape}", key)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"calibration result field '{key}' has a non-finite value", key)
    return a


def _transform(v, key: str) -> None:
    T = _array(v, (4, 4), key)
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ConfigError(f"calibration result field '{key}' must end with the row [0, 0, 0, 1]", key)
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.999:
        raise ConfigError(f"calibration result field '{key}' is not a rigid transform (its 3x3 part is "
                          "not a rotation)", key)


def validate_result(result: dict) -> None:
    """Refuse anything that is not a usable spec section 4 result, naming the field.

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
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise ConfigError(f"calibration result field 'image_size' must be [width, height] in pixels, not {size!r}",
                          "image_size")
    K = _array(result["K"], (3, 3), "K")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"calibration result field 'K' has a non-positive focal length (fx={K[0, 0]}, "
                          f"fy={K[1, 1]})", "K")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ConfigError("calibration result field 'K' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]", "K")
    dist = result["dist"]
    if not isinstance(dist, list) or len(dist) not in (4, 5, 8, 12, 14):
        raise ConfigError("calibration result field 'dist' must be a list of 5 numbers k1 k2 p1 p2 k3", "dist")
    for i, v in enumerate(dist):
        _num(v, f"dist[{i}]")
    for axis in ("pan", "tilt"):
        a = result[axis]
        if not isinstance(a, dict) or "scale" not in a:
            raise ConfigError(f"calibration result field '{axis}' must be {{\"scale\": ..., \"offset\": ...}}", axis)
        scale = _num(a["scale"], f"{axis}.scale")
        if scale == 0:
            raise ConfigError(f"calibration result field '{axis}.scale' must not be zero", f"{axis}.scale")
        _num(a.get("offset", 0.0), f"{axis}.offset")
    _transform(result["T_tilt_cam"], "T_tilt_cam")
    _transform(result["T_base_world"], "T_base_world")
    if _num(result["rms_px"], "rms_px") < 0:
        raise ConfigError("calibration result field 'rms_px' must not be negative", "rms_px")
    st = result["stations"]
    if isinstance(st, bool) or not isinstance(st, int) or st < 0:
        raise ConfigError(f"calibration result field 'stations' must be a whole number >= 0, not {st!r}", "stations")
    if not isinstance(result["method"], str):
        raise ConfigError("calibration result field 'method' must be a string", "method")
    for key in ("tilt_axis_offset", "tilt_axis_skew"):
        if key in result:
            _num(result[key], key)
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
