"""A door on a thread and an event loop of its own: what every non-HTTP listener (rotctld, RTSP) runs on.

Its own loop means a stuck or flooding client of this door can't slow REST's, and a halt from REST
never waits behind it. A subclass says what to open on the loop (``open``: bind its servers; an
``OSError`` there is the door's start failure, in the subclass's words through ``cant_listen``) and
what to close on the way out (``close``); ``start`` returns once it listens or raises why not;
``stop`` is idempotent; ``running`` is what ``health()`` reports as serving.

Connections are bounded here, once for every such door: ``admitting(handle, refuse)`` wraps a
connection handler so that at most ``max_clients`` are served at once (``clients`` counts them); past
that, ``refuse(writer)`` writes the door's own refusal (RTSP's 503) and the connection closes.
"""

from __future__ import annotations

import asyncio
import threading


class LoopDoor:
    name = "door"

    def __init__(self, *, max_clients: int):
        self.max_clients = max_clients
        self.clients = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._opened = False

    # -- what a door says ---------------------------------------------------------------------
    async def open(self, loop: asyncio.AbstractEventLoop) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        """Close what ``open`` opened (after the loop stopped running forever, on the loop)."""

    def cant_listen(self, e: OSError) -> BaseException:
        return e

    def banner(self) -> str | None:
        return None

    def admitting(self, handle, refuse=None):
        """``handle(reader, writer)`` as an ``asyncio.start_server`` callback bounded by ``max_clients``."""
        async def admitted(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            if self.clients >= self.max_clients:
                if refuse is not None:
                    refuse(writer)
                writer.close()
                return
            self.clients += 1
            try:
                await handle(reader, writer)
            finally:
                self.clients -= 1
                writer.close()
        return admitted

    # -- the door protocol ----------------------------------------------------------------------
    def start(self, timeout: float = 10.0):
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"the {self.name} door did not start")
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._opened and self._loop is not None and self._loop.is_running()

    @property
    def started(self) -> bool:
        """Whether ``start`` ever ran its loop (a door stopped before that still holds what it bound)."""
        return self._loop is not None

    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self.open(loop))
        except OSError as e:
            self._error = self.cant_listen(e)
            self._ready.set()
            loop.close()
            return
        self._opened = True
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            self._opened = False
            loop.run_until_complete(self.close())
            loop.close()
