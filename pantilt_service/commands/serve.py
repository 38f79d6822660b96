"""``pantilt serve --config C.toml [--host H] [--port P]``: the service and dashboard under uvicorn."""

from __future__ import annotations

import argparse
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the service configuration (TOML, spec section 3)")
    p.add_argument("--host", help="listen address (default: the configuration's server.host)")
    p.add_argument("--port", type=int, help="listen port (default: the configuration's server.port; 0 = any)")
    p.add_argument("--database", help="SQLite file (default: the configuration's server.database)")


def run(args) -> int:
    from ..config_file import load_config
    config = load_config(args.config)
    if args.host:
        config.server.host = args.host
    if args.port is not None:
        config.server.port = args.port
    if args.database:
        config.server.database = args.database
    return serve(config)


def serve(config, *, banner: str = "pantilt", on_ready=None, prepare=None) -> int:
    """Run the service for ``config`` until SIGINT/SIGTERM: the core and its doors (``compose.serve``).

    ``prepare(core)``: called once the core is built, before any door opens (the demo's calibrations)."""
    from .. import compose
    from ..app import rest_door
    from ..edge.http import bind
    config.check_exposure()
    sock = bind(config.server.host, config.server.port, defer_accept_s=config.server.header_timeout_s)
    doors = []
    try:
        core = compose.build_core(config)
        if prepare is not None:
            prepare(core)
        rest = rest_door(core, config, sock)
        doors.append(rest)
        rtsp = None
        if config.rtsp is not None:
            # H.264 for NVRs from the core's camera readers (spec section 14); before ONVIF, which hands it out
            from ..rtsp.door import RtspDoor
            rtsp = RtspDoor(core.control, core.feeds, config)
            doors.append(rtsp)
        if config.onvif is not None:
            # the ONVIF device: its own server on its own thread, over the same core (spec section 9)
            from ..onvif.server import OnvifServer
            doors.append(OnvifServer(core.control, config, rest_port=rest.port, log_level=config.server.log_level,
                                     counter=core.metrics.http, rtsp=rtsp))
        if config.mqtt is not None:
            from ..mqtt.door import MqttDoor
            doors.append(MqttDoor(core.control, config.mqtt))
        if config.rotctld is not None:
            from ..rotctld.door import RotctldDoor
            doors.append(RotctldDoor(core.control, config.rotctld))
    except BaseException:
        for d in doors:
            d.stop()
        sock.close()
        raise
    _print_banner(config, banner, rest, doors)
    if on_ready is not None:
        on_ready(rest.host, rest.port)
    return compose.serve(core, doors)


def bind(host: str, port: int):
    """``edge.http.bind`` (where the socket options are), for the scripts and tests that bind here."""
    from ..edge.http import bind as edge_bind
    return edge_bind(host, port)


def _print_banner(config, banner, rest, doors) -> None:
    host, port = rest.host, rest.port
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
    for door in doors:
        line = door.banner()
        if line:
            print(f"{banner}: {line}", flush=True)


if __name__ == "__main__":
    sys.exit(run(argparse.Namespace(config=sys.argv[1], host=None, port=None, database=None)))
