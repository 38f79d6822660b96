"""``pantilt serve --config C.toml [--host H] [--port P]``: the service and dashboard under uvicorn."""

from __future__ import annotations

import argparse
import asyncio
import socket
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the service configuration (TOML, spec section 3)")
    p.add_argument("--host", help="listen address (default: the configuration's server.host)")
    p.add_argument("--port", type=int, help="listen port (default: the configuration's server.port; 0 = any)")
    p.add_argument("--database", help="SQLite file (default: the configuration's server.database)")


def run(args) -> int:
    from ..config import load_config
    config = load_config(args.config)
    if args.host:
        config.server.host = args.host
    if args.port is not None:
        config.server.port = args.port
    if args.database:
        config.server.database = args.database
    return serve(config)


def bind(host: str, port: int) -> socket.socket:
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
        raise ConfigError(f"can't listen on {host}:{port}: {e.strerror or e}", "server.port") from None
    if hasattr(socket, "TCP_DEFER_ACCEPT"):
        # (Linux) a connection is handed to the service once its request arrives, not when it opens: a
        # flood of connections that never send anything then waits in the kernel, not in the accept
        # queue ahead of a halt's connection; one silent this long is handed over all the same (after
        # about 15 s), and the header timeout closes it
        from ..api.connections import HEADER_TIMEOUT_S
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_DEFER_ACCEPT, int(HEADER_TIMEOUT_S))
    sock.listen(1024)   # a burst of clients must not crowd out a halt's connect in a short queue
    sock.set_inheritable(True)
    return sock


def uvicorn_config(app, *, log_level: str = "info", header_timeout_s: float | None = None,
                   body_timeout_s: float | None = None, max_idle: int | None = None,
                   limit_concurrency: int | None = None):
    """How ``serve`` runs ``app`` under uvicorn: slow and idle clients bounded (see ``api.connections``)."""
    import uvicorn

    from ..api import connections as c
    protocol = c.guarded_protocol(
        header_timeout_s=c.HEADER_TIMEOUT_S if header_timeout_s is None else header_timeout_s,
        body_timeout_s=c.BODY_TIMEOUT_S if body_timeout_s is None else body_timeout_s,
        max_idle=c.MAX_IDLE if max_idle is None else max_idle)
    # ws_max_size: a jog message is a few dozen bytes; uvicorn's default would parse 16 MiB ones
    return uvicorn.Config(app, log_level=log_level, access_log=True, timeout_graceful_shutdown=2,
                          ws_max_size=1 << 16, http=protocol,
                          limit_concurrency=c.LIMIT_CONCURRENCY if limit_concurrency is None else limit_concurrency)


def serve(config, *, banner: str = "pantilt", on_ready=None) -> int:
    """Run the service for ``config`` until SIGINT/SIGTERM."""
    import uvicorn

    from ..app import create_app
    config.check_exposure()
    sock = bind(config.server.host, config.server.port)
    host, port = sock.getsockname()[:2]
    app = create_app(config)
    if config.mqtt is not None:
        from ..mqtt.adapter import attach
        attach(app, config.mqtt)
    shown = f"[{host}]" if ":" in host else host
    print(f"{banner}: http://{shown}:{port}/  (API http://{shown}:{port}/api/v1/docs)", flush=True)
    print(f"{banner}: heads: {', '.join(h.id + ' ' + h.protocol + ' ' + h.port for h in config.heads) or 'none'}",
          flush=True)
    print(f"{banner}: database {config.server.database}", flush=True)
    if config.tokens:
        print(f"{banner}: bearer tokens required ({len(config.tokens)} configured)", flush=True)
    else:
        print(f"{banner}: no [[tokens]] configured: the API is open to anyone on this machine, "
              "so it listens on loopback only", flush=True)
    onvif = None
    if config.onvif is not None:
        # the ONVIF device: its own server on its own thread, over the same core (spec section 9)
        from ..onvif.server import OnvifServer
        try:
            onvif = OnvifServer(app.state.control, config, rest_port=port, log_level=config.server.log_level)
        except BaseException:
            sock.close()
            raise
        who = (f"WS-UsernameToken users: {', '.join(u.username for u in config.onvif.users)}" if config.onvif.users
               else "no [[onvif.users]]: only clients on this machine are served")
        disc = "WS-Discovery on UDP 3702" if onvif.discovery is not None else "WS-Discovery off"
        print(f"{banner}: ONVIF device {onvif.url}  ({who}; {disc})", flush=True)
    if config.mqtt is not None:
        m = config.mqtt
        print(f"{banner}: MQTT {m.url} as site {m.site!r} ({m.topic_prefix}/{m.site}/...)"
              + (f", Home Assistant discovery under {m.discovery_prefix}/" if m.discovery_prefix else ""), flush=True)
    if on_ready is not None:
        on_ready(host, port)
    class Server(uvicorn.Server):
        async def shutdown(self, sockets=None):
            # the ONVIF device first, while the core it calls is still up (uvicorn re-raises SIGTERM
            # once this returns, so nothing after server.run() would get to do it)
            if onvif is not None:
                await asyncio.to_thread(onvif.stop)
            await super().shutdown(sockets=sockets)

    server = Server(uvicorn_config(app, log_level=config.server.log_level))
    try:
        if onvif is not None:
            onvif.start()
        server.run(sockets=[sock])
    finally:
        if onvif is not None:
            onvif.stop()
        sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(run(argparse.Namespace(config=sys.argv[1], host=None, port=None, database=None)))
