"""The root of pantilt's exceptions.

It lives in ``calibration`` because that package is the bottom of the
dependency stack (calibration <- drivers <- pantilt_service): every layer can
raise a child of ``PanTiltError`` without importing upwards. ``drivers.errors``
adds the link-phase children and re-exports these.
"""

from __future__ import annotations


class PanTiltError(Exception):
    """Anything pantilt refuses or fails to do, with a message for a person."""


class ConfigError(PanTiltError, ValueError):
    """A rig file, configuration or request value that makes no sense.

    ``key`` names the offending key (dotted, e.g. ``camera.K``) when there is one.
    """

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


class CalibrationError(PanTiltError):
    """Calibration data that cannot give a trustworthy answer (degenerate, too little)."""


class PointingError(PanTiltError):
    """A repositioning target that no reachable pose can bring to the wanted pixel."""


def reject_unknown_keys(table: dict, allowed: set[str] | frozenset[str], where: str) -> None:
    """Refuse keys a TOML table must not have, naming the first (sorted) offender."""
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"unknown key '{key}' (allowed in [{where}]: {', '.join(sorted(allowed))})", key)
