"""ONVIF PTZ coordinate spaces and their mapping onto a head (pure functions).

- Generic spaces: positions -1..1 span the head's limits linearly (x = -1 the
  lower pan limit, +1 the upper), translations -1..1 the full width of the limits, velocities
  -1..1 the head's top speed. Positive is the unit's own positive step direction.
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


def generic_to_steps(x: float, lo: int, hi: int) -> int:
    """-1..1 over [lo, hi] (outside -1..1 lands outside the limits, which the core refuses)."""
    return int(round(lo + (x + 1.0) / 2.0 * (hi - lo)))


def steps_to_generic(steps: int, lo: int, hi: int) -> float:
    if hi == lo:
        return 0.0
    return round(2.0 * (steps - lo) / (hi - lo) - 1.0, 6)


def generic_translation_steps(x: float, lo: int, hi: int) -> int:
    return int(round(x * (hi - lo)))
