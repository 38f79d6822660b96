"""FastAPI dependencies as ``Annotated`` aliases: the service, the store, a head, the caller's role.

All ``async`` (none does I/O): FastAPI runs a plain ``def`` dependency in the shared thread pool,
where a halt would wait behind whatever floods it (issue 17: camera snapshots).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..auth import Principal, token_from
from ..core.control import Control
from ..core.service import Service
from ..core.worker import HeadWorker
from ..store import Store

# declared so the OpenAPI docs show the scheme; the token itself is read by token_from (header or ?token=)
_bearer = HTTPBearer(auto_error=False, description="a token from the configuration's [[tokens]]")


async def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


async def get_control(request: Request) -> Control:
    return request.app.state.control


ControlDep = Annotated[Control, Depends(get_control)]


async def get_store(request: Request) -> Store:
    return request.app.state.service.store


StoreDep = Annotated[Store, Depends(get_store)]


async def get_head(svc: ServiceDep, head_id: Annotated[str, Path(description="a configured head's id", max_length=128)]
             ) -> HeadWorker:
    return svc.worker(head_id)


HeadDep = Annotated[HeadWorker, Depends(get_head)]


def _role(role: str):
    async def dep(request: Request, _creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
            ) -> Principal:
        return request.app.state.auth.require(token_from(request.headers, request.query_params), role)
    dep.__name__ = f"require_{role}"
    return dep


ViewerDep = Annotated[Principal, Depends(_role("viewer"))]
OperatorDep = Annotated[Principal, Depends(_role("operator"))]
AdminDep = Annotated[Principal, Depends(_role("admin"))]
RoleDep = ViewerDep   # the least: anyone with a valid token (or everyone, without tokens)
