"""FastAPI dependencies as ``Annotated`` aliases: the service, the store, a head, the caller's role.

All ``async`` (none does I/O): FastAPI runs a plain ``def`` dependency in the shared thread pool,
where a halt would wait behind whatever floods it (issue 17: camera snapshots).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..auth import URL_CREDENTIAL_PATHS, Principal, Unauthorized
from ..core.control import Control
from ..core.errors import NotFound
from ..core.service import Service
from ..core.worker import HeadWorker
from ..store import Store

# declared so the OpenAPI docs show the scheme; the credentials themselves are read by caller()
_bearer = HTTPBearer(auto_error=False, description="a token from the configuration's [[tokens]]")

# the routes a browser opens without being able to send a header (EventSource, WebSocket, <img>):
# only these take ?ticket= (or ?token=); everywhere else a credential in the URL is refused
# (auth.TICKET_KINDS: the same paths, by the kind a ticket is asked for)


async def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


async def get_control(request: Request) -> Control:
    return request.app.state.control


ControlDep = Annotated[Control, Depends(get_control)]


async def get_store(request: Request) -> Store:
    return request.app.state.service.store


StoreDep = Annotated[Store, Depends(get_store)]


def caller(request: Request) -> Principal:
    """Who makes this request, worked out once per request (a ticket is spent by its first use)."""
    known = getattr(request.state, "principal", None)
    if isinstance(known, Unauthorized):
        raise known
    if known is not None:
        return known
    url_ok = URL_CREDENTIAL_PATHS.fullmatch(request.url.path) is not None
    try:
        known = request.app.state.auth.principal(request.headers, request.query_params, url_ok=url_ok,
                                                 path=request.url.path)
    except Unauthorized as e:
        request.state.principal = e
        raise
    request.state.principal = known
    return known


async def get_head(request: Request, svc: ServiceDep,
                   head_id: Annotated[str, Path(description="a configured head's id", max_length=128)]) -> HeadWorker:
    try:
        return svc.worker(head_id)
    except NotFound:
        caller(request)   # the 404 names the configured heads: only to a caller with a valid token
        raise


HeadDep = Annotated[HeadWorker, Depends(get_head)]


def _role(role: str):
    async def dep(request: Request, _creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
                  ) -> Principal:
        return request.app.state.auth.allow(caller(request), role)
    dep.__name__ = f"require_{role}"
    return dep


ViewerDep = Annotated[Principal, Depends(_role("viewer"))]
OperatorDep = Annotated[Principal, Depends(_role("operator"))]
AdminDep = Annotated[Principal, Depends(_role("admin"))]
RoleDep = ViewerDep   # the least: anyone with a valid token (or everyone, without tokens)
