"""uvicorn's HTTP protocol with the limits a service on a network needs: slow and idle clients.

uvicorn times out a keep-alive connection between requests (any byte re-arms it), but nothing
bounds a connection that never sends its request line or dribbles its headers or body, so a
thousand half-open connections stay open indefinitely, each holding a file descriptor. Here each
connection must deliver its request headers within ``header_timeout_s`` of connecting (or of its
last response) and its body within ``body_timeout_s`` of the headers; at most ``max_idle``
connections may wait for a request at once (a new one closes the oldest waiting, so a flood can't
take the descriptors a halt needs). uvicorn's ``limit_concurrency`` answers 503 beyond a number of
connections and requests, except to a halt, which is never refused for load.

What a halt is, is the door's to say (``is_halt(method, path)``, from the request line: REST's
``POST .../halt``). A door whose halt can only be told by its body (ONVIF's PTZ Stop, a SOAP
operation) says "maybe" for its path, gets the request even when over the limit, and finds in
``over_limit(scope)`` that it must refuse anything that is not a halt.
"""

from __future__ import annotations

import collections
import logging
from typing import Callable

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

log = logging.getLogger("pantilt.connections")

HEADER_TIMEOUT_S = 10.0
BODY_TIMEOUT_S = 30.0
MAX_IDLE = 100
LIMIT_CONCURRENCY = 500

OVER_LIMIT = "pantilt.over_limit"   # a scope key: the request was let through the load limit as a possible halt


def rest_halt(method: bytes, path: bytes) -> bool:
    """REST's (and the fleet's) halt: ``POST /api/v1/heads/{id}/halt``."""
    return method == b"POST" and path.endswith(b"/halt")


def over_limit(scope) -> bool:
    """True when this request came in beyond the load limit, let through only because it may be a halt."""
    return bool(scope.get(OVER_LIMIT))


def guarded_protocol(*, header_timeout_s: float = HEADER_TIMEOUT_S, body_timeout_s: float = BODY_TIMEOUT_S,
                     max_idle: int = MAX_IDLE, is_halt: Callable[[bytes, bytes], bool] = rest_halt) -> type:
    """A protocol class for ``uvicorn.Config(http=...)``; each call makes one with its own idle set.

    ``is_halt(method, path)``: the door's halt, never refused for load."""
    waiting: collections.OrderedDict = collections.OrderedDict()   # protocol -> None, oldest first

    class Guarded(HttpToolsProtocol):
        _timer = None

        def _arm(self, seconds: float, what: str) -> None:
            self._disarm()
            self._timer = self.loop.call_later(seconds, self._too_slow, what, seconds)

        def _disarm(self) -> None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

        def _await_request(self) -> None:
            self._arm(header_timeout_s, "its request headers")
            waiting[self] = None
            while len(waiting) > max_idle:
                oldest, _ = waiting.popitem(last=False)
                oldest._disarm()
                log.debug("closing a connection from %s that sent no request: %d others wait",
                          oldest.client, max_idle)
                oldest.transport.close()

        def _too_slow(self, what: str, seconds: float) -> None:
            self._timer = None
            waiting.pop(self, None)
            log.info("closing the connection from %s: it did not send %s within %g s", self.client, what, seconds)
            self.transport.close()

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._await_request()

        def on_headers_complete(self) -> None:
            self._disarm()
            waiting.pop(self, None)
            upgrade = self.parser.should_upgrade() and self._should_upgrade()
            limit = self.limit_concurrency
            halt = not upgrade and is_halt(self.parser.get_method(), self.url.split(b"?")[0])
            if halt and limit is not None:
                self.scope[OVER_LIMIT] = len(self.connections) >= limit or len(self.tasks) >= limit
                self.limit_concurrency = None   # a halt is never refused for load
                try:
                    super().on_headers_complete()
                finally:
                    self.limit_concurrency = limit
            else:
                super().on_headers_complete()
            if not upgrade:
                self._arm(body_timeout_s, "its request body")

        def on_message_complete(self) -> None:
            super().on_message_complete()
            if self not in waiting:   # (when it is, an early answer already re-armed the wait for headers)
                self._disarm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and not self.pipeline and self.cycle.response_complete:
                self._await_request()   # the next request on this keep-alive connection

        def connection_lost(self, exc) -> None:
            self._disarm()
            waiting.pop(self, None)
            super().connection_lost(exc)

    return Guarded
