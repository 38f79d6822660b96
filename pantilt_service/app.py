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
from fastapi_offline import FastAPIOffline

from .api.routes.events import SseCache
from .api.routes.heads import HeadJson
from .auth import Auth, install_log_redaction
from .config import Config
from .compose import Core, build_core
from .dashboard import mount_dashboard
from .edge import http as edge
from .edge.http_errors import install_error_handlers
from .edge.digest import DigestAuth, accounts_from_config
from .schemas import ErrorOut

log = logging.getLogger("pantilt.app")

API = "/api/v1"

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
               camera_factory=None, core: Core | None = None) -> FastAPI:
    """The REST door (and the jog socket, the dashboard) for ``config``.

    ``core``: the composition root's (``compose.build_core``), started and stopped there; without
    one the app builds its own, with the database at ``store_path`` (default:
    ``config.server.database``), and starts and stops it with its lifespan.
    """
    install_log_redaction()
    owned = core is None
    if owned:
        core = build_core(config, store_path=store_path, unit_factory=unit_factory, camera_factory=camera_factory)
    service, control, store, metrics = core.service, core.control, core.store, core.metrics

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        if owned:
            core.start()
        try:
            yield
        finally:
            if owned:
                core.stop()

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
    app.state.feeds = core.feeds      # the core's camera readers, which RTSP and the trackers share
    app.state.sse = SseCache()        # each event's SSE bytes, made once for every stream
    app.state.head_json = HeadJson()  # each head's state JSON, made once per change
    app.state.store = store
    app.state.metrics = metrics
    app.state.auth = Auth(config.tokens)
    app.state.digest = DigestAuth(accounts_from_config(config))   # NVRs on the images ONVIF hands out
    app.state.config = config
    app.state.doors = core.doors      # every door composed over this core (compose.serve), for /healthz

    from .api.routes import (calibrations, events, heads, moves, pointing, presets, registrations, schedules, system,
                             targets, track, video)
    for r in (heads, video, moves, presets, pointing, targets, track, calibrations, registrations, schedules, events,
              system):
        app.include_router(r.router, prefix=API)
    video.install_access_log_filter()
    # the usual places probes and scrapers look, too
    app.add_api_route("/healthz", system.healthz, include_in_schema=False)
    app.add_api_route("/metrics", system.metrics, include_in_schema=False)

    install_error_handlers(app)
    inner = []
    if config.server.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware
        inner.append((CORSMiddleware, dict(allow_origins=config.server.cors_origins, allow_credentials=False,
                                           allow_methods=["GET", "POST", "PUT", "DELETE"],
                                           allow_headers=["Authorization", "Content-Type"])))
    # no tokens: anyone on this machine may drive the heads, but not any web page its browser shows,
    # neither from a foreign origin nor from one whose name was rebound to 127.0.0.1
    edge.install(app, edge.EdgePolicy(open=not app.state.auth.required, names=[config.server.host],
                                      trusted_origins=config.server.cors_origins,
                                      max_body_bytes=config.server.max_body_bytes),
                 counter=metrics.http, inner=inner)
    mount_dashboard(app)
    return app


def rest_door(core: Core, config: Config, sock, *, limits: edge.Limits | None = None) -> edge.HttpDoor:
    """The REST door over ``core`` on ``sock`` (``edge.http.bind``): the app, the slow-client guards,
    and REST's halt (``POST .../halt``) exempt from the load limit."""
    app = create_app(config, core=core)
    return edge.HttpDoor("rest", app, sock, limits=limits or edge.Limits.from_server(config.server),
                         log_level=config.server.log_level, access_log=True, lifespan="on")
