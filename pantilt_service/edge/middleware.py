"""The edge's plain-ASGI middlewares every HTTP door shares: bug containment, response counting, body limit.

Plain ASGI, not ``@app.middleware("http")``: Starlette's BaseHTTPMiddleware runs the route in a task
of its own and passes every body chunk through a memory stream, several event-loop turns per chunk,
which for 100 event streams at 17 events/s starved everything else on the loop, halts too.
"""

from __future__ import annotations

import logging

from .error_table import INTERNAL_DETAIL
from .refusal import Render, json_refusal, send_refusal

log = logging.getLogger("pantilt.edge")

INTERNAL = INTERNAL_DETAIL


class ContainBugs:
    """A bug in a route is a 500 answer, and the client's keep-alive connection lives on.

    An exception handler for ``Exception`` runs in Starlette's ServerErrorMiddleware, which re-raises
    after answering so that the server logs it; uvicorn then closes the connection, and the client's
    next request on it is reset. Caught here, inside that middleware, it goes no further. Only a
    response already under way can't be replaced: then the connection has to go.
    """

    def __init__(self, app, render: Render = json_refusal):
        self.app, self.render = app, render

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
            await send_refusal(send, self.render, "internal", INTERNAL)


class CountResponses:
    """Count each HTTP response by method, route and status (``pantilt_http_responses``).

    Counted when the response starts (a stream is counted when it opens).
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


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` with 413, before the app reads them."""

    def __init__(self, app, max_bytes: int = 1 << 20, render: Render = json_refusal):
        self.app, self.max_bytes, self.render = app, max_bytes, render

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None:
            try:
                if int(declared) > self.max_bytes:
                    return await self._refuse(send)
            except ValueError:
                return await send_refusal(send, self.render, "bad_request", "bad Content-Length")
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

    async def _refuse(self, send):
        await send_refusal(send, self.render, "too_large", f"request body larger than {self.max_bytes} bytes")
