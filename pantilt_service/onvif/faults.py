"""SOAP faults: the one place where a refusal becomes ONVIF's wire form.

ONVIF's Core specification names a fault by its SOAP code (``Sender``: the
request is wrong; ``Receiver``: the device can't do it now) and one or two
``ter:`` subcodes. :func:`fault_for` renders the core's error kinds as the one error table
(``pantilt_service.edge.error_table``) has them; an operation whose
refusal has a more precise ONVIF subcode (a limit is ``ter:InvalidPosition`` for
an absolute move but ``ter:InvalidVelocity`` for a continuous one) passes it in.

HTTP statuses: 400 for Sender faults, as SOAP's HTTP binding has it; Receiver
faults keep the status REST gives the same refusal (409 busy, 503 unit
unreachable, 504 timed out), so only a bug is a 500.
"""

from __future__ import annotations

import logging

log = logging.getLogger("pantilt.onvif")


class SoapFault(Exception):
    """A refusal on its way to the client: SOAP code, ONVIF subcodes, a human-readable reason."""

    def __init__(self, reason: str, *, code: str = "Sender", subcodes: tuple[str, ...] = (),
                 http_status: int | None = None, kind: str | None = None):
        super().__init__(reason)
        self.reason = reason
        self.code = code
        self.subcodes = tuple(subcodes)
        self.http_status = http_status or (400 if code in ("Sender", "VersionMismatch", "MustUnderstand") else 500)
        self.kind = kind

    def __repr__(self) -> str:
        return f"SoapFault({self.code}/{'/'.join(self.subcodes)}: {self.reason!r})"


def fault_of_kind(kind: str, reason: str) -> SoapFault:
    """The fault of a refusal this door (or the HTTP edge in front of it) makes before the core sees
    anything: a body too large, a GET, a rebound Host, as the one error table's row for ``kind``."""
    from ..edge.error_table import wire
    w = wire(kind)
    return SoapFault(reason, code=w.soap_code, subcodes=w.soap_subcodes, http_status=w.soap_http, kind=kind)


def fault_for(e: BaseException, *, limit: str | None = None, not_found: str | None = None) -> SoapFault:
    """The fault for exception ``e`` (a core refusal, or a bug), as the one error table has its kind.

    ``limit`` / ``not_found``: the ONVIF second-level subcode this operation gives those kinds
    (e.g. "ter:InvalidVelocity", "ter:NoToken").
    """
    if isinstance(e, SoapFault):
        return e
    from ..edge.error_table import detail_of, error_body, wire
    kind, _ = error_body(e)
    w = wire(kind)
    subcodes = w.soap_subcodes
    if kind == "limit" and limit:
        subcodes = (subcodes[0], limit)
    if kind == "not_found" and not_found:
        subcodes = (subcodes[0], not_found)
    if kind == "internal":
        log.error("onvif: unexpected error", exc_info=e)
    return SoapFault(detail_of(e, kind), code=w.soap_code, subcodes=subcodes, http_status=w.soap_http, kind=kind)
