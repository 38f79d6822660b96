"""The stream of all events as Server-Sent Events."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from ..deps import ServiceDep, ViewerDep

router = APIRouter(tags=["events"])


def sse_format(data: dict, event_id: int | None = None) -> str:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}data: {json.dumps(data, separators=(',', ':'))}\n\n"


@router.get("/events", response_class=StreamingResponse, responses={200: {"content": {"text/event-stream": {}}}},
            summary="state changes, moves, link up/down and calibration progress, as Server-Sent Events")
async def events(request: Request, svc: ServiceDep, _who: ViewerDep,
                 head: Annotated[str | None, Query(max_length=128, description="only this head's events")] = None):
    sub = svc.bus.subscribe()

    async def gen():
        try:
            yield ": connected\n\n"
            while True:
                ev = await sub.get(timeout=15.0)
                if ev is None:
                    yield ": keep-alive\n\n"
                    continue
                if head is not None and ev.get("head") != head:
                    continue
                yield sse_format(ev)
        finally:
            sub.close()
    return StreamingResponse(gen(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})
