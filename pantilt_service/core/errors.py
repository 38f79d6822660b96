"""Every refusal the service gives, under the one root ``PanTiltError``, and its kind string.

Adapters map :func:`error_kind` to their own wire form in one place each (HTTP status in
``pantilt_service.app``, SOAP fault, MQTT reply status); the kinds are what REST has always
reported in its ``"error"`` field.
"""

from __future__ import annotations

import sqlite3

from calibration.errors import CalibrationError, ConfigError, PanTiltError, PointingError
from drivers.errors import CommandTimeout, LimitError, ProtocolError, UnavailableError, UnitError

__all__ = ["PanTiltError", "NotFound", "Unauthorized", "Forbidden", "BusyError", "NoCalibration", "Unsupported",
           "Superseded", "Expired", "Duplicate", "TooMany", "CalibrationCancelled", "LimitError", "PointingError",
           "CalibrationError", "ConfigError", "CommandTimeout", "UnavailableError", "UnitError", "ProtocolError",
           "error_kind", "KINDS"]


class NotFound(PanTiltError, LookupError):
    """A head, stored thing or id that isn't there."""


class Unauthorized(PanTiltError):
    """No token, or one that isn't configured."""


class Forbidden(PanTiltError):
    """A valid token whose role is too low for the command."""


class BusyError(PanTiltError):
    """The head is leased (e.g. to a calibration run) or a run is already going."""


class NoCalibration(PanTiltError):
    """Pointing asked of a head without an active calibration."""


class Unsupported(PanTiltError):
    """The unit can't do what was asked (e.g. Pelco-D can't set the speed of position moves)."""


class Superseded(PanTiltError):
    """A pending move replaced by a newer one (or cancelled by a halt) before it was sent."""


class Expired(PanTiltError):
    """A command that arrived after its ``Meta.expires_at``: never executed."""


class Duplicate(PanTiltError):
    """A second command with a ``Meta.request_id`` already seen for the head: never executed."""


class TooMany(PanTiltError):
    """Something a head keeps a bounded number of (its presets) is full: remove one first."""


class CalibrationCancelled(CalibrationError):
    """A calibration run was cancelled (by a caller, or by the service stopping); nothing was solved."""


#: (exception class, kind), most specific first: the first match names the error
KINDS: list[tuple[type[BaseException], str]] = [
    (NotFound, "not_found"),
    (Unauthorized, "unauthorized"),
    (Forbidden, "forbidden"),
    (BusyError, "busy"),
    (NoCalibration, "no_calibration"),
    (Superseded, "superseded"),
    (Expired, "expired"),
    (Duplicate, "duplicate"),
    (TooMany, "too_many"),
    (LimitError, "limit"),
    (Unsupported, "unsupported"),
    (PointingError, "pointing"),
    (CalibrationError, "calibration"),
    (ConfigError, "invalid"),
    (CommandTimeout, "timeout"),
    (UnavailableError, "unavailable"),
    (UnitError, "unit_refused"),
    (ProtocolError, "protocol"),
    (PanTiltError, "refused"),
    (sqlite3.Error, "storage"),   # the database failed (e.g. a full disk): the service, not the caller
]


def error_kind(e: BaseException) -> str:
    """The one kind string for ``e`` ("not_found", "busy", "limit", ...); "internal" for a bug."""
    for cls, kind in KINDS:
        if isinstance(e, cls):
            return kind
    return "internal"
