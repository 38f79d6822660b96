"""The composition root: the core built once from the configuration, and the doors composed over it.

``build_core(config)`` makes the store, the metrics, the service (one worker per head), the heads'
camera readers (``feeds``: one per head, shared by every viewer, door and tracker) and the ``Control``
every door calls; ``serve(core, doors)`` starts the core, then each door (REST, ONVIF,
MQTT, the fleet front: anything that follows ``edge.door.Door``), waits for SIGINT/SIGTERM, and
stops the doors in reverse before the core, so no door is left calling a core that is gone. The
CLI only parses its arguments, picks the doors and calls ``serve``; doors never import each other.
"""

from __future__ import annotations

import logging
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path

from .config import Config

log = logging.getLogger("pantilt.compose")


@dataclass
class Core:
    """What every door is built over; ``start()`` brings the heads up, ``stop()`` takes everything down."""
    config: Config
    store: object
    metrics: object
    service: object
    control: object
    #: the heads' camera readers (``camera_feed.CameraFeeds``): the REST images, RTSP and the trackers share them
    feeds: object
    #: the doors serving over this core, in the order they started (``serve`` keeps it; /healthz reads it)
    doors: list = field(default_factory=list)

    def start(self) -> None:
        self.service.start()

    def stop(self) -> None:
        try:
            self.control.trackers.close()    # before the frames and the heads they follow go
            self.feeds.close()
            self.service.stop()
        finally:
            self.control.close()
            self.store.close()


def fleet_store(path: str | Path = ":memory:"):
    """The fleet front's own database (a ``Store``): the request ids automations sent it, kept through restarts."""
    from .store import Store
    return Store(path)


def build_core(config: Config, *, store_path: str | Path | None = None, unit_factory=None,
               camera_factory=None, stop_found_moving: bool = True) -> Core:
    """The core for ``config``, its database at ``store_path`` (default ``config.server.database``); not started.

    ``stop_found_moving=False``: a head found moving at connect is left alone (an attended command's,
    the CLI's: a head someone else set moving is theirs)."""
    from .camera_feed import CameraFeeds
    from .core.control import Control
    from .core.service import Service
    from .metrics import Metrics
    from .store import Store
    metrics = Metrics()
    store = Store(store_path if store_path is not None else config.server.database,
                  on_audit_failure=lambda e: metrics.audit_failures.inc())
    service = Service(config, store, metrics=metrics, unit_factory=unit_factory, camera_factory=camera_factory,
                      stop_found_moving=stop_found_moving)
    if store.interrupted:
        log.warning("runs interrupted by the last shutdown: %s", ", ".join(store.interrupted))
    feeds = CameraFeeds(lambda head_id: service.worker(head_id).snapshot)
    return Core(config, store, metrics, service, Control(service, feeds=feeds), feeds)


class Signalled(BaseException):
    """Raised by :func:`serve` after a clean shutdown that a signal asked for, so that the process can
    end as that signal's (``cli.main``: SIGTERM's exit status is what supervisors expect of a clean stop)."""

    def __init__(self, signum: int):
        super().__init__(f"stopped by signal {signum}")
        self.signum = signum


def serve(core: Core | None, doors, *, stop: threading.Event | None = None) -> int:
    """Start ``core`` (None: a front without a core of its own, the fleet's) and ``doors`` in order, run
    until SIGINT/SIGTERM (then :class:`Signalled` is raised once all is down) or ``stop`` is set, and stop
    the doors in reverse and the core last. A door that stops serving is logged and reported by
    /healthz (``core.doors``); when it is the first door (REST's, where /healthz is), the process
    stops and this raises, so that it exits with a failure."""
    stop = stop or threading.Event()
    previous, caught = {}, []

    def on_signal(signum, frame):
        caught.append(signum)
        stop.set()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    started = core.doors if core is not None else []
    stopped: set[str] = set()
    failed = None
    try:
        if core is not None:
            core.start()
        for door in doors:
            door.start()
            started.append(door)
        while not stop.wait(0.5):
            for door in started:
                if door.name in stopped or door.health().get("serving", False):
                    continue
                stopped.add(door.name)
                if door is started[0]:
                    # the first door is the one /healthz answers on: with it gone nobody can see the
                    # others, so the process ends with a failure for its supervisor to restart
                    log.error("the %s door stopped serving: shutting down", door.name)
                    failed = RuntimeError(f"the {door.name} door stopped serving")
                    stop.set()
                else:
                    # the others keep serving (a halt still reaches the heads); /healthz says 503 and names it
                    log.error("the %s door stopped serving (/healthz reports it)", door.name)
    finally:
        for door in reversed(list(started)):
            try:
                door.stop()
            except Exception:
                log.exception("stopping the %s door failed", door.name)
        started.clear()
        if core is not None:
            core.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if failed is not None and not caught:
        raise failed
    if caught:
        raise Signalled(caught[0])
    return 0
