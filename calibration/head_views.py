"""What a head contributes to a triangulation: its calibrated model, the noise of its pixels and its
calibration's uncertainty (:class:`View`), built from a calibration result (docs/triangulation.md).

A pixel's noise, when the caller gives none, is assumed from where the pixel came from
(:data:`PIXEL_NOISE_PX`: a detection or a click), never below the calibration's own corner noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import refine
from .errors import ConfigError
from .model import HeadModel

#: pixel noise never taken below this (px): a calibration RMS of 0 is a synthetic one, not a promise
MIN_SIGMA_PX = 0.05
#: the noise (px, 1 sigma per coordinate) assumed of a pixel by where it came from, when the caller gives
#: none: a detector's box or marker centre is good to about half a pixel (1 px leaves room for its worst
#: frames), a person's click to a few. A calibration's corner noise (its RMS, 0.05-0.2 px) is far below
#: either: assuming it refused 70 % of triangulations of pixels with 0.5 px of noise as rays that miss.
PIXEL_NOISE_PX = {"detection": 1.0, "click": 3.0}
DEFAULT_PIXEL_SOURCE = "detection"

# the calibration result's per-parameter sigmas (solve.py's "uncertainty") by refine's parameter names
_SIGMA_KEYS = {"fx": "fx", "fy": "fy", "cx": "cx", "cy": "cy", "pan_scale": "pan_scale", "tilt_scale": "tilt_scale",
               "tilt_axis_offset": "d", "tilt_axis_skew": "s"}
_SIGMA_VECTORS = {"T_tilt_cam_rotvec": "T8_r", "T_tilt_cam_t": "T8_t", "T_base_world_rotvec": "T6_r",
                  "T_base_world_t": "T6_t"}


# -- what a head contributes ----------------------------------------------------------------------

@dataclass(frozen=True)
class ParameterCovariance:
    """A calibration's parameter covariance in :mod:`calibration.refine`'s parameterisation.

    ``source`` is "covariance" (the fit's full matrix) or "sigmas" (only per-parameter sigmas were
    recorded: their correlations, often strong (principal point and camera rotation ~0.97), are
    unknown and taken as zero, which usually overstates the uncertainty).
    """
    names: tuple[str, ...]
    matrix: np.ndarray          # (n, n)
    source: str

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.matrix), 0.0))


@dataclass(frozen=True)
class View:
    """One head: its calibrated model, its pixel noise and its calibration's uncertainty.

    Views with the same ``head`` share one calibration (their errors are the same error).
    """
    head: str
    model: HeadModel
    sigma_px: float                                   # per coordinate, 1 sigma
    calibration: ParameterCovariance | None = None    # None: the calibration taken as exact


def parameter_covariance(result: dict) -> ParameterCovariance | None:
    """The parameter covariance a calibration result records, or None.

    ``result["covariance"] = {"parameters": [...], "matrix": [[...]]}`` (refine's names) when the
    calibration stored it; else the diagonal of ``result["uncertainty"]``'s sigmas.
    """
    cov = result.get("covariance")
    if isinstance(cov, dict) and "parameters" in cov and "matrix" in cov:
        names = tuple(str(n) for n in cov["parameters"])
        try:
            M = np.array(cov["matrix"], dtype=float)
        except (TypeError, ValueError):
            raise ConfigError("calibration result field 'covariance.matrix' must be numbers",
                              "covariance.matrix") from None
        if M.shape != (len(names), len(names)) or not np.all(np.isfinite(M)):
            raise ConfigError(f"calibration result field 'covariance.matrix' must be a finite "
                              f"{len(names)}x{len(names)} matrix, not shape {M.shape}", "covariance.matrix")
        unknown = sorted(set(names) - set(refine.layout(fix_k3=False)))
        if unknown:
            raise ConfigError(f"calibration result field 'covariance.parameters' names unknown parameters "
                              f"{unknown}", "covariance.parameters")
        return ParameterCovariance(names, 0.5 * (M + M.T), "covariance")
    unc = result.get("uncertainty")
    if not isinstance(unc, dict):
        return None
    names, var = [], []

    def add(name, s):
        if isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s) and s > 0:
            names.append(name)
            var.append(float(s) ** 2)
    for key, name in _SIGMA_KEYS.items():
        add(name, unc.get(key))
    for key, prefix in _SIGMA_VECTORS.items():
        v = unc.get(key)
        if isinstance(v, list) and len(v) == 3:
            for i, s in enumerate(v):
                add(f"{prefix}{i}", s)
    if not names:
        return None
    return ParameterCovariance(tuple(names), np.diag(var), "sigmas")


def default_sigma_px(result: dict, source: str = DEFAULT_PIXEL_SOURCE) -> float:
    """Per-coordinate pixel noise assumed for a pixel from ``source`` ("detection" or "click", see
    :data:`PIXEL_NOISE_PX`) seen through a calibration: the source's noise, or the calibration's own
    (``rms_px / sqrt 2``) where that is larger."""
    if source not in PIXEL_NOISE_PX:
        raise ConfigError(f"pixel_source must be one of {', '.join(sorted(PIXEL_NOISE_PX))}, not {source!r}",
                          "pixel_source")
    try:
        rms = float(result.get("rms_px", 0.0))
    except (TypeError, ValueError):
        rms = 0.0
    if not math.isfinite(rms):
        rms = 0.0
    return max(rms / math.sqrt(2.0), PIXEL_NOISE_PX[source], MIN_SIGMA_PX)


def view_from_result(head: str, model: HeadModel, result: dict, sigma_px: float | None = None,
                     source: str = DEFAULT_PIXEL_SOURCE) -> View:
    """A :class:`View` of ``head`` from its calibration result (and the model built from it); without
    ``sigma_px``, the noise :func:`default_sigma_px` assumes of a pixel from ``source``."""
    if sigma_px is None:
        sigma_px = default_sigma_px(result, source)
    elif not (math.isfinite(sigma_px) and sigma_px > 0):
        raise ConfigError(f"sigma_px of head {head} must be a positive number of pixels, not {sigma_px!r}",
                          "sigma_px")
    return View(head, model, float(sigma_px), parameter_covariance(result))
