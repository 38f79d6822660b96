"""``pantilt fleet --mqtt URL [--host H --port P] [--config C.toml]``: every head on a broker, one front.

The broker account (``mqtt://USER@HOST:PORT``; the password from ``PANTILT_MQTT_PASSWORD`` or the
configuration's ``[mqtt]``) must be an operator's to send commands. ``--config`` gives the front's
own ``[server]`` and ``[[tokens]]`` (without tokens it listens on loopback only) and may give
``[mqtt]`` credentials, ``topic_prefix`` and ``ca_file``.
"""

from __future__ import annotations

import argparse
import os


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mqtt", required=True, metavar="URL", help="the broker: mqtt://[USER@]HOST[:PORT] or mqtts://...")
    p.add_argument("--host", help="listen address (default 127.0.0.1, or the configuration's server.host)")
    p.add_argument("--port", type=int, help="listen port (default 8000, or the configuration's; 0 = any)")
    p.add_argument("--config", help="tokens, server settings and [mqtt] credentials (TOML, spec section 3/7)")
    p.add_argument("--prefix", help="topic prefix (default pantilt, or the configuration's mqtt.topic_prefix)")
    p.add_argument("--database", default="pantilt-fleet.db",
                   help="the front's own SQLite file: the request ids automations sent, refused again after a "
                        "restart (default pantilt-fleet.db)")


def run(args) -> int:
    from .. import compose
    from ..config import Config, ServerConfig
    from ..config_file import load_config
    from ..edge.http import Limits, bind
    from ..fleet.app import fleet_door
    from ..fleet.directory import FleetDirectory
    from ..mqtt.client import BrokerAddress

    config = load_config(args.config) if args.config else Config(server=ServerConfig())
    if args.host:
        config.server.host = args.host
    if args.port is not None:
        config.server.port = args.port
    config.check_exposure()
    m = config.mqtt
    password = os.environ.get("PANTILT_MQTT_PASSWORD") or (m.password if m else None)
    address = BrokerAddress.parse(args.mqtt, m.username if m else None, password)
    prefix = args.prefix or (m.topic_prefix if m else "pantilt")
    directory = FleetDirectory(args.mqtt, topic_prefix=prefix, username=address.username, password=address.password,
                               ca_file=m.ca_file if m else None)
    limits = Limits.from_server(config.server)
    sock = bind(config.server.host, config.server.port, defer_accept_s=limits.header_timeout_s)
    try:
        door = fleet_door(directory, sock, tokens=config.tokens, cors_origins=config.server.cors_origins,
                          limits=limits, log_level=config.server.log_level, store_path=args.database)
    except BaseException:
        sock.close()
        raise
    print(f"pantilt fleet: {door.url}/  (API {door.url}/api/v1/docs)", flush=True)
    print(f"pantilt fleet: broker {address}, topics {prefix}/<site>/<head>/...", flush=True)
    return compose.serve(None, [door])
