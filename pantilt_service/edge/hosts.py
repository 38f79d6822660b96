"""Who may call without credentials: loopback Host names and the door's own Origin.

Without credentials a door trusts whoever reaches 127.0.0.1. Two things still tell a web page the
machine's browser shows from a local client:

- DNS rebinding: a page on ``evil.example`` rebinds its own name to 127.0.0.1 after loading; the
  browser then sends ``Host: evil.example`` with a matching ``Origin``, so only the Host name gives
  it away. :class:`LoopbackHost` answers only loopback names (and those the configuration gives:
  ``server.host``, ``server.cors_origins``), on every route and WebSocket.
- Cross-site requests: any page can make the browser send a body-less form POST or a ``text/plain``
  one (no CORS preflight) or open a WebSocket (no CORS at all); :class:`SameOrigin` refuses a
  state-changing request whose ``Origin`` is not the door's own (or a trusted one).
"""

from __future__ import annotations

import ipaddress
from urllib.parse import urlsplit

from .refusal import Render, json_refusal, send_refusal

LOOPBACK_NAMES = ("localhost",)


def host_name(value: str) -> str:
    """The name of a ``Host`` header without its port: ``[::1]:8000`` -> ``::1``, ``Localhost.`` -> ``localhost``."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1:value.find("]")] if "]" in value else value
    name, sep, port = value.rpartition(":")
    if sep and port.isdigit() and ":" not in name:
        value = name
    return value.rstrip(".")


def is_loopback_peer(ip: str | None) -> bool:
    """Whether a connection's peer address is this machine's loopback: a door without accounts serves
    only these (ONVIF, RTSP)."""
    try:
        return ip is not None and ipaddress.ip_address(ip).is_loopback
    except ValueError:
        return False


def is_loopback_name(name: str) -> bool:
    if name in LOOPBACK_NAMES:
        return True
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


class LoopbackHost:
    """Refuse requests (421) and WebSockets whose ``Host`` is not a loopback name or a configured one."""

    def __init__(self, app, names=(), render: Render = json_refusal):
        self.app, self.render = app, render
        self.names = set()
        for n in names:
            n = n.strip()
            if "//" in n:   # an origin such as http://ops.example:8080
                n = urlsplit(n).netloc
            if n and n not in ("0.0.0.0", "::"):
                self.names.add(host_name(n))

    def allowed(self, host: str) -> bool:
        name = host_name(host)
        return is_loopback_name(name) or name in self.names

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        host = next((v for k, v in scope.get("headers") or () if k == b"host"), None)
        # no Host at all: HTTP/1.0 from a script, never a browser
        if host is None or self.allowed(host.decode("latin-1")):
            return await self.app(scope, receive, send)
        if scope["type"] == "websocket":
            return await send({"type": "websocket.close", "code": 4421})   # an HTTP 403 before accept
        shown = host.decode("latin-1")[:64].encode("ascii", "backslashreplace").decode()
        await send_refusal(send, self.render, "misdirected",
                           f"Host {shown!r} refused: without credentials this service answers only to loopback "
                           "names (localhost, 127.0.0.1, [::1]) or server.host / server.cors_origins, so a web page "
                           "whose name was rebound to this machine can't use it; configure credentials ([[tokens]], "
                           "[[onvif.users]]) to serve other names")


class SameOrigin:
    """Without credentials, refuse browser requests that change things from a foreign ``Origin`` (403).

    Requests without an Origin (scripts, curl, NVRs) and same-origin ones (the dashboard) pass, and so
    do origins the configuration trusts (``server.cors_origins``).
    """

    SAFE = ("GET", "HEAD", "OPTIONS")

    def __init__(self, app, trusted=(), render: Render = json_refusal):
        self.app, self.render = app, render
        self.trusted = {o.rstrip("/").lower() for o in trusted}

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind == "websocket" or (kind == "http" and scope["method"] not in self.SAFE):
            headers = dict(scope.get("headers") or [])
            origin = headers.get(b"origin")
            if origin is not None and not self._same(origin.decode("latin-1"), headers.get(b"host", b"")):
                if kind == "websocket":
                    return await send({"type": "websocket.close", "code": 4403})   # an HTTP 403 before accept
                return await send_refusal(send, self.render, "forbidden",
                                          "cross-origin request refused: without credentials this service only "
                                          "takes changes from its own origin (or server.cors_origins)")
        return await self.app(scope, receive, send)

    def _same(self, origin: str, host: bytes) -> bool:
        origin = origin.strip().rstrip("/").lower()
        if origin in self.trusted:
            return True
        try:
            netloc = urlsplit(origin).netloc
        except ValueError:
            return False
        return bool(netloc) and netloc == host.decode("latin-1").strip().lower()
