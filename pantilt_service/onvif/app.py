"""The ONVIF device as an ASGI app: ``create_onvif_app(control, device) -> Starlette``.

Every POST under ``/onvif/`` is a SOAP call: read (at most ``MAX_REQUEST_BYTES``), parsed by
the hardened parser, authenticated (WS-UsernameToken against ``[[onvif.users]]``; without users
only loopback clients are served), dispatched by the body element's qualified name to one
handler of ``device``, ``media`` or ``ptz``, and answered with a SOAP 1.2 envelope. Every refusal
is a SOAP fault (``faults.py``), never a stack trace.

The operations ONVIF lets anyone call before authenticating (the Core specification's PRE_AUTH class:
GetSystemDateAndTime so a client can fix its clock skew, GetServices, GetCapabilities,
GetServiceCapabilities) answer without a token; everything else needs one when users are
configured: viewer for reading, the core's ``required_role`` for commands.
"""

from __future__ import annotations

import asyncio
import logging
import re
from dataclasses import dataclass, field

from lxml import etree
from starlette.applications import Starlette
from starlette.background import BackgroundTask
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Route

from ..auth import Principal, onvif_principal
from ..core.commands import Meta, required_role
from ..core.errors import Unauthorized
from ..edge.digest import Account, DigestAuth
from ..core.errors import Forbidden
from ..core.roles import require_role
from ..edge import http as edge
from ..edge.connections import over_limit
from ..edge.hosts import is_loopback_peer
from ..edge.error_table import wire
from . import device as device_ops
from . import events as events_ops
from . import media as media_ops
from . import ptz as ptz_ops
from .faults import SoapFault, fault_for, fault_of_kind
from .soap import MAX_REQUEST_BYTES, NS, Envelope, envelope, fault_element, parse_envelope, text_of
from .wsse import Authenticator, User

log = logging.getLogger("pantilt.onvif")

CONTENT_TYPE = "application/soap+xml; charset=utf-8"
PRE_AUTH = {(NS["tds"], "GetSystemDateAndTime"), (NS["tds"], "GetServices"), (NS["tds"], "GetCapabilities"),
            (NS["tds"], "GetServiceCapabilities"), (NS["trt"], "GetServiceCapabilities"),
            (NS["tptz"], "GetServiceCapabilities"), (NS["tev"], "GetServiceCapabilities")}
# answered before its nonce is claimed in the store: a halt waits for no disk (a replay only halts again)
HALT_FIRST = {(NS["tptz"], "Stop")}
LOCAL = Principal("admin", "onvif:local")
_HOST = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]{1,253})(:\d{1,5})?$")


@dataclass
class Device:
    """What the device says about itself; built once by the server (``server.py``)."""
    port: int                          # the ONVIF port (the service's own)
    rest_port: int                     # where snapshots and streams are
    host: str                          # the listen address; the Host header a client used wins in URLs
    endpoint: str                      # urn:uuid:... (WS-Discovery endpoint reference, serial number)
    stream_uri: str | None = None      # a template with {id}, instead of the head's MJPEG stream
    stream_encoding: str = "JPEG"
    rtsp: object | None = None         # the RTSP door's config (port: where it listens), when it runs
    pullpoints: events_ops.PullPoints = field(default_factory=events_ops.PullPoints)   # the event subscriptions

    def base(self, host_header: str | None, port: int | None = None) -> str:
        """``http://HOST:PORT`` as the client reached us (its Host header), else our listen address."""
        port = self.port if port is None else port
        host = self.host
        if host_header and _HOST.match(host_header.strip()):
            h = host_header.strip()
            host = h.rsplit(":", 1)[0] if not h.endswith("]") and ":" in h else h
        elif host in ("0.0.0.0", "", "::"):
            host = "127.0.0.1"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{port}"


class Call:
    """One SOAP call as a handler sees it."""

    def __init__(self, control, device: Device, env: Envelope, who: Principal | None, host_header: str | None,
                 path: str | None = None):
        self.control, self.device, self.env, self.who = control, device, env, who
        self.op = env.operation
        self.host_header = host_header
        self.path = path               # where the request was sent (an event subscription's own address)
        message_id = env.header_block(NS["wsa"], "MessageID")
        rid = (message_id.text or "").strip()[:128] if message_id is not None else None
        # a client retrying the same WS-Addressing message gets Duplicate, not a second move
        self.meta = Meta(request_id=rid or None, origin="onvif")

    @property
    def base(self) -> str:
        return self.device.base(self.host_header)

    def require(self, role: str) -> Principal:
        if self.who is None:
            raise fault_of_kind("unauthorized", "this operation needs a WS-UsernameToken (PasswordDigest) or HTTP "
                                                "Digest credentials of an [[onvif.users]] entry")
        try:
            return require_role(self.who, role, f"user {self.who.name}")
        except Forbidden as e:
            raise fault_for(e) from None

    def head(self, path: str = "tptz:ProfileToken") -> str:
        """The head a profile (or node / configuration) token names: tokens are head ids."""
        tag = path.partition(":")[2]
        token = text_of(self.op, path)
        if not token:
            raise SoapFault(f"{tag} is missing", subcodes=("ter:InvalidArgVal", "ter:NoProfile"))
        if token not in self.control.head_ids():
            sub = {"NodeToken": "ter:NoEntity", "ConfigurationToken": "ter:NoConfig",
                   "PTZConfigurationToken": "ter:NoConfig"}.get(tag, "ter:NoProfile")
            raise SoapFault(f"no {tag} {token[:64]!r} here (this device's tokens are its heads' ids: "
                            f"{', '.join(self.control.head_ids()) or 'none'})", subcodes=("ter:InvalidArgVal", sub))
        return token

    async def run(self, head: str, command, *, limit: str | None = None, not_found: str | None = None):
        """Authorise ``command`` by the core's least role for it, then hand it to the core."""
        self.require(required_role(command))
        try:
            return await self.control.execute(head, command, self.who, self.meta)
        except SoapFault:
            raise
        except Exception as e:
            raise fault_for(e, limit=limit, not_found=not_found) from None


OPERATIONS = {**device_ops.OPERATIONS, **media_ops.OPERATIONS, **ptz_ops.OPERATIONS, **events_ops.OPERATIONS}


def _soap(body: etree._Element | None, status: int = 200, headers=()) -> Response:
    return Response(envelope(body, headers), status_code=status, media_type=CONTENT_TYPE)


def _fault(f: SoapFault) -> Response:
    return _soap(fault_element(f), f.http_status)


async def _read(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            if int(declared) > limit:
                raise fault_of_kind("too_large", f"the request is {int(declared)} bytes; this device takes at most "
                                                 f"{limit}")
        except ValueError:
            raise fault_of_kind("bad_request", "bad Content-Length") from None
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise fault_of_kind("too_large", f"the request is larger than {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


STOP = (NS["tptz"], "Stop")


def edge_refusal(kind: str, detail: str) -> tuple[int, str, bytes]:
    """A refusal of the HTTP edge (a rebound Host, a foreign Origin, a bug) as this door's SOAP fault: the
    one error table's row for ``kind`` (edge.error_table), as every other refusal of this door. The edge
    refuses before any SOAP is read, so its HTTP status is the table's HTTP one (a foreign page gets the
    403 REST gives it), where a refusal made reading the envelope has the SOAP binding's."""
    f = fault_of_kind(kind, detail)
    return wire(kind).http, CONTENT_TYPE, envelope(fault_element(f))


def is_halt(method: bytes, path: bytes) -> bool:
    """Which requests may be a halt (PTZ Stop is told by the body): every SOAP POST, checked in ``soap``."""
    return method == b"POST" and path.startswith(b"/onvif/")


def create_onvif_app(control, device: Device, users: list[User] | None = None, *,
                     max_request_bytes: int = MAX_REQUEST_BYTES, nonce_store=None, names=(), trusted_origins=(),
                     counter=None) -> Starlette:
    """``nonce_store``: where accepted nonces outlive the process (default: the service's store);
    ``names``: the Host names (beside loopback ones) served without users; ``trusted_origins``: the
    origins (beside its own) a browser may change things from without users (``server.cors_origins``)."""
    if nonce_store is None:
        nonce_store = getattr(getattr(control, "service", None), "store", None)
    auth = Authenticator(users or [], store=nonce_store)
    # HTTP Digest beside WS-UsernameToken (ONVIF Core 5.9.1): a client that sends nothing gets the 401
    # challenge and answers it; the same accounts, whose principals are named as UsernameToken's are
    digest = DigestAuth([Account(u.username, u.password, onvif_principal(u.role, u.username))
                         for u in users or []])

    def by_digest(request: Request) -> Principal | None:
        header = request.headers.get("authorization")
        if not header or not header.lower().startswith("digest"):
            return None
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        try:
            return digest.verify(request.method, header, target)
        except Unauthorized as e:
            f = SoapFault(f"HTTP Digest: {e}", subcodes=("ter:NotAuthorized",), kind="unauthorized",
                          http_status=401)
            f.stale = getattr(e, "stale", False)
            raise f from None

    async def claim(token) -> None:
        # a committed SQLite write: off this loop, so other requests (and a Stop) don't wait for the disk
        if token is not None:
            await asyncio.to_thread(auth.claim, token)

    async def claim_after_halt(token, client) -> None:
        try:
            await claim(token)
        except Exception as e:   # a replay after a restart only halted again, which is all a Stop does
            log.info("onvif: Stop from %s: its nonce claim failed after the halt: %s", client, e)

    async def soap(request: Request) -> Response:
        client = request.client.host if request.client else None
        try:
            if not auth.required and not is_loopback_peer(client):
                raise fault_of_kind("forbidden", "no [[onvif.users]] are configured, so this device serves only "
                                                 "clients on its own machine")
            if request.method != "POST":
                raise fault_of_kind("method_not_allowed", "SOAP requests are HTTP POSTs")
            env = parse_envelope(await _read(request, max_request_bytes), limit=max_request_bytes)
            key = (env.namespace, env.name)
            if over_limit(request.scope) and key != STOP:
                raise SoapFault("this device is at its connection limit: only PTZ Stop is served now; try again",
                                code="Receiver", subcodes=("ter:Action", "ter:Busy"), http_status=503,
                                kind="unavailable")
            entry = OPERATIONS.get(key)
            if entry is None:
                known = key[0] in (NS["tds"], NS["trt"], NS["tptz"], NS["tev"], NS["wsnt"])
                raise SoapFault(f"optional action not implemented: {env.name}" if known else
                                f"unknown operation {{{key[0][:100]}}}{key[1][:64]}",
                                code="Receiver" if known else "Sender",
                                subcodes=("ter:ActionNotSupported",) if known else ("ter:UnknownAction",),
                                http_status=400)
            handler, role = entry
            token = None
            if not auth.required:
                who = LOCAL
            elif key in PRE_AUTH:
                who = None   # answered to anyone; a token on it (maybe from a skewed clock) is not checked
            else:
                token = auth.verify(env)
                who = by_digest(request) if token is None else token.principal
            call = Call(control, device, env, who, request.headers.get("host"), request.url.path)
            if key not in PRE_AUTH:
                call.require(role or "viewer")   # commands: the core's role for the command, in Call.run
            after = None
            if key in HALT_FIRST:
                result = await handler(call)
                after = BackgroundTask(claim_after_halt, token, client)   # once the answer is out
            else:
                await claim(token)
                result = await handler(call)
        except SoapFault as f:
            if f.kind not in (None, "unauthorized", "forbidden", "invalid", "not_found", "limit"):
                log.info("onvif: %s from %s: %s", f.code, client, f.reason)
            response = _fault(f)
            if f.http_status == 401:
                response.headers["WWW-Authenticate"] = digest.challenge(stale=getattr(f, "stale", False))
            return response
        except Exception as e:   # a bug: still a SOAP fault, and logged
            return _fault(fault_for(e))
        body, headers = result if isinstance(result, tuple) else (result, ())
        response = _soap(body, headers=headers)
        response.background = after
        return response

    app = Starlette(routes=[Route("/onvif/{path:path}", soap, methods=["GET", "POST", "PUT", "DELETE"])])
    # without users: the loopback-peer rule above, and the edge's Host and Origin rules for a browser on
    # this machine (a text/plain POST of a ContinuousMove needs no preflight)
    edge.install(app, edge.EdgePolicy(open=not auth.required, names=list(names),
                                      trusted_origins=list(trusted_origins), max_body_bytes=max_request_bytes),
                 counter=counter, render=edge_refusal)
    return app
