"""The Host check of the no-token mode: only loopback names reach the API (DNS rebinding).

Without tokens the API trusts whoever reaches 127.0.0.1. A page on ``evil.example`` can rebind
its own name to 127.0.0.1 after loading; the browser then sends ``Host: evil.example`` with a
matching ``Origin``, so the same-origin check passes and the page reads and drives the API as
if it were the dashboard. The name it used is what gives it away: only loopback names (and the
ones the configuration gives: ``server.host``, ``server.cors_origins``) are answered, on every
route and the jog socket.
"""

from __future__ import annotations

import ipaddress
import json
from urllib.parse import urlsplit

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

    def __init__(self, app, names=()):
        self.app = app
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
        payload = json.dumps({
            "detail": f"Host {shown!r} refused: without tokens this service answers only to loopback names "
                      "(localhost, 127.0.0.1, [::1]) or server.host / server.cors_origins, so a web page whose "
                      "name was rebound to this machine can't use it; configure [[tokens]] to serve other names",
            "error": "misdirected"}).encode()
        await send({"type": "http.response.start", "status": 421,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(payload)).encode())]})
        await send({"type": "http.response.body", "body": payload})
