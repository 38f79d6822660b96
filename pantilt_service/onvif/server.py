"""Run the ONVIF device beside the REST service: a door of its own (``edge.http.HttpDoor``: its own
uvicorn server and event loop on a thread, with the edge's slow-client guards) and WS-Discovery, in
the same process, over the same core object.

Its own event loop means a flood of SOAP requests can't slow the REST API, and Stop's
``halt_now`` (synchronous, a few milliseconds on the serial line) holds up only this loop.
"""

from __future__ import annotations

import logging

from ..edge import http as edge
from .app import Device, create_onvif_app, is_halt
from .device import scopes
from .discovery import PORT as DISCOVERY_PORT
from .discovery import DiscoveryServer, Responder, device_uuid
from .wsse import User

log = logging.getLogger("pantilt.onvif")


class OnvifServer(edge.HttpDoor):
    """``OnvifServer(control, config, rest_port=...)``; ``start()``, ``url``, ``stop()``, ``health()``.

    ``host``/``port`` default to ``server.host`` and ``[onvif] port``; ``discovery_port`` is
    WS-Discovery's 3702 (tests give 0, any free port); ``limits``: the slow-client guards
    (``edge.http.Limits``; tests shorten them); ``counter``: where responses are counted; ``rtsp``: the
    running RTSP door (its ``port``, ``bitrate_kbps``, ``keyframe_s``), whose URIs GetStreamUri hands out.
    """

    def __init__(self, control, config, *, rest_port: int, host: str | None = None, port: int | None = None,
                 discovery_port: int = DISCOVERY_PORT, log_level: str = "warning",
                 limits: edge.Limits | None = None, counter=None, rtsp=None):
        o = config.onvif
        host = host if host is not None else config.server.host
        limits = limits or edge.Limits.from_server(config.server)
        sock = edge.bind(host, o.port if port is None else port, defer_accept_s=limits.header_timeout_s)
        try:
            port = sock.getsockname()[1]
            endpoint = device_uuid(f"{config.source}:{port}")
            self.device = Device(port=port, rest_port=rest_port, host=host, endpoint=endpoint,
                                 stream_uri=o.stream_uri, stream_encoding=o.stream_encoding, rtsp=rtsp)
            users = [User(u.username, u.password, u.role) for u in o.users]
            self.usernames = [u.username for u in users]
            app = create_onvif_app(control, self.device, users, names=[host],
                                   trusted_origins=config.server.cors_origins, counter=counter)
            super().__init__("onvif", app, sock, limits=limits, is_halt=is_halt, log_level=log_level)
        except BaseException:
            sock.close()
            raise
        self.discovery = None
        if o.discovery:
            shown = f"[{host}]" if ":" in host else host

            def xaddrs(local_ip: str) -> str:
                ip = local_ip if host in ("0.0.0.0", "", "::") else shown
                return f"http://{ip}:{self.port}/onvif/device_service"
            try:
                self.discovery = DiscoveryServer(Responder(endpoint, scopes(rtsp is not None), xaddrs), host=host,
                                                 port=discovery_port)
            except OSError as e:   # another discovery daemon holding 3702 must not stop the service
                log.warning("onvif: WS-Discovery off: can't listen on UDP %s:%s (%s)", host, discovery_port,
                            e.strerror or e)

    @property
    def url(self) -> str:
        return f"{self.device.base(None)}/onvif/device_service"

    def start(self, timeout: float = 10.0) -> "OnvifServer":
        super().start(timeout)
        if self.discovery is not None:
            self.discovery.start()
        return self

    def stop(self) -> None:
        """Stop answering (idempotent)."""
        if self.discovery is not None:
            self.discovery.stop()
            self.discovery = None
        super().stop()

    def health(self) -> dict:
        return {**super().health(), "url": self.url, "discovery": self.discovery is not None}

    def banner(self) -> str:
        who = (f"WS-UsernameToken users: {', '.join(self.usernames)}" if self.usernames
               else "no [[onvif.users]]: only clients on this machine are served")
        disc = "WS-Discovery on UDP 3702" if self.discovery is not None else "WS-Discovery off"
        return f"ONVIF device {self.url}  ({who}; {disc})"
