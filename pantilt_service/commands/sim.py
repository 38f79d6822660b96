"""``pantilt sim``: a simulated head and camera from a rig file (spec section 2).

    pantilt sim --rig RIG.toml [--serial tcp://127.0.0.1:4001] [--camera 127.0.0.1:8081] [--pty] [--seed N]

A VISCA camera's rig may take ``--serial udp://HOST:PORT`` instead: VISCA over IP
(the driver's ``visca-udp://HOST:PORT``; Sony's port is 52381).
Prints one line per listener once it is ready (``serial tcp://H:P`` or ``serial udp://H:P``,
``pty /dev/pts/N``, ``camera http://H:P/snapshot.png``), then runs until
SIGINT or SIGTERM. Port 0 picks a free port (the printed line says which).
``--serial none`` / ``--camera none`` leave that listener out.
"""

from __future__ import annotations

import signal
import sys
import threading
import urllib.parse

from calibration.errors import ConfigError


def add_arguments(parser) -> None:
    parser.add_argument("--rig", required=True, help="rig file (TOML, spec section 1)")
    parser.add_argument("--serial", default="tcp://127.0.0.1:4001",
                        help="TCP listener for the unit's serial port, tcp://HOST:PORT (default %(default)s; "
                             "'none' for no TCP port); the driver reaches it as socket://HOST:PORT. A VISCA "
                             "camera also takes udp://HOST:PORT: VISCA over IP, reached as visca-udp://HOST:PORT")
    parser.add_argument("--camera", default="127.0.0.1:8081",
                        help="HOST:PORT for the HTTP snapshot camera (default %(default)s; 'none' for no camera)")
    parser.add_argument("--pty", action="store_true", help="also serve the unit on a pseudo-terminal")
    parser.add_argument("--seed", type=int, default=0, help="seed for the fault injection (dropped and corrupted bytes)")


def _host_port(text: str, what: str, scheme: str | None = None) -> tuple[str, int]:
    raw = text
    if scheme:
        if "://" not in text:
            text = f"{scheme}://{text}"
        parts = urllib.parse.urlsplit(text)
        if parts.scheme != scheme:
            raise ConfigError(f"--{what} must be {scheme}://HOST:PORT, not {raw!r}", what)
    else:
        parts = urllib.parse.urlsplit(f"//{text}")
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ConfigError(f"--{what} must be {scheme + '://' if scheme else ''}HOST:PORT, not {raw!r}", what)
    return parts.hostname, port


def run(args) -> int:
    from drivers.sim.rig import load_rig
    from drivers.sim.simulator import Simulator

    rig = load_rig(args.rig)
    udp = args.serial.lower().startswith("udp://")
    if udp and rig.head.protocol != "visca":
        raise ConfigError(f"--serial udp:// is VISCA over IP; a {rig.head.protocol} unit has a serial port "
                          f"(tcp://HOST:PORT)", "serial")
    serial_addr = None if args.serial.lower() == "none" else _host_port(args.serial, "serial", "udp" if udp else "tcp")
    camera_addr = None if args.camera.lower() == "none" else _host_port(args.camera, "camera")
    if serial_addr is None and not args.pty:
        raise ConfigError("no serial port to serve: give --serial tcp://HOST:PORT or --pty", "serial")

    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    sim = Simulator(rig, seed=args.seed)
    try:
        if serial_addr is not None and udp:
            host, port = sim.start_udp(*serial_addr)
            print(f"serial udp://{host}:{port}", flush=True)
        elif serial_addr is not None:
            host, port = sim.start_tcp(*serial_addr)
            print(f"serial tcp://{host}:{port}", flush=True)
        if args.pty:
            print(f"pty {sim.start_pty()}", flush=True)
        if camera_addr is not None:
            host, port = sim.start_camera(*camera_addr)
            print(f"camera http://{host}:{port}/snapshot.png", flush=True)
        sys.stdout.flush()
        while not stop.wait(0.5):
            pass
    finally:
        sim.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0
