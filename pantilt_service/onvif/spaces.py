"""ONVIF PTZ coordinate spaces and their mapping onto a head (pure functions).

- Generic spaces: positions -1..1 span the head's limits linearly, translations -1..1 the full
  width of the limits, velocities -1..1 the head's top speed. Positive x turns the view right and
  positive y up, as ONVIF defines them, on every unit whatever its own step directions: the signs
  are the core's ``view_signs`` (``core/view.py``; +1 where positive steps turn the view right /
  up), so x = +1 is the pan limit on the view's right, which is the lower step limit on a head
  whose positive pan turns the view left (the FLIR PTU on the reference mounting).
- Degree spaces: the head's degrees, the same numbers the REST API shows (through the active
  calibration, else the unit's nominal resolution).
- ``TranslationSpaceFov`` (RelativeMove): (x, y) in -1..1 across the image, x right, y up, is
  brought to the image centre: the core's ``CenterFov`` as it is (which does the rest, calibrated
  or through a nominal lens).
"""

from __future__ import annotations

SPACES = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/"
POSITION_GENERIC = SPACES + "PositionGenericSpace"
POSITION_DEGREES = SPACES + "SphericalPositionSpaceDegrees"
TRANSLATION_GENERIC = SPACES + "TranslationGenericSpace"
TRANSLATION_DEGREES = SPACES + "SphericalTranslationSpaceDegrees"
TRANSLATION_FOV = SPACES + "TranslationSpaceFov"
VELOCITY_GENERIC = SPACES + "VelocityGenericSpace"
VELOCITY_DEGREES = SPACES + "VelocitySpaceDegrees"
SPEED_GENERIC = SPACES + "GenericSpeedSpace"


def generic_to_steps(x: float, lo: int, hi: int, sign: int = 1) -> int:
    """-1..1 over [lo, hi], +1 at ``hi`` when ``sign`` is +1, at ``lo`` when -1 (outside -1..1 lands
    outside the limits, which the core refuses)."""
    return int(round(lo + (sign * x + 1.0) / 2.0 * (hi - lo)))


def steps_to_generic(steps: int, lo: int, hi: int, sign: int = 1) -> float:
    if hi == lo:
        return 0.0
    return round(sign * (2.0 * (steps - lo) / (hi - lo) - 1.0), 6) + 0.0   # + 0.0: never "-0.0"


def generic_translation_steps(x: float, lo: int, hi: int, sign: int = 1) -> int:
    return int(round(sign * x * (hi - lo)))


def generic_velocity_deg_s(v: float, top_deg_s: float, sign: int, scale: float | None) -> float:
    """A generic velocity -1..1 as the core's degrees per second, turning the steps by ``sign * v``.

    ``scale``: the axis's radians per step (the core's degrees follow its sign); None while unknown.
    """
    return v * top_deg_s * sign * (-1.0 if scale is not None and scale < 0 else 1.0)
