"""``pantilt fleet``'s web front: the REST API's head routes and the dashboard for every head on a broker.

The same paths and bodies as a host's own API (``/api/v1/heads/{id}/move`` ...), ids
``<site>:<head>``; bodies are checked here with the same models first (a typo is a 422 without a
round trip), then forwarded over MQTT, and the host's reply is the answer: its status, its body.
Camera images, calibrations and diagnostics stay on the hosts (404 saying so); a registration run is
started from here on heads of any hosts (``POST /registrations``, :mod:`.registrations`).
"""

from __future__ import annotations

import asyncio
import contextlib
import pathlib
import time
from typing import Annotated

from fastapi import APIRouter, FastAPI, Header, Path, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from fastapi_offline import FastAPIOffline

from ..auth import Auth, install_log_redaction
from ..core.errors import ConfigError, NotFound
from ..dashboard import mount_dashboard
from ..edge import http as edge
from ..edge.http_errors import install_error_handlers
from ..edge.sse import KEEPALIVE_S, sse_format
from ..edge.who import OperatorDep, ViewerDep, ticket_route
from ..metrics import CONTENT_TYPE, Metrics
from ..schemas import CenterIn, ErrorOut, HeadOut, MoveIn, PointIn, PresetIn, VelocityIn
from .automations import TargetsDoor
from .directory import FleetDirectory
from .registrations import registrations_router
from .targets import targets_router
from .together import FleetTogether
from .world import FleetWorld

API = "/api/v1"
FleetId = Annotated[str, Path(description="<site>:<head>", max_length=200)]
PresetName = Annotated[str, Path(min_length=1, max_length=64)]


class FleetHeadOut(HeadOut):
    site: str
    head: str
    available: bool
    availability: str
    world: str | None = None


def create_fleet_app(directory: FleetDirectory, *, tokens=(), cors_origins=(), max_body_bytes=1 << 16,
                     host: str = "127.0.0.1", store_path: str | pathlib.Path = ":memory:") -> FastAPI:
    """The fleet front over ``directory``; ``host``: its listen address (a Host name it answers to
    without tokens, beside the loopback ones and ``cors_origins``); ``store_path``: its own database
    (the request ids automations sent, kept through restarts; ``:memory:`` keeps them while it runs)."""
    from ..compose import fleet_store
    install_log_redaction()

    store = fleet_store(store_path)
    world = FleetWorld(directory)
    together = FleetTogether(world)
    door = TargetsDoor(world, store, together)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        door.start(asyncio.get_running_loop())
        together.start_loop(asyncio.get_running_loop())
        directory.start()
        try:
            yield
        finally:
            directory.stop()
            store.close()

    app = FastAPIOffline(title="pantilt fleet", version="1.0", lifespan=lifespan,
                         description="Every head on an MQTT broker, ids <site>:<head>; commands forwarded over MQTT.",
                         openapi_url=f"{API}/openapi.json", docs_url=f"{API}/docs", redoc_url=None,
                         static_url=f"{API}/docs-assets")
    app.state.fleet = directory
    app.state.auth = Auth(list(tokens))
    app.state.metrics = Metrics()
    app.include_router(_router(directory), prefix=API)
    app.include_router(targets_router(world, together), prefix=API)
    app.include_router(registrations_router(directory), prefix=API)
    install_error_handlers(app)
    # the host's edge: without tokens every head of every site answers only to loopback names and
    # changes come only from the front's own origin (DNS rebinding, cross-site form posts)
    edge.install(app, edge.EdgePolicy(open=not app.state.auth.required, names=[host],
                                      trusted_origins=list(cors_origins), max_body_bytes=max_body_bytes),
                 counter=app.state.metrics.http)
    mount_dashboard(app)
    return app


def fleet_door(directory: FleetDirectory, sock, *, tokens=(), cors_origins=(), limits: edge.Limits | None = None,
               log_level: str = "info", store_path: str | pathlib.Path = ":memory:") -> edge.HttpDoor:
    """The fleet front as a door on ``sock`` (``edge.http.bind``): the slow-client guards, and a halt
    (``POST .../halt``) exempt from the load limit, as on a host."""
    host = sock.getsockname()[0]
    app = create_fleet_app(directory, tokens=tokens, cors_origins=cors_origins, host=host, store_path=store_path)
    return edge.HttpDoor("fleet", app, sock, limits=limits, log_level=log_level, lifespan="on")


def _answer(status: int, body) -> JSONResponse:
    if not isinstance(body, (dict, list)) and body is not None:
        body = {"detail": str(body), "error": "protocol"}
    return JSONResponse(body, status_code=status)


def _router(fleet: FleetDirectory) -> APIRouter:
    r = APIRouter(tags=["fleet"])

    async def forward(fid, verb, body, who):
        status, reply = await fleet.command(fid, verb, body, who=who.name)
        return _answer(status, reply)

    @r.get("/whoami", summary="the caller's role; fleet: true")
    def whoami(request: Request, who: ViewerDep):
        return {"role": who.role, "auth_required": request.app.state.auth.required, "name": who.name,
                "fleet": True}

    ticket_route(r, description="As on a host: sent with `Authorization: Bearer TOKEN`, the ticket carries the "
                                "token's role and opens the event stream once as `?ticket=...` within `expires_in_s`.")

    @r.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}},
           summary="Prometheus metrics of the front (its HTTP responses)")
    def metrics(request: Request, _who: ViewerDep):
        return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE)

    @r.get("/healthz")
    def healthz():
        return {"ok": True, "broker": fleet.link.connected, "sites": fleet.sites(), "heads": len(fleet.ids())}

    @r.get("/sites", summary="every site seen on the broker and its availability (online / offline)")
    def sites(_who: ViewerDep):
        return [{"site": s, "availability": a, "heads": [i for i in fleet.ids() if i.split(":", 1)[0] == s]}
                for s, a in sorted(fleet.sites().items())]

    # the hosts' own JSON as they sent it (a host of another version may have more fields, or fewer):
    # the models document the shape, they don't filter it
    @r.get("/heads", response_model=None, responses={200: {"model": list[FleetHeadOut]}},
           summary="every head on the broker, from its retained state")
    def heads(_who: ViewerDep):
        return JSONResponse(fleet.views())

    @r.get("/heads/{head_id}", response_model=None, responses={200: {"model": FleetHeadOut}, 404: {"model": ErrorOut}})
    def head(head_id: FleetId, _who: ViewerDep):
        return JSONResponse(fleet.view(head_id))

    @r.post("/heads/{head_id}/move", status_code=202, summary="forwarded to cmd/move")
    async def move(head_id: FleetId, body: MoveIn, who: OperatorDep):
        return await forward(head_id, "move", body.model_dump(exclude_none=True), who)

    @r.post("/heads/{head_id}/velocity", status_code=202, summary="forwarded to cmd/velocity")
    async def velocity(head_id: FleetId, body: VelocityIn, who: OperatorDep):
        return await forward(head_id, "velocity", body.model_dump(), who)

    @r.post("/heads/{head_id}/halt", summary="forwarded to cmd/halt")
    async def halt(head_id: FleetId, who: OperatorDep):
        return await forward(head_id, "halt", {}, who)

    @r.post("/heads/{head_id}/home", status_code=202, summary="forwarded to cmd/home")
    async def home(head_id: FleetId, who: OperatorDep):
        return await forward(head_id, "home", {}, who)

    @r.post("/heads/{head_id}/point", status_code=202, summary="forwarded to cmd/point")
    async def point(head_id: FleetId, body: PointIn, who: OperatorDep):
        return await forward(head_id, "point", body.model_dump(exclude_none=True), who)

    @r.post("/heads/{head_id}/center", status_code=202, summary="forwarded to cmd/center")
    async def center(head_id: FleetId, body: CenterIn, who: OperatorDep):
        return await forward(head_id, "center", body.model_dump(exclude_none=True), who)

    @r.get("/heads/{head_id}/presets", summary="the head's presets, from its retained presets topic")
    def presets(head_id: FleetId, _who: ViewerDep):
        return fleet.presets(head_id)

    @r.post("/heads/{head_id}/presets", status_code=201, summary="forwarded to cmd/preset (action save)")
    async def save_preset(head_id: FleetId, body: PresetIn, who: OperatorDep):
        return await forward(head_id, "preset", {"action": "save", **body.model_dump(exclude_none=True)}, who)

    @r.post("/heads/{head_id}/presets/{name}/goto", status_code=202, summary="forwarded to cmd/preset")
    async def goto_preset(head_id: FleetId, name: PresetName, who: OperatorDep):
        return await forward(head_id, "preset", {"name": name}, who)

    @r.delete("/heads/{head_id}/presets/{name}", summary="forwarded to cmd/preset (action delete)")
    async def delete_preset(head_id: FleetId, name: PresetName, who: OperatorDep):
        status, reply = await fleet.command(head_id, "preset", {"action": "delete", "name": name}, who=who.name)
        return Response(status_code=204) if status < 300 else _answer(status, reply)

    @r.get("/heads/{head_id}/{rest:path}", include_in_schema=False)
    def host_only(head_id: FleetId, rest: str, _who: ViewerDep):
        fleet.split(head_id)
        raise NotFound(f"/{rest} of {head_id} is not carried over MQTT: open its host's own dashboard "
                       "(camera images, calibrations and diagnostics stay there)")

    @r.get("/events", summary="every head's events and state changes, as Server-Sent Events")
    async def events(request: Request, _who: ViewerDep,
                     since: Annotated[int | None, Query(ge=0)] = None,
                     replay: Annotated[int, Query(ge=0, le=1000)] = 0,
                     last_event_id: Annotated[str | None, Header(max_length=32, include_in_schema=False)] = None):
        if since is None and last_event_id is not None:
            try:
                since = max(0, int(last_event_id))
            except ValueError:
                raise ConfigError(f"Last-Event-ID must be an integer, not {last_event_id!r}", "Last-Event-ID") \
                    from None
        sub = fleet.bus.subscribe(after=since, last=replay)

        async def gen():
            try:
                yield ": connected\n\n"
                for ev in sub.backlog:
                    yield sse_format(ev, ev.get("event_id"))
                quiet = time.monotonic()
                while True:
                    ev = await sub.get(timeout=max(0.05, KEEPALIVE_S - (time.monotonic() - quiet)))
                    if ev is not None:
                        yield sse_format(ev, ev.get("event_id"))
                        quiet = time.monotonic()
                    elif time.monotonic() - quiet >= KEEPALIVE_S:
                        yield ": keep-alive\n\n"
                        quiet = time.monotonic()
            finally:
                sub.close()
        return StreamingResponse(gen(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})

    return r
