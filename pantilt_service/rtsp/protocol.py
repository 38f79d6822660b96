"""RTSP/1.0 messages (RFC 2326): requests read off a stream, responses written, Transport headers.

Pure text handling, no sockets: the door (``door.py``) reads with :func:`read_message` and writes
what :func:`response` makes.
"""

from __future__ import annotations

import asyncio
import re
from dataclasses import dataclass, field
from urllib.parse import urlsplit

MAX_HEADER_BYTES = 8192       # a request line and headers; RTSP clients send a few hundred bytes
MAX_BODY_BYTES = 4096         # GET_PARAMETER / SET_PARAMETER bodies; nothing else has one
METHODS = ("OPTIONS", "DESCRIBE", "SETUP", "PLAY", "PAUSE", "TEARDOWN", "GET_PARAMETER", "SET_PARAMETER")
SERVER = "pantilt"

REASONS = {200: "OK", 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found",
           405: "Method Not Allowed", 413: "Request Entity Too Large", 453: "Not Enough Bandwidth",
           454: "Session Not Found", 455: "Method Not Valid in This State", 459: "Aggregate Operation Not Allowed",
           461: "Unsupported Transport", 500: "Internal Server Error", 501: "Not Implemented",
           503: "Service Unavailable", 505: "RTSP Version Not Supported"}


class Malformed(Exception):
    """A request this server can't read; answered 400 (or ``status``) and the connection closed."""

    def __init__(self, reason: str, status: int = 400):
        super().__init__(reason)
        self.status = status


@dataclass
class Request:
    method: str
    url: str
    version: str
    headers: dict[str, str]          # names lower-cased; a repeated header keeps its last value
    body: bytes = b""

    @property
    def cseq(self) -> str | None:
        return self.headers.get("cseq")

    @property
    def path(self) -> str:
        """The URL's path without its leading slash: ``HEAD`` or ``HEAD/trackID=0``."""
        if self.url == "*":
            return ""
        return urlsplit(self.url).path.strip("/")

    @property
    def session(self) -> str | None:
        s = self.headers.get("session")
        return s.split(";", 1)[0].strip() if s else None


@dataclass
class Interleaved:
    """A ``$``-framed packet a client sent on the RTSP connection (RTCP receiver reports over TCP)."""
    channel: int
    data: bytes = field(repr=False)


async def read_message(reader: asyncio.StreamReader) -> Request | Interleaved | None:
    """The next request (or interleaved packet); None at the end of the stream."""
    first = await reader.read(1)
    if not first:
        return None
    if first == b"$":
        head = await reader.readexactly(3)
        return Interleaved(head[0], await reader.readexactly(int.from_bytes(head[1:3], "big")))
    try:
        rest = await reader.readuntil(b"\r\n\r\n")
    except asyncio.LimitOverrunError:
        raise Malformed(f"the request's headers are longer than {MAX_HEADER_BYTES} bytes", 413) from None
    except asyncio.IncompleteReadError:
        return None
    text = (first + rest).decode("utf-8", "replace")
    lines = text.split("\r\n")
    parts = lines[0].split(" ")
    if len(parts) != 3:
        raise Malformed(f"bad request line {lines[0][:80]!r} (METHOD URL RTSP/1.0)")
    method, url, version = parts
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if not line:
            continue
        name, sep, value = line.partition(":")
        if not sep or not name.strip():
            raise Malformed(f"bad header line {line[:80]!r}")
        headers[name.strip().lower()] = value.strip()
    body = b""
    length = headers.get("content-length")
    if length is not None:
        if not length.isdigit():
            raise Malformed(f"bad Content-Length {length[:20]!r}")
        if int(length) > MAX_BODY_BYTES:
            raise Malformed(f"the request body is {length} bytes; this server takes at most {MAX_BODY_BYTES}", 413)
        body = await reader.readexactly(int(length))
    return Request(method, url, version, headers, body)


def response(status: int, cseq: str | None, headers: dict[str, str] | None = None, body: bytes = b"") -> bytes:
    lines = [f"RTSP/1.0 {status} {REASONS.get(status, 'Error')}"]
    if cseq is not None:
        lines.append(f"CSeq: {cseq}")
    lines.append(f"Server: {SERVER}")
    for k, v in (headers or {}).items():
        lines.append(f"{k}: {v}")
    if body or status >= 400:
        lines.append(f"Content-Length: {len(body)}")
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


@dataclass(frozen=True)
class Transport:
    """What a client asked for in SETUP: UDP to ``client_ports``, or TCP on ``interleaved`` channels."""
    tcp: bool
    client_ports: tuple[int, int] | None = None
    interleaved: tuple[int, int] | None = None


_RANGE = re.compile(r"^(\d{1,5})(?:-(\d{1,5}))?$")


def _pair(value: str, what: str) -> tuple[int, int]:
    m = _RANGE.match(value.strip())
    if m is None:
        raise Malformed(f"bad {what} {value[:40]!r} in the Transport header", 461)
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) else a + 1
    if not (0 <= a <= 65535 and 0 <= b <= 65535):
        raise Malformed(f"{what} {value[:40]!r} is outside 0..65535", 461)
    return a, b


def parse_transport(header: str | None) -> Transport:
    """The first offer in a Transport header this server can serve; raises :class:`Malformed` (461)."""
    if not header:
        raise Malformed("SETUP needs a Transport header (RTP/AVP;unicast;client_port=A-B or "
                        "RTP/AVP/TCP;unicast;interleaved=0-1)", 461)
    refusals = []
    for offer in header.split(","):
        fields = [f.strip() for f in offer.split(";") if f.strip()]
        if not fields:
            continue
        spec, params = fields[0].upper(), {}
        for f in fields[1:]:
            k, _, v = f.partition("=")
            params[k.strip().lower()] = v.strip()
        if "multicast" in params:
            refusals.append("multicast is not served")
            continue
        if spec in ("RTP/AVP/TCP",):
            channels = _pair(params["interleaved"], "interleaved") if "interleaved" in params else (0, 1)
            return Transport(True, interleaved=channels)
        if spec in ("RTP/AVP", "RTP/AVP/UDP"):
            if "client_port" not in params:
                refusals.append("RTP/AVP over UDP needs client_port=A-B")
                continue
            return Transport(False, client_ports=_pair(params["client_port"], "client_port"))
        refusals.append(f"{fields[0][:32]} is not a transport this server has")
    raise Malformed("no transport this server can serve: " + "; ".join(refusals or ["none offered"]), 461)
