"""The one HTTP edge: what every HTTP door (REST, ONVIF, the fleet front, and the doors to come) gets
by being built through it.

- :func:`install` wraps a door's ASGI app (Starlette or FastAPI) with, outermost first: the loopback
  Host and same-Origin rules when the door has no credentials configured (``hosts.py``), the request
  body limit, the door's own middlewares (``inner``: REST's CORS), response counting and bug
  containment. Refusals are rendered in the door's wire form (``refusal.Render``).
- :func:`bind` is a listening socket with deferred accept; :func:`server_config` the uvicorn
  configuration with the slow-client protocol (``connections.py``: header and body timeouts, a
  bound on idle connections), a concurrency limit and the door's halt exempt from it.
- :class:`HttpDoor` is a door (``door.py``) that serves one such app on one such socket, on a
  thread and event loop of its own.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from . import connections
from .hosts import LoopbackHost, SameOrigin
from .middleware import BodyLimit, ContainBugs, CountResponses
from .refusal import Render, json_refusal

log = logging.getLogger("pantilt.edge")


@dataclass
class EdgePolicy:
    """Who may call a door from where: ``open`` when it has no credentials configured (then only
    loopback names, ``names``, and changes only from its own origin or ``trusted_origins``)."""
    open: bool
    names: list[str] = field(default_factory=list)
    trusted_origins: list[str] = field(default_factory=list)
    max_body_bytes: int = 1 << 20


@dataclass
class Limits:
    """How slowly a client may talk and how many may wait (``connections.py``); tests shorten them."""
    header_timeout_s: float = connections.HEADER_TIMEOUT_S
    body_timeout_s: float = connections.BODY_TIMEOUT_S
    max_idle: int = connections.MAX_IDLE
    limit_concurrency: int | None = connections.LIMIT_CONCURRENCY

    @classmethod
    def from_server(cls, server) -> "Limits":
        """The configuration's ``[server]`` limits, which every HTTP door of the process listens with."""
        return cls(header_timeout_s=server.header_timeout_s, body_timeout_s=server.body_timeout_s,
                   max_idle=server.max_idle_connections, limit_concurrency=server.max_connections)


def install(app, policy: EdgePolicy, *, counter=None, render: Render = json_refusal, inner=()) -> None:
    """Wrap ``app`` (before it first serves) in the edge; ``inner``: (middleware class, kwargs) pairs
    of the door's own, run inside the host and body rules and outside counting."""
    # Starlette's add_middleware puts each one outside those added before it
    app.add_middleware(ContainBugs, render=render)
    if counter is not None:
        app.add_middleware(CountResponses, counter=counter)
    for cls, kwargs in inner:
        app.add_middleware(cls, **kwargs)
    app.add_middleware(BodyLimit, max_bytes=policy.max_body_bytes, render=render)
    if policy.open:
        app.add_middleware(SameOrigin, trusted=policy.trusted_origins, render=render)
        app.add_middleware(LoopbackHost, names=[*policy.names, *policy.trusted_origins], render=render)


def cant_listen(host: str, port: int, e: OSError, key: str):
    """The ConfigError of a listener that can't bind, naming the address, the reason and the key to change."""
    from calibration.errors import ConfigError
    return ConfigError(f"can't listen on {host}:{port}: {e.strerror or e}", key)


def bind(host: str, port: int, *, defer_accept_s: float = connections.HEADER_TIMEOUT_S) -> socket.socket:
    """A listening socket (so port 0 gives a real port we can print before uvicorn starts)."""
    from calibration.errors import ConfigError
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        # (socket.bind would raise OverflowError, which is no OSError: a traceback instead of a reason)
        raise ConfigError(f"can't listen on {host}:{port}: the port must be 0..65535", "server.port")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise cant_listen(host, port, e, "server.port") from None
    if hasattr(socket, "TCP_DEFER_ACCEPT"):
        # (Linux) a connection is handed to the service once its request arrives, not when it opens: a
        # flood of connections that never send anything then waits in the kernel, not in the accept
        # queue ahead of a halt's connection; one silent this long is handed over all the same (after
        # about 15 s), and the header timeout closes it
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_DEFER_ACCEPT, max(1, int(defer_accept_s)))
    sock.listen(1024)   # a burst of clients must not crowd out a halt's connect in a short queue
    sock.set_inheritable(True)
    return sock


def server_config(app, *, limits: Limits | None = None, is_halt: Callable[[bytes, bytes], bool] = connections.rest_halt,
                  log_level: str = "info", access_log: bool = True, lifespan: str = "auto",
                  graceful_s: float = 2):
    """The uvicorn configuration every HTTP door runs under: slow and idle clients bounded, the door's
    halt (``is_halt(method, path)``) exempt from the concurrency limit."""
    import uvicorn
    limits = limits or Limits()
    protocol = connections.guarded_protocol(header_timeout_s=limits.header_timeout_s,
                                            body_timeout_s=limits.body_timeout_s, max_idle=limits.max_idle,
                                            is_halt=is_halt)
    # ws_max_size: a jog message is a few dozen bytes; uvicorn's default would parse 16 MiB ones
    return uvicorn.Config(app, log_level=log_level, access_log=access_log, timeout_graceful_shutdown=graceful_s,
                          ws_max_size=1 << 16, http=protocol, lifespan=lifespan,
                          limit_concurrency=limits.limit_concurrency)


class HttpDoor:
    """An HTTP door: ``app`` (already built with :func:`install`) served on ``sock`` on a thread and
    event loop of its own, so a flood on one door can't slow another's loop.

    ``start()`` returns once it answers; ``stop()`` is idempotent; ``health()`` says whether it serves.
    """

    def __init__(self, name: str, app, sock: socket.socket, *, limits: Limits | None = None,
                 is_halt: Callable[[bytes, bytes], bool] = connections.rest_halt, log_level: str = "warning",
                 access_log: bool = False, lifespan: str = "off"):
        import uvicorn
        self.name, self.app, self.sock = name, app, sock
        self.host, self.port = sock.getsockname()[:2]
        self.server = uvicorn.Server(server_config(app, limits=limits, is_halt=is_halt, log_level=log_level,
                                                   access_log=access_log, lifespan=lifespan, graceful_s=1))
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        shown = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{shown}:{self.port}"

    def _serve(self) -> None:
        try:
            self.server.run(sockets=[self.sock])
        except SystemExit:   # uvicorn's way of saying its startup failed (it logged why)
            log.error("the %s door's server did not start", self.name)

    def start(self, timeout: float = 15.0) -> "HttpDoor":
        self._thread = threading.Thread(target=self._serve, name=f"{self.name}-http", daemon=True)
        self._thread.start()
        end = time.monotonic() + timeout
        while not self.server.started:
            if time.monotonic() > end or not self._thread.is_alive():
                raise RuntimeError(f"the {self.name} server did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(10)
            self._thread = None
        self.sock.close()

    def health(self) -> dict:
        return {"door": self.name, "serving": self._thread is not None and self.server.started
                and not self.server.should_exit, "url": self.url}

    def banner(self) -> str | None:
        return None
