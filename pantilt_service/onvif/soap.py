"""SOAP 1.2 envelopes: read a request with a hardened parser, write a response.

A request is refused before parsing when it is larger than ``MAX_REQUEST_BYTES``
(ONVIF PTZ requests are a few hundred bytes; 64 KiB leaves room for verbose
clients). The parser resolves no entities, loads no DTD, touches no network and
keeps libxml2's default depth and size limits (``huge_tree=False``); a document
that carries a DTD at all is refused, since SOAP forbids one (SOAP 1.2 part 1,
5) and a DTD is where entity bombs and external entities live.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from lxml import etree

from .faults import SoapFault, fault_of_kind

MAX_REQUEST_BYTES = 64 * 1024

SOAP12 = "http://www.w3.org/2003/05/soap-envelope"
SOAP11 = "http://schemas.xmlsoap.org/soap/envelope/"

NS = {
    "s": SOAP12,
    "tt": "http://www.onvif.org/ver10/schema",
    "tds": "http://www.onvif.org/ver10/device/wsdl",
    "trt": "http://www.onvif.org/ver10/media/wsdl",
    "tptz": "http://www.onvif.org/ver20/ptz/wsdl",
    "ter": "http://www.onvif.org/ver10/error",
    "wsse": "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-secext-1.0.xsd",
    "wsu": "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-1.0.xsd",
    "wsa": "http://www.w3.org/2005/08/addressing",
    "pt": "urn:pantilt:onvif",
    "tev": "http://www.onvif.org/ver10/events/wsdl",
    "wsnt": "http://docs.oasis-open.org/wsn/b-2",
    "wstop": "http://docs.oasis-open.org/wsn/t-1",
    "tns1": "http://www.onvif.org/ver10/topics",
    "wsrf-rw": "http://docs.oasis-open.org/wsrf/rw-2",
}

# header blocks this device acts on (or may safely ignore): a mustUnderstand one outside these is a fault
_UNDERSTOOD = {NS["wsse"], NS["wsa"], "http://schemas.xmlsoap.org/ws/2004/08/addressing"}


_NO_DTD = "a SOAP message must not contain a document type declaration (DTD) or entity declarations"


def _parser() -> etree.XMLParser:
    return etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False, dtd_validation=False,
                           huge_tree=False, remove_comments=True, remove_pis=True, collect_ids=False)


def parse_xml(data: bytes, *, limit: int = MAX_REQUEST_BYTES) -> etree._Element:
    """The root element of ``data``, or a Sender fault saying why it isn't acceptable XML."""
    if len(data) > limit:
        raise fault_of_kind("too_large", f"the request is {len(data)} bytes; this device takes at most {limit}")
    if not data.strip():
        raise SoapFault("the request body is empty; send a SOAP 1.2 envelope", subcodes=("ter:WellFormed",))
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:   # the common (UTF-8) case, said plainly; docinfo below for the rest
        raise SoapFault(_NO_DTD, subcodes=("ter:WellFormed",))
    try:
        root = etree.fromstring(data, parser=_parser())
    except etree.XMLSyntaxError as e:
        raise SoapFault(f"the request is not well-formed XML: {str(e)[:200]}",
                        subcodes=("ter:WellFormed",)) from None
    except ValueError as e:   # e.g. "Unicode strings with encoding declaration are not supported"
        raise SoapFault(f"the request can't be read as XML: {str(e)[:200]}", subcodes=("ter:WellFormed",)) from None
    if root is None:
        raise SoapFault("the request holds no XML element", subcodes=("ter:WellFormed",))
    docinfo = root.getroottree().docinfo
    if docinfo.doctype or docinfo.internalDTD is not None or docinfo.externalDTD is not None:
        raise SoapFault(_NO_DTD, subcodes=("ter:WellFormed",))
    for el in root.iter():
        if not isinstance(el.tag, str):   # an entity reference left unresolved
            raise SoapFault("entity references are not accepted", subcodes=("ter:WellFormed",))
    return root


@dataclass
class Envelope:
    """A parsed request: its header blocks and the one operation element of its body."""
    header: etree._Element | None
    operation: etree._Element

    @property
    def namespace(self) -> str:
        return etree.QName(self.operation).namespace or ""

    @property
    def name(self) -> str:
        return etree.QName(self.operation).localname

    def header_block(self, namespace: str, name: str) -> etree._Element | None:
        if self.header is None:
            return None
        return self.header.find(f"{{{namespace}}}{name}")


def parse_envelope(data: bytes, *, limit: int = MAX_REQUEST_BYTES) -> Envelope:
    root = parse_xml(data, limit=limit)
    q = etree.QName(root)
    if q.localname == "Envelope" and q.namespace == SOAP11:
        raise SoapFault("SOAP 1.1 envelopes are not supported; ONVIF speaks SOAP 1.2 "
                        f"(envelope namespace {SOAP12})", code="VersionMismatch")
    if q.localname != "Envelope" or q.namespace != SOAP12:
        raise SoapFault(f"the document element is {{{q.namespace or ''}}}{q.localname}, not a SOAP 1.2 Envelope",
                        code="VersionMismatch" if q.localname == "Envelope" else "Sender",
                        subcodes=() if q.localname == "Envelope" else ("ter:WellFormed",))
    header = body = None
    for child in root:
        cq = etree.QName(child)
        if cq.namespace == SOAP12 and cq.localname == "Header" and header is None and body is None:
            header = child
        elif cq.namespace == SOAP12 and cq.localname == "Body" and body is None:
            body = child
        else:
            raise SoapFault(f"unexpected element {cq.localname!r} in the SOAP envelope", subcodes=("ter:WellFormed",))
    if body is None:
        raise SoapFault("the SOAP envelope has no Body", subcodes=("ter:WellFormed",))
    if header is not None:
        for block in header:
            mu = block.get(f"{{{SOAP12}}}mustUnderstand", "false").strip().lower()
            if mu in ("1", "true") and etree.QName(block).namespace not in _UNDERSTOOD:
                raise SoapFault(f"header block {etree.QName(block).localname!r} is marked mustUnderstand and "
                                "this device does not understand it", code="MustUnderstand")
    ops = list(body)
    if len(ops) != 1:
        raise SoapFault(f"the SOAP Body must hold exactly one operation element, not {len(ops)}",
                        subcodes=("ter:InvalidArgs",))
    return Envelope(header, ops[0])


# -- writing ---------------------------------------------------------------------------------------

def q(prefix: str, name: str) -> str:
    return f"{{{NS[prefix]}}}{name}"


def el(tag: str, *children, text=None, **attrs) -> etree._Element:
    """``el("tt:Name", child, ..., text="x", token="a")``: an element in one of :data:`NS`'s namespaces."""
    prefix, _, name = tag.partition(":")
    e = etree.Element(q(prefix, name), {k: _attr(v) for k, v in attrs.items() if v is not None})
    if text is not None:
        e.text = _attr(text)
    for c in children:
        if c is not None:
            e.append(c)
    return e


def _attr(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if v == v and v not in (float("inf"), float("-inf")) else ("INF" if v > 0 else "-INF")
    return str(v)


def envelope(body: etree._Element | None, headers=()) -> bytes:
    """A SOAP 1.2 envelope around ``body`` (an operation's response element, or a Fault)."""
    root = etree.Element(q("s", "Envelope"), nsmap={p: NS[p] for p in ("s", "tt", "tds", "trt", "tptz", "ter", "tev", "wsnt", "tns1",
                                                                 "wsrf-rw")})
    if headers:
        h = etree.SubElement(root, q("s", "Header"))
        for block in headers:
            h.append(block)
    b = etree.SubElement(root, q("s", "Body"))
    if body is not None:
        b.append(body)
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8")


def text_of(parent: etree._Element, tag: str) -> str | None:
    """The stripped text of ``parent``'s child ``tag`` ("tptz:ProfileToken"), None when it is absent."""
    prefix, _, name = tag.partition(":")
    child = parent.find(q(prefix, name))
    if child is None:
        return None
    return (child.text or "").strip()


# -- XML Schema values ------------------------------------------------------------------------------

_DURATION = re.compile(r"^(-)?P(?:(\d+)D)?(?:T(?:(\d+)H)?(?:(\d+)M)?(?:(\d+(?:\.\d+)?)S)?)?$")


def parse_duration(s: str, what: str = "duration") -> float:
    """An xs:duration without years or months ("PT1S", "PT0.5S", "P0DT0H1M") as seconds."""
    t = s.strip()
    m = _DURATION.match(t) if len(t) <= 64 else None
    if not m or t in ("P", "PT", "-P") or t.endswith("T"):
        raise SoapFault(f"{what} {t[:64]!r} is not an xs:duration such as PT1S or PT0.5S",
                        subcodes=("ter:InvalidArgVal",))
    neg, d, h, mi, sec = m.groups()
    value = int(d or 0) * 86400 + int(h or 0) * 3600 + int(mi or 0) * 60 + float(sec or 0)
    return -value if neg else value


def format_duration(seconds: float) -> str:
    return f"PT{seconds:g}S"


def parse_bool(s: str | None, what: str, default: bool) -> bool:
    if s is None:
        return default
    t = s.strip().lower()
    if t in ("true", "1"):
        return True
    if t in ("false", "0"):
        return False
    raise SoapFault(f"{what} must be true or false, not {s[:32]!r}", subcodes=("ter:InvalidArgVal",))


def parse_float(s: str | None, what: str) -> float:
    """An xs:float attribute; NaN and infinities are refused (no head moves to them)."""
    if s is None:
        raise SoapFault(f"{what} is missing", subcodes=("ter:InvalidArgVal",))
    try:
        v = float(s.strip()) if len(s) <= 64 else float("nan")
    except ValueError:
        v = float("nan")
    if not math.isfinite(v):
        raise SoapFault(f"{what} must be a finite number, not {s[:32]!r}", subcodes=("ter:InvalidArgVal",))
    return v


def fault_element(f: SoapFault) -> etree._Element:
    """The ``s:Fault`` element of ``f`` (SOAP 1.2 part 1, 5.4)."""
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
