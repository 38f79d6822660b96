"""FastAPI dependencies as ``Annotated`` aliases: the service, the store, a head; the caller's role
is the edge's (``edge/who.py``, shared with the fleet front), re-exported here for the routes.

All ``async`` (none does I/O): FastAPI runs a plain ``def`` dependency in the shared thread pool,
where a halt would wait behind whatever floods it (issue 17: camera snapshots).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from ..core.control import Control
from ..core.errors import NotFound
from ..core.service import Service
from ..core.worker import HeadWorker
from ..edge.who import URL_CREDENTIAL_PATHS, AdminDep, OperatorDep, RoleDep, ViewerDep, caller
from ..store import Store

__all__ = ["AdminDep", "ControlDep", "HeadDep", "OperatorDep", "RoleDep", "ServiceDep", "StoreDep", "ViewerDep",
           "URL_CREDENTIAL_PATHS", "caller"]


async def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


async def get_control(request: Request) -> Control:
    return request.app.state.control


ControlDep = Annotated[Control, Depends(get_control)]


async def get_store(request: Request) -> Store:
    return request.app.state.service.store


StoreDep = Annotated[Store, Depends(get_store)]


async def get_head(request: Request, svc: ServiceDep,
                   head_id: Annotated[str, Path(description="a configured head's id", max_length=128)]) -> HeadWorker:
    try:
        return svc.worker(head_id)
    except NotFound:
        caller(request)   # the 404 names the configured heads: only to a caller with a valid token
        raise


HeadDep = Annotated[HeadWorker, Depends(get_head)]
