"""SOAP faults: the one place where a refusal becomes ONVIF's wire form.

ONVIF's Core specification names a fault by its SOAP code (``Sender``: the
request is wrong; ``Receiver``: the device can't do it now) and one or two
``ter:`` subcodes. :func:`fault_for` maps the core's error kinds
(``pantilt_service.core.errors.error_kind``) to them; an operation whose
refusal has a more precise ONVIF subcode (a limit is ``ter:InvalidPosition`` for
an absolute move but ``ter:InvalidVelocity`` for a continuous one) passes it in.

HTTP statuses: 400 for Sender faults, as SOAP's HTTP binding has it; Receiver
faults keep the status REST gives the same refusal (409 busy, 503 unit
unreachable, 504 timed out), so only a bug is a 500.
"""

from __future__ import annotations

import logging

from lxml import etree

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


# error kind -> (SOAP code, subcodes, HTTP status)
KIND_FAULTS: dict[str, tuple[str, tuple[str, ...], int]] = {
    "not_found": ("Sender", ("ter:InvalidArgVal", "ter:NoEntity"), 400),
    "unauthorized": ("Sender", ("ter:NotAuthorized",), 400),
    "forbidden": ("Sender", ("ter:NotAuthorized",), 400),
    "busy": ("Receiver", ("ter:Action", "ter:Busy"), 409),
    "no_calibration": ("Receiver", ("ter:Action", "ter:NoCalibration"), 409),
    "superseded": ("Receiver", ("ter:Action", "ter:Superseded"), 409),
    "expired": ("Sender", ("ter:InvalidArgVal", "ter:Expired"), 400),
    "duplicate": ("Sender", ("ter:InvalidArgVal", "ter:Duplicate"), 400),
    "limit": ("Sender", ("ter:InvalidArgVal", "ter:InvalidPosition"), 400),
    "unsupported": ("Receiver", ("ter:ActionNotSupported",), 400),
    "pointing": ("Sender", ("ter:InvalidArgVal", "ter:InvalidTranslation"), 400),
    "calibration": ("Receiver", ("ter:Action",), 409),
    "invalid": ("Sender", ("ter:InvalidArgVal",), 400),
    "timeout": ("Receiver", ("ter:Action", "ter:Timeout"), 504),
    "unavailable": ("Receiver", ("ter:Action", "ter:Unavailable"), 503),
    "unit_refused": ("Receiver", ("ter:Action", "ter:UnitRefused"), 409),
    "protocol": ("Receiver", ("ter:Action", "ter:Protocol"), 502),
    "refused": ("Receiver", ("ter:Action",), 409),
    "internal": ("Receiver", ("ter:Action",), 500),
}


def fault_for(e: BaseException, *, limit: str | None = None, not_found: str | None = None) -> SoapFault:
    """The fault for exception ``e`` (a core refusal, or a bug).

    ``limit`` / ``not_found``: the ONVIF second-level subcode this operation gives those kinds
    (e.g. "ter:InvalidVelocity", "ter:NoToken").
    """
    if isinstance(e, SoapFault):
        return e
    from ..core.errors import error_kind
    kind = error_kind(e)
    code, subcodes, status = KIND_FAULTS[kind]
    if kind == "limit" and limit:
        subcodes = (subcodes[0], limit)
    if kind == "not_found" and not_found:
        subcodes = (subcodes[0], not_found)
    if kind == "internal":
        log.error("onvif: unexpected error", exc_info=e)
        reason = "internal error (a bug; see the service log)"
    else:
        reason = str(e) or type(e).__name__
    return SoapFault(reason, code=code, subcodes=subcodes, http_status=status, kind=kind)


def fault_element(f: SoapFault) -> etree._Element:
    """The ``s:Fault`` element of ``f`` (SOAP 1.2 part 1, 5.4)."""
    from .soap import el
    code = el("s:Code", el("s:Value", text=f"s:{f.code}"))
    parent = code
    for sub in f.subcodes:
        s = el("s:Subcode", el("s:Value", text=sub))
        parent.append(s)
        parent = s
    text = el("s:Text", text=f.reason)
    text.set("{http://www.w3.org/XML/1998/namespace}lang", "en")
    fault = el("s:Fault", code, el("s:Reason", text))
    if f.kind:
        fault.append(el("s:Detail", el("pt:Error", text=f.kind)))
    return fault
