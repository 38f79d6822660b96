"""Who am I, URL tickets, health, metrics, audit log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response, status

from ...edge.who import ticket_route
from ...metrics import CONTENT_TYPE
from ...schemas import AuditOut, HealthOut, WhoAmI
from ..deps import AdminDep, ControlDep, ServiceDep, ViewerDep

router = APIRouter(tags=["system"])


@router.get("/whoami", response_model=WhoAmI, summary="the caller's role and whether tokens are required")
def whoami(request: Request, who: ViewerDep):
    return {"role": who.role, "auth_required": request.app.state.auth.required, "name": who.name}


ticket_route(router, description="Sent with `Authorization: Bearer TOKEN`, and what the ticket is for: "
                                  "`{\"path\": \"/api/v1/heads/ptu1/jog\"}` (that URL only) or `{\"kind\": \"jog\"}` "
                                  "(events, jog, snapshot, stream); without a body, event streams. The ticket carries "
                                  "the token's role and opens one such URL as `?ticket=...` within `expires_in_s`; "
                                  "other URLs refuse it (and any token in the URL). URLs end up in access and proxy "
                                  "logs: a spent ticket there is worth nothing.")


@router.get("/healthz", response_model=HealthOut, responses={503: {"model": HealthOut}},
            summary="the service answers, its database takes a write and every door serves (else 503); "
                    "per-head link state, per-door health")
def healthz(request: Request, svc: ServiceDep, response: Response):
    database = svc.store.health()
    doors, problems = {}, []
    for door in getattr(request.app.state, "doors", ()):
        try:
            h = dict(door.health())
        except Exception as e:   # a door whose health can't be read is not known to serve
            h = {"door": door.name, "serving": False, "error": type(e).__name__}
        doors[door.name] = h
        if not h.get("serving", False):
            problems.append(f"the {door.name} door is not serving")
        elif h.get("degraded"):
            problems.append(f"the {door.name} door is degraded: {h['degraded']}")
    ok = database == "ok" and all(h.get("serving", False) for h in doors.values())
    if database != "ok":
        problems.insert(0, f"the database fails: {database}")
    if not ok:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return {"ok": ok, "heads": {h: w.state().connected for h, w in svc.workers.items()}, "database": database,
            "doors": doors, "problems": problems}


@router.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}},
            summary="Prometheus metrics")
def metrics(request: Request, svc: ServiceDep, _who: ViewerDep):
    m = request.app.state.metrics
    for h, w in svc.workers.items():
        m.connected.labels(h).set(1 if w.state().connected else 0)
    return Response(m.render(), media_type=CONTENT_TYPE)


@router.get("/audit", response_model=list[AuditOut], summary="who did what, newest first")
async def audit(control: ControlDep, _who: AdminDep, head: Annotated[str | None, Query(max_length=128)] = None,
                limit: Annotated[int, Query(ge=1, le=1000)] = 100):
    return await control.audit_log(head, limit)
