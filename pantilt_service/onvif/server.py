"""Run the ONVIF device beside the REST service: its own uvicorn server (and WS-Discovery
listener) on threads of their own, in the same process, over the same core object.

Its own event loop means a flood of SOAP requests can't slow the REST API, and Stop's
``halt_now`` (synchronous, a few milliseconds on the serial line) holds up only this loop.
"""

from __future__ import annotations

import logging
import threading
import time

from .app import Device, create_onvif_app
from .device import SCOPES
from .discovery import PORT as DISCOVERY_PORT
from .discovery import DiscoveryServer, Responder, device_uuid
from .wsse import User

log = logging.getLogger("pantilt.onvif")


class OnvifServer:
    """``OnvifServer(control, config, rest_port=...)``; ``start()``, ``url``, ``stop()``.

    ``host``/``port`` default to ``server.host`` and ``[onvif] port``; ``discovery_port`` is
    WS-Discovery's 3702 (tests give 0, any free port).
    """

    def __init__(self, control, config, *, rest_port: int, host: str | None = None, port: int | None = None,
                 discovery_port: int = DISCOVERY_PORT, log_level: str = "warning"):
        import uvicorn

        from ..commands.serve import bind
        o = config.onvif
        self.host = host if host is not None else config.server.host
        self.sock = bind(self.host, o.port if port is None else port)
        self.port = self.sock.getsockname()[1]
        endpoint = device_uuid(f"{config.source}:{self.port}")
        self.device = Device(port=self.port, rest_port=rest_port, host=self.host, endpoint=endpoint,
                             stream_uri=o.stream_uri, stream_encoding=o.stream_encoding,
                             fov_deg={h.id: h.fov_deg for h in config.heads if getattr(h, "fov_deg", None)})
        users = [User(u.username, u.password, u.role) for u in o.users]
        self.app = create_onvif_app(control, self.device, users)
        self.server = uvicorn.Server(uvicorn.Config(self.app, log_level=log_level, access_log=False, lifespan="off",
                                                    timeout_graceful_shutdown=1))
        self.discovery = None
        if o.discovery:
            shown = f"[{self.host}]" if ":" in self.host else self.host

            def xaddrs(local_ip: str) -> str:
                ip = local_ip if self.host in ("0.0.0.0", "", "::") else shown
                return f"http://{ip}:{self.port}/onvif/device_service"
            try:
                self.discovery = DiscoveryServer(Responder(endpoint, SCOPES, xaddrs), host=self.host,
                                                 port=discovery_port)
            except OSError as e:   # another discovery daemon holding 3702 must not stop the service
                log.warning("onvif: WS-Discovery off: can't listen on UDP %s:%s (%s)", self.host, discovery_port,
                            e.strerror or e)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"{self.device.base(None)}/onvif/device_service"

    def start(self, timeout: float = 10.0) -> "OnvifServer":
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                        name="onvif-http", daemon=True)
        self._thread.start()
        end = time.monotonic() + timeout
        while not self.server.started:
            if time.monotonic() > end or not self._thread.is_alive():
                raise RuntimeError("the ONVIF server did not start")
            time.sleep(0.01)
        if self.discovery is not None:
            self.discovery.start()
        return self

    def stop(self) -> None:
        """Stop answering (idempotent)."""
        if self.discovery is not None:
            self.discovery.stop()
            self.discovery = None
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(10)
            self._thread = None
        self.sock.close()
