"""The FastAPI app: ``create_app(config, *, store_path=None) -> FastAPI``.

Routers per resource under ``/api/v1``; exceptions map to HTTP statuses in
one place (:func:`install_error_handlers`); bearer-token auth; a request body
size limit; CORS only when configured; the dashboard served at ``/``.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from .api.guards import LoopbackHost
from .api.routes.events import SseCache
from .api.routes.heads import HeadJson
from .auth import Auth, install_log_redaction
from .camera_feed import CameraFeeds
from .config import Config
from .core.control import Control
from .core.service import Service
from .edge.http_errors import install_error_handlers, internal_response
from .metrics import Metrics
from .schemas import ErrorOut
from .store import Store

log = logging.getLogger("pantilt.app")

API = "/api/v1"
STATIC = Path(__file__).parent / "static"

DESCRIPTION = """Drive, calibrate and point pan-tilt camera heads.

Degrees at the edge with steps beside them: degrees come from steps through the
head's active calibration where there is one, else the unit's nominal resolution.
Moves follow ONVIF PTZ semantics: absolute, relative and continuous (velocity,
always with a dead-man timeout), all non-blocking, the newest move overriding
the last; `halt` is never queued. Errors are JSON `{"detail": reason, "error": kind}`.
Auth: `Authorization: Bearer TOKEN`; event streams, the jog socket and images, which a
browser opens without a header, take `?ticket=` from `POST /api/v1/tickets` (or `?token=`),
and every other route refuses a credential in the URL. Roles viewer < operator < admin.
"""


def create_app(config: Config, *, store_path: str | Path | None = None, unit_factory=None,
               camera_factory=None) -> FastAPI:
    """The service for ``config``; the database at ``store_path`` (default: ``config.server.database``)."""
    install_log_redaction()
    metrics = Metrics()
    store = Store(store_path if store_path is not None else config.server.database,
                  on_audit_failure=lambda e: metrics.audit_failures.inc())
    service = Service(config, store, metrics=metrics, unit_factory=unit_factory, camera_factory=camera_factory)
    control = Control(service)
    feeds = CameraFeeds(lambda head_id: service.worker(head_id).snapshot)
    if store.interrupted:
        log.warning("runs interrupted by the last shutdown: %s", ", ".join(store.interrupted))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        service.start()
        try:
            yield
        finally:
            feeds.close()
            service.stop()
            control.close()
            store.close()

    # every 422 is ours ({"detail": str, "error", "errors"}), not FastAPI's default HTTPValidationError shape;
    # Swagger UI from the installed package, not a CDN: heads live on masts and lab networks without internet
    app = FastAPIOffline(title="pantilt", version="1.0", description=DESCRIPTION, lifespan=lifespan,
                         responses={401: {"model": ErrorOut, "description": "missing or wrong token"},
                                    403: {"model": ErrorOut, "description": "the token's role may not do this"},
                                    422: {"model": ErrorOut, "description": "invalid request"}},
                         openapi_url=f"{API}/openapi.json", docs_url=f"{API}/docs", redoc_url=None,
                         static_url=f"{API}/docs-assets")
    app.state.service = service
    app.state.control = control
    app.state.feeds = feeds
    app.state.sse = SseCache()        # each event's SSE bytes, made once for every stream
    app.state.head_json = HeadJson()  # each head's state JSON, made once per change
    app.state.store = store
    app.state.metrics = metrics
    app.state.auth = Auth(config.tokens)
    app.state.config = config

    from .api.routes import (calibrations, events, heads, moves, pointing, presets, registrations, schedules, system,
                             targets, video)
    for r in (heads, video, moves, presets, pointing, targets, calibrations, registrations, schedules, events, system):
        app.include_router(r.router, prefix=API)
    video.install_access_log_filter()
    # the usual places probes and scrapers look, too
    app.add_api_route("/healthz", system.healthz, include_in_schema=False)
    app.add_api_route("/metrics", system.metrics, include_in_schema=False)

    install_error_handlers(app)
    app.add_middleware(ContainBugs)

    app.add_middleware(CountResponses, counter=metrics.http)

    if config.server.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware
        app.add_middleware(CORSMiddleware, allow_origins=config.server.cors_origins, allow_credentials=False,
                           allow_methods=["GET", "POST", "PUT", "DELETE"], allow_headers=["Authorization",
                                                                                         "Content-Type"])
    app.add_middleware(BodyLimit, max_bytes=config.server.max_body_bytes)
    if not app.state.auth.required:
        # no tokens: anyone on this machine may drive the heads, but not any web page its browser shows,
        # neither from a foreign origin nor from one whose name was rebound to 127.0.0.1
        app.add_middleware(SameOrigin, trusted=config.server.cors_origins)
        app.add_middleware(LoopbackHost, names=[config.server.host, *config.server.cors_origins])
    app.mount("/", StaticFiles(directory=STATIC, html=True, check_dir=False), name="dashboard")
    return app


# -- errors: rendered by the edge, from the one error table (pantilt_service/edge/error_table.py) ----------

_internal = internal_response


class ContainBugs:
    """A bug in a route is a 500 answer, and the client's keep-alive connection lives on.

    An exception handler for ``Exception`` runs in Starlette's ServerErrorMiddleware, which re-raises
    after answering so that the server logs it; uvicorn then closes the connection, and the client's
    next request on it is reset. Caught here, inside that middleware, it goes no further. Only a
    response already under way can't be replaced: then the connection has to go.
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def watched(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)
        try:
            await self.app(scope, receive, watched)
        except Exception:
            if started:
                raise
            log.exception("unhandled error on %s %s", scope.get("method"), scope.get("path"))
            await _internal()(scope, receive, send)


class CountResponses:
    """Count each HTTP response by method, route and status (``pantilt_http_responses``).

    Plain ASGI, not ``@app.middleware("http")``: Starlette's BaseHTTPMiddleware runs the route in a
    task of its own and passes every body chunk through a memory stream, several event-loop turns per
    chunk, which for 100 event streams at 17 events/s starved everything else on the loop, halts too.
    Counted when the response starts (a stream is counted when it opens, as before).
    """

    def __init__(self, app, counter):
        self.app, self.counter = app, counter

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def counted(message):
            if message["type"] == "http.response.start":
                route = scope.get("route")   # set by the router before the endpoint runs
                self.counter.labels(scope["method"], getattr(route, "path", "other"), str(message["status"])).inc()
            await send(message)
        await self.app(scope, receive, counted)


# -- cross-site requests ------------------------------------------------------------------------------

class SameOrigin:
    """Without tokens, refuse browser requests that change things from a foreign ``Origin`` (403).

    A page on any site can make the browser send a body-less form POST (no CORS preflight) or open
    a WebSocket (no CORS at all) to 127.0.0.1; with no token to present, only the Origin tells them
    apart. Requests without an Origin (scripts, curl) and same-origin ones (the dashboard) pass, and
    so do origins the configuration trusts (``server.cors_origins``).
    """

    SAFE = ("GET", "HEAD", "OPTIONS")

    def __init__(self, app, trusted=()):
        self.app, self.trusted = app, {o.rstrip("/").lower() for o in trusted}

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind == "websocket" or (kind == "http" and scope["method"] not in self.SAFE):
            headers = dict(scope.get("headers") or [])
            origin = headers.get(b"origin")
            if origin is not None and not self._same(origin.decode("latin-1"), headers.get(b"host", b"")):
                if kind == "websocket":
                    return await send({"type": "websocket.close", "code": 4403})   # an HTTP 403 before accept
                import json
                payload = json.dumps({"detail": "cross-origin request refused: without tokens the API only "
                                                "takes changes from its own origin (or server.cors_origins)",
                                      "error": "forbidden"}).encode()
                await send({"type": "http.response.start", "status": 403,
                            "headers": [(b"content-type", b"application/json"),
                                        (b"content-length", str(len(payload)).encode())]})
                return await send({"type": "http.response.body", "body": payload})
        return await self.app(scope, receive, send)

    def _same(self, origin: str, host: bytes) -> bool:
        from urllib.parse import urlsplit
        origin = origin.strip().rstrip("/").lower()
        if origin in self.trusted:
            return True
        try:
            netloc = urlsplit(origin).netloc
        except ValueError:
            return False
        return bool(netloc) and netloc == host.decode("latin-1").strip().lower()


# -- request size -------------------------------------------------------------------------------------

class BodyLimit:
    """Refuse request bodies over ``max_bytes`` with 413, before the app reads them."""

    def __init__(self, app, max_bytes: int = 1 << 20):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None:
            try:
                if int(declared) > self.max_bytes:
                    return await self._refuse(send)
            except ValueError:
                return await self._refuse(send, 400, "bad Content-Length")
        chunks, size, more = [], 0, True
        while more:
            msg = await receive()
            if msg["type"] != "http.request":
                return
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                return await self._refuse(send)
            chunks.append(chunk)
            more = msg.get("more_body", False)
        body = b"".join(chunks)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()
        return await self.app(scope, replay, send)

    async def _refuse(self, send, code: int = 413, detail: str | None = None):
        import json
        payload = json.dumps({"detail": detail or f"request body larger than {self.max_bytes} bytes",
                              "error": "too_large" if code == 413 else "bad_request"}).encode()
        await send({"type": "http.response.start", "status": code,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(payload)).encode())]})
        await send({"type": "http.response.body", "body": payload})
