"""The event bus: state changes, moves, link up/down and run progress, to SSE clients and listeners."""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from typing import Callable

from .ports import now_iso

log = logging.getLogger("pantilt.events")


class EventBus:
    """Fan-out of event dicts from any thread to asyncio subscribers (SSE) and sync listeners.

    Every event gets an ``event_id``, increasing (a run's own ``seq`` stays its own), and the last ``keep`` are kept, so a client that
    reconnects (SSE ``Last-Event-ID``) gets what it missed. Numbers start from the boot time in
    milliseconds: a client whose last number is from before a restart is told of the gap.
    """

    def __init__(self, maxsize: int = 1000, keep: int = 1000):
        self._subs: dict[asyncio.AbstractEventLoop, set[asyncio.Queue]] = {}
        # (loop, its queues) as published to, rebuilt when a subscriber comes or goes: publishing
        # copies nothing, and each event wakes each loop once however many subscribers it has
        self._fanout: tuple[tuple[asyncio.AbstractEventLoop, tuple[asyncio.Queue, ...]], ...] = ()
        self._listeners: list[Callable[[dict], None]] = []
        self._lock = threading.Lock()
        self.maxsize = maxsize
        self._seq = int(time.time() * 1000)
        self._recent: collections.deque[dict] = collections.deque(maxlen=keep)

    def subscribe(self, after: int | None = None, last: int = 0) -> "Subscription":
        """A live subscription; its ``backlog`` holds the kept events with ``event_id`` > ``after``
        (or the ``last`` newest), taken under the same lock as publishing, so none is lost or doubled."""
        loop = asyncio.get_running_loop()
        q: asyncio.Queue = asyncio.Queue(self.maxsize)
        with self._lock:
            self._subs.setdefault(loop, set()).add(q)
            self._rebuild()
            if after is not None:
                backlog = [e for e in self._recent if e["event_id"] > after]
                oldest = self._recent[0]["event_id"] if self._recent else self._seq + 1
                if after + 1 < oldest or after > self._seq:   # fell out of the buffer, or from before a restart
                    backlog.insert(0, {"type": "gap", "after": after, "oldest": oldest, "time": now_iso(),
                                       "detail": "events were missed: re-read the state (GET /heads)"})
            else:
                # history for a log view, marked so that a client doesn't take it for the state now
                backlog = [{**e, "replayed": True} for e in list(self._recent)[-last:]] if last > 0 else []
        return Subscription(self, loop, q, backlog)

    def unsubscribe(self, loop, q) -> None:
        with self._lock:
            queues = self._subs.get(loop)
            if queues is not None:
                queues.discard(q)
                if not queues:
                    del self._subs[loop]
            self._rebuild()

    def _drop_loop(self, loop) -> None:
        with self._lock:
            self._subs.pop(loop, None)
            self._rebuild()

    def _rebuild(self) -> None:
        # under self._lock
        self._fanout = tuple((loop, tuple(qs)) for loop, qs in self._subs.items())

    @property
    def subscribers(self) -> int:
        return sum(len(qs) for _, qs in self._fanout)

    def listen(self, fn: Callable[[dict], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def publish(self, event: dict) -> None:
        event.setdefault("time", now_iso())
        with self._lock:
            self._seq += 1
            event["event_id"] = self._seq
            self._recent.append(event)
            fanout, listeners = self._fanout, list(self._listeners)
        for fn in listeners:
            try:
                fn(event)
            except Exception:   # a listener's bug must not stop the head's worker
                log.exception("event listener failed")
        for loop, queues in fanout:
            try:
                loop.call_soon_threadsafe(_offer, queues, event)
            except RuntimeError:   # the loop is closed: its subscribers are gone
                self._drop_loop(loop)


def _offer(queues: tuple[asyncio.Queue, ...], event: dict) -> None:
    for q in queues:
        try:
            q.put_nowait(event)
        except asyncio.QueueFull:   # a slow client loses events rather than stalling everyone
            pass


_RING = object()   # put in a subscription's queue when its wait has run out


class Subscription:
    def __init__(self, bus: EventBus, loop, q: asyncio.Queue, backlog: list[dict] | None = None):
        self.bus, self.loop, self.queue = bus, loop, q
        self.backlog = backlog or []
        self._due: float | None = None    # (loop time) when the current wait runs out
        self._timer: asyncio.TimerHandle | None = None

    async def get(self, timeout: float | None = None) -> dict | None:
        """The next event, or None once ``timeout`` seconds pass without one.

        One timer per subscription, moved on only when it rings before the wait is due: a stream
        that waits with a timeout for every event (a keep-alive's) would otherwise set and cancel a
        timer per event, a hundred streams 17 times a second each.
        """
        if self.queue.empty() and timeout is not None:
            self._due = self.loop.time() + timeout
            if self._timer is None or self._timer.when() > self._due:
                if self._timer is not None:
                    self._timer.cancel()
                self._timer = self.loop.call_at(self._due, self._ring)
        else:
            self._due = None
        item = await self.queue.get()
        self._due = None
        return None if item is _RING else item

    def _ring(self) -> None:
        self._timer = None
        if self._due is None:          # not waiting: nothing to end
            return
        if self.loop.time() < self._due:   # the wait was renewed since this timer was set
            self._timer = self.loop.call_at(self._due, self._ring)
            return
        self._due = None
        try:
            self.queue.put_nowait(_RING)
        except asyncio.QueueFull:      # events are waiting: the wait ends with them
            pass

    def pending(self) -> list[dict]:
        """The events already queued, taken without waiting (a stream sends them in one write)."""
        out = []
        while True:
            try:
                item = self.queue.get_nowait()
            except asyncio.QueueEmpty:
                return out
            if item is not _RING:
                out.append(item)

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.bus.unsubscribe(self.loop, self.queue)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
