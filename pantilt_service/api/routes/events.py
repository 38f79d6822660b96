"""The stream of all events as Server-Sent Events."""

from __future__ import annotations

import json
import time
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse

from calibration.errors import ConfigError

from ..deps import ServiceDep, ViewerDep

router = APIRouter(tags=["events"])

KEEPALIVE_S = 15.0   # a comment line at least this often when nothing else was sent (proxies' read timeouts)


def sse_format(data: dict, event_id: int | None = None) -> str:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}data: {json.dumps(data, separators=(',', ':'))}\n\n"


@router.get("/events", response_class=StreamingResponse, responses={200: {"content": {"text/event-stream": {}}}},
            summary="state changes, moves, link up/down and calibration progress, as Server-Sent Events",
            description="Each event carries an increasing `event_id` (also the SSE `id:`). A client that "
                        "reconnects with `Last-Event-ID` (browsers' EventSource does it itself) or `?since=N` "
                        "first gets the kept events it missed (the last 1000); when they are no longer kept, or "
                        "the service restarted since, a `{\"type\": \"gap\"}` event says to re-read the state. "
                        "`?replay=N` starts with the N newest kept events (a log view's history).")
async def events(request: Request, svc: ServiceDep, _who: ViewerDep,
                 head: Annotated[str | None, Query(max_length=128, description="only this head's events")] = None,
                 since: Annotated[int | None, Query(ge=0, description="replay the kept events after this event_id")]
                 = None,
                 replay: Annotated[int, Query(ge=0, le=1000, description="start with the N newest kept events")] = 0,
                 last_event_id: Annotated[str | None, Header(max_length=32, include_in_schema=False)] = None):
    if since is None and last_event_id is not None:
        try:
            since = max(0, int(last_event_id))
        except ValueError:
            raise ConfigError(f"Last-Event-ID must be an event_id (an integer), not {last_event_id!r}",
                              "Last-Event-ID") from None
    sub = svc.bus.subscribe(after=since, last=replay)

    def wanted(ev: dict) -> bool:
        return head is None or ev.get("head") == head or ev.get("type") == "gap"

    async def gen():
        try:
            yield ": connected\n\n"
            for ev in sub.backlog:
                if wanted(ev):
                    yield sse_format(ev, ev.get("event_id"))
            quiet_since = time.monotonic()
            while True:
                ev = await sub.get(timeout=max(0.05, KEEPALIVE_S - (time.monotonic() - quiet_since)))
                if ev is not None and wanted(ev):
                    yield sse_format(ev, ev.get("event_id"))
                    quiet_since = time.monotonic()
                elif time.monotonic() - quiet_since >= KEEPALIVE_S:
                    # also while the bus is busy with events this stream filters out (?head=)
                    yield ": keep-alive\n\n"
                    quiet_since = time.monotonic()
        finally:
            sub.close()
    return StreamingResponse(gen(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})
