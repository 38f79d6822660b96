"""The stream of all events as Server-Sent Events."""

from __future__ import annotations

import asyncio
import collections
import time
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse

from calibration.errors import ConfigError

from ...edge.sse import KEEPALIVE_S, sse_format
from ..deps import ServiceDep, ViewerDep

router = APIRouter(tags=["events"])


class SseCache:
    """Each bus event's SSE bytes, made once however many streams send it.

    The bus hands every subscriber the same event dict, so a hundred streams open while the head
    moves (17 state events a second) would otherwise serialise each event a hundred times on the
    event loop. Kept by ``event_id`` with the dict itself, so a replayed copy (``"replayed": true``)
    or another app's event with the same number is made on its own. Used from the app's event loop only.
    """

    def __init__(self, size: int = 2048):
        self.size = size
        self._made: collections.OrderedDict[int, tuple[dict, bytes]] = collections.OrderedDict()
        self.encoded = 0   # events serialised so far

    def __call__(self, ev: dict) -> bytes:
        eid = ev.get("event_id")
        hit = self._made.get(eid) if eid is not None else None
        if hit is not None and hit[0] is ev:
            return hit[1]
        self.encoded += 1
        data = sse_format(ev, eid).encode()
        if eid is not None:
            self._made[eid] = (ev, data)
            while len(self._made) > self.size:
                self._made.popitem(last=False)
        return data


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
    encode: SseCache = request.app.state.sse

    def wanted(ev: dict) -> bool:
        return head is None or ev.get("head") == head or ev.get("type") == "gap"

    async def gen():
        try:
            yield b": connected\n\n" + b"".join(encode(ev) for ev in sub.backlog if wanted(ev))
            quiet_since = time.monotonic()
            while True:
                ev = await sub.get(timeout=max(0.05, KEEPALIVE_S - (time.monotonic() - quiet_since)))
                if ev is not None:
                    # an event wakes every stream at once: each lets the event loop go round once before
                    # it writes, so what was woken with them (a halt's answer: a halt's own events come
                    # just before it) goes first, not after a hundred writes
                    await asyncio.sleep(0)
                    # whatever else is queued goes in the same write: one send per wake-up, not per event
                    chunk = b"".join(encode(e) for e in (ev, *sub.pending()) if wanted(e))
                    if chunk:
                        yield chunk
                        quiet_since = time.monotonic()
                        continue
                if time.monotonic() - quiet_since >= KEEPALIVE_S:
                    # also while the bus is busy with events this stream filters out (?head=)
                    yield b": keep-alive\n\n"
                    quiet_since = time.monotonic()
        finally:
            sub.close()
    return StreamingResponse(gen(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})
