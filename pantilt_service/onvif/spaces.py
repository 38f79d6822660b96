"""ONVIF PTZ coordinate spaces and their mapping onto a head (pure functions).

- Generic spaces: positions -1..1 span the head's limits linearly (x = -1 the
  lower pan limit, +1 the upper), translations -1..1 the full width of the limits, velocities
  -1..1 the head's top speed. Positive is the unit's own positive step direction.
- Degree spaces: the head's degrees, the same numbers the REST API shows (through the active
  calibration, else the unit's nominal resolution).
- ``TranslationSpaceFov`` (RelativeMove): (x, y) in -1..1 across the image, x right, y up, is
  brought to the image centre: pixel u = (x + 1) / 2 * width, v = (1 - y) / 2 * height. With a
  calibration that is the core's ``Center``; without one, :func:`fov_turn` approximates it.
"""

from __future__ import annotations

import math

SPACES = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/"
POSITION_GENERIC = SPACES + "PositionGenericSpace"
POSITION_DEGREES = SPACES + "SphericalPositionSpaceDegrees"
TRANSLATION_GENERIC = SPACES + "TranslationGenericSpace"
TRANSLATION_DEGREES = SPACES + "SphericalTranslationSpaceDegrees"
TRANSLATION_FOV = SPACES + "TranslationSpaceFov"
VELOCITY_GENERIC = SPACES + "VelocityGenericSpace"
VELOCITY_DEGREES = SPACES + "VelocitySpaceDegrees"
SPEED_GENERIC = SPACES + "GenericSpeedSpace"

DEFAULT_HFOV_DEG = 60.0     # a nominal lens when neither a calibration nor heads.fov_deg says better


def generic_to_steps(x: float, lo: int, hi: int) -> int:
    """-1..1 over [lo, hi] (outside -1..1 lands outside the limits, which the core refuses)."""
    return int(round(lo + (x + 1.0) / 2.0 * (hi - lo)))


def steps_to_generic(steps: int, lo: int, hi: int) -> float:
    if hi == lo:
        return 0.0
    return round(2.0 * (steps - lo) / (hi - lo) - 1.0, 6)


def generic_translation_steps(x: float, lo: int, hi: int) -> int:
    return int(round(x * (hi - lo)))


def fov_pixel(x: float, y: float, width: int, height: int) -> tuple[float, float]:
    """The pixel (u, v) a TranslationSpaceFov (x, y) names (spec section 9)."""
    return (x + 1.0) / 2.0 * width, (1.0 - y) / 2.0 * height


def nominal_fov_deg(image_size: tuple[int, int] | None, fov_deg: tuple[float, float] | None) -> tuple[float, float]:
    """(horizontal, vertical) field of view: configured, else ``DEFAULT_HFOV_DEG`` with the image's aspect."""
    if fov_deg is not None:
        return float(fov_deg[0]), float(fov_deg[1])
    w, h = image_size if image_size else (4, 3)
    t = math.tan(math.radians(DEFAULT_HFOV_DEG) / 2.0)
    return DEFAULT_HFOV_DEG, math.degrees(2.0 * math.atan(t * h / w))


def fov_turn(x: float, y: float, tilt_deg: float, fov_deg: tuple[float, float]) -> tuple[float, float]:
    """(dpan, dtilt) degrees that bring the FOV point (x, y) to the image centre, with no calibration.

    A pinhole camera of field of view ``fov_deg`` (no distortion), mounted as MODEL.md's reference
    head (and the example rigs): image right along the tilt axis, looking along the tilt frame's
    y axis, image up along its z axis, on axes that meet; tilt 0 is level. Positive pan turns the
    view left under those frames (right-hand rule about an upward pan axis), so a point right of
    the centre needs negative pan. Parallax (the camera is not on the axes) is ignored.
    """
    tx = x * math.tan(math.radians(fov_deg[0]) / 2.0)
    ty = y * math.tan(math.radians(fov_deg[1]) / 2.0)
    b = math.radians(tilt_deg)
    # the target's direction in the pan frame: tilt frame (tx, 1, ty) turned by the current tilt about x
    px, py, pz = tx, math.cos(b) - ty * math.sin(b), math.sin(b) + ty * math.cos(b)
    # the optical axis at pan a', tilt b' is Rz(a') (0, cos b', sin b'); here relative to the current pan
    dpan = math.degrees(math.atan2(-px, py))
    new_tilt = math.degrees(math.atan2(pz, math.hypot(px, py)))
    return round(dpan, 6), round(new_tilt - tilt_deg, 6)
