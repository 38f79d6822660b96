"""The one error table: each refusal's kind as every door's wire shows it.

A kind is what :func:`pantilt_service.core.errors.error_kind` names a core refusal ("busy",
"limit", "storage", ... and "internal" for a bug), or a refusal only a door can make before the
core sees anything (a body that isn't JSON, a payload too large, an unknown MQTT verb). For each,
:data:`TABLE` holds the HTTP status REST answers, the SOAP fault ONVIF answers (code, ``ter:``
subcodes, the HTTP status of the fault), the ``status`` of an MQTT reply and hamlib's error a
rotctld client gets. Doors read it here
and nowhere else, so a kind added to the core is refused alike by every door, and the test that
every kind is in the table (tests/service/test_error_table.py) keeps it so.

:func:`error_body` is the JSON body of a refusal (REST's answer, an MQTT reply's ``body``), made
here once so that a database failure, a limit or a bad key reads the same on both.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass

from ..core.errors import KINDS, ConfigError, LimitError, error_kind


@dataclass(frozen=True)
class Wire:
    """How one kind of refusal looks on every door."""
    http: int                        # REST's status
    soap_code: str                   # "Sender": the request is wrong; "Receiver": the device can't now
    soap_subcodes: tuple[str, ...]   # ONVIF Core's ter: subcodes (an operation may refine the second)
    soap_http: int                   # the fault's HTTP status (400 for Sender, SOAP's HTTP binding)
    mqtt: int                        # an MQTT reply's "status": REST's status for the same thing
    rotctld: str                     # hamlib's error (a key of rotctld.protocol.RPRT), sent as "RPRT -N"

    @property
    def is_sender(self) -> bool:
        return self.soap_code == "Sender"


def _w(http: int, code: str, subcodes: tuple[str, ...], rotctld: str, soap_http: int | None = None,
       mqtt: int | None = None) -> Wire:
    return Wire(http, code, subcodes, soap_http if soap_http is not None else (400 if code == "Sender" else http),
                mqtt if mqtt is not None else http, rotctld)


_ARG = "ter:InvalidArgVal"
_ACTION = "ter:Action"

#: kind -> its wire forms. The core's kinds (core/errors.py KINDS), "internal", then the doors' own.
TABLE: dict[str, Wire] = {
    "not_found": _w(404, "Sender", (_ARG, "ter:NoEntity"), "invalid"),
    # (401 on SOAP too: HTTP Digest clients answer the challenge that comes with it)
    "unauthorized": _w(401, "Sender", ("ter:NotAuthorized",), "rejected", soap_http=401),
    "forbidden": _w(403, "Sender", ("ter:NotAuthorized",), "rejected"),
    "busy": _w(409, "Receiver", (_ACTION, "ter:Busy"), "busy"),
    "no_calibration": _w(409, "Receiver", (_ACTION, "ter:NoCalibration"), "unavailable"),
    "superseded": _w(409, "Receiver", (_ACTION, "ter:Superseded"), "rejected"),
    "expired": _w(409, "Sender", (_ARG, "ter:Expired"), "rejected"),
    "duplicate": _w(409, "Sender", (_ARG, "ter:Duplicate"), "rejected"),
    "too_many": _w(409, "Receiver", (_ACTION, "ter:TooManyPresets"), "rejected"),
    "limit": _w(422, "Sender", (_ARG, "ter:InvalidPosition"), "invalid"),
    "unsupported": _w(422, "Receiver", ("ter:ActionNotSupported",), "not_implemented", soap_http=400),
    "pointing": _w(422, "Sender", (_ARG, "ter:InvalidTranslation"), "invalid"),
    "calibration": _w(422, "Receiver", (_ACTION,), "rejected", soap_http=409),
    "invalid": _w(422, "Sender", (_ARG,), "invalid"),
    "timeout": _w(504, "Receiver", (_ACTION, "ter:Timeout"), "timeout"),
    "unavailable": _w(503, "Receiver", (_ACTION, "ter:Unavailable"), "unavailable"),
    "unit_refused": _w(422, "Receiver", (_ACTION, "ter:UnitRefused"), "rejected", soap_http=409),
    "protocol": _w(502, "Receiver", (_ACTION, "ter:Protocol"), "protocol"),
    "refused": _w(400, "Receiver", (_ACTION,), "rejected", soap_http=409),
    # the service's own database failed (a full disk, a read-only file): not the caller's fault, try later
    "storage": _w(503, "Receiver", (_ACTION, "ter:Storage"), "io"),
    "internal": _w(500, "Receiver", (_ACTION,), "internal"),
    # refusals a door makes before the core sees anything
    "validation": _w(422, "Sender", (_ARG,), "invalid"),
    "invalid_json": _w(400, "Sender", (_ARG,), "protocol"),
    # ONVIF's generic fault for a message it won't take (as ONVIF clients have seen it from this device)
    "too_large": _w(413, "Sender", ("ter:InvalidArgs",), "invalid", soap_http=413),
    "misdirected": _w(421, "Sender", ("ter:NotAuthorized",), "rejected", soap_http=421),
    "unknown_verb": _w(404, "Sender", ("ter:ActionNotSupported",), "not_implemented"),
    "method_not_allowed": _w(405, "Sender", ("ter:ActionNotSupported",), "not_implemented", soap_http=405),
    "bad_request": _w(400, "Sender", ("ter:InvalidArgs",), "invalid"),
}

#: the kinds the core can raise (core/errors.py), and "internal" for a bug
CORE_KINDS: tuple[str, ...] = (*dict.fromkeys(kind for _, kind in KINDS), "internal")

INTERNAL_DETAIL = "internal error (a bug; see the service log)"


def wire(kind: str) -> Wire:
    """The wire forms of ``kind``; an unknown kind is a bug's (500), never a caller's fault by accident."""
    return TABLE.get(kind, TABLE["internal"])


def detail_of(e: BaseException, kind: str | None = None) -> str:
    """What a person reads about ``e``: its message, a database failure said as one, never a bug's insides."""
    kind = kind or error_kind(e)
    if kind == "internal":
        return INTERNAL_DETAIL
    detail = str(e) or type(e).__name__
    if isinstance(e, sqlite3.Error):
        detail = f"the service's database can't be used: {detail}"
    return detail


def error_body(e: BaseException) -> tuple[str, dict]:
    """``(kind, {"detail", "error", ...})`` for a refusal: a limit adds axis, requested and limits, a
    bad setting its key."""
    kind = error_kind(e)
    body = {"detail": detail_of(e, kind), "error": kind}
    if isinstance(e, LimitError):
        body.update(axis=e.axis, requested=e.requested, limits=list(e.limits) if e.limits is not None else None)
    if isinstance(e, ConfigError) and getattr(e, "key", None):
        body["key"] = e.key
    return kind, body
