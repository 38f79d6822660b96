"""Driver-phase exceptions under the one root, ``PanTiltError``.

Phases: the link can't be had (unavailable), a reply didn't come (timeout),
the bytes made no sense or the unit said no (protocol), a request is outside
the unit's limits (limit). The service maps each to one HTTP status.
"""

from __future__ import annotations

from calibration.errors import CalibrationError, ConfigError, PanTiltError, PointingError

__all__ = ["PanTiltError", "ConfigError", "CalibrationError", "PointingError", "UnavailableError",
           "CommandTimeout", "ProtocolError", "LimitError", "UnitError"]


class UnavailableError(PanTiltError):
    """The port can't be opened or the link was lost (and not yet regained)."""


class CommandTimeout(PanTiltError):
    """A command got no (complete) reply in time."""


class ProtocolError(PanTiltError):
    """A reply that can't be parsed, or a reply that doesn't belong to the command."""


class UnitError(ProtocolError):
    """The unit understood and refused (e.g. FLIR ``! Illegal Command Entered``)."""


class LimitError(PanTiltError):
    """A position or speed outside the unit's limits; nothing was sent.

    ``axis`` is "pan" or "tilt", ``requested`` the value asked for and
    ``limits`` the inclusive (min, max) in the same unit (steps unless said).
    """

    def __init__(self, message: str, axis: str | None = None, requested=None, limits=None):
        super().__init__(message)
        self.axis, self.requested, self.limits = axis, requested, limits
