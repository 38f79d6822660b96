"""``pantilt demo``: a simulated head and camera plus the service and dashboard, no hardware or config.

The simulator (``drivers.sim.simulator.Simulator`` on the example rig, the same one tests drive)
listens on ephemeral loopback ports for the serial line (TCP, as a device
server would give) and the camera; the service is configured in memory to
reach them and keeps its SQLite file at ``--database`` (``./pantilt-demo.db``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

RIGS = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "rigs"
RIG_FOR = {"flir-ptu": "ptu-d46.toml", "pelco-d": "pelco-d.toml"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="listen address (default %(default)s; loopback only: the demo has no tokens)")
    p.add_argument("--port", type=int, default=8000, help="listen port (default %(default)s; 0 = any free port)")
    p.add_argument("--protocol", choices=sorted(RIG_FOR), default="flir-ptu",
                   help="what the simulated unit speaks (default %(default)s)")
    p.add_argument("--rig", help="a rig file instead of the example for --protocol")
    p.add_argument("--database", default="pantilt-demo.db", help="SQLite file (default ./pantilt-demo.db)")
    p.add_argument("--onvif-port", type=int, default=None,
                   help="the ONVIF device's port (default 8080, or any free port when that is taken or --port is 0; "
                        "-1 = no ONVIF device)")
    p.add_argument("--no-mqtt", action="store_true",
                   help="don't start a Mosquitto for the demo (by default it does when Mosquitto is installed)")


def demo_config(rig, serial_url: str, camera_url: str, *, host="127.0.0.1", port=8000, database="pantilt-demo.db",
                onvif_port: int | None = None):
    """The in-memory configuration of the demo's one head.

    The rig's limits are the head's: a Pelco-D unit can't report its own, and without them the
    service would take the driver's defaults and accept moves the simulated unit then refuses.
    ``onvif_port``: an ONVIF device on that port (no users: loopback clients only; no WS-Discovery,
    whose multicast a loopback-only device couldn't answer anyway).
    """
    from ..config import Config, HeadConfig, OnvifConfig, ServerConfig, SoftLimits
    h = rig.head
    head_id = "ptu1" if h.protocol == "flir-ptu" else "pelco1"
    return Config(server=ServerConfig(host=host, port=port, database=str(database)),
                  heads=[HeadConfig(id=head_id, protocol=h.protocol, port=serial_url, baudrate=h.baudrate,
                                    address=h.address, camera=camera_url, board=rig.board,
                                    limits=SoftLimits(pan_steps=tuple(h.pan_limits), tilt_steps=tuple(h.tilt_limits)),
                                    name=f"simulated {h.protocol}")],
                  source="<demo>",
                  onvif=None if onvif_port is None else OnvifConfig(port=onvif_port, discovery=False))


def _onvif_port(args) -> int | None:
    if args.onvif_port is not None:
        return None if args.onvif_port == -1 else args.onvif_port
    if args.port == 0:
        return 0
    from calibration.errors import ConfigError

    from ..edge.http import bind
    try:
        bind(args.host, 8080).close()
    except ConfigError:   # taken (another demo?): any free port, printed at start like the rest
        return 0
    return 8080


def run(args) -> int:
    from drivers.sim.rig import load_rig
    from drivers.sim.simulator import Simulator

    from .serve import serve
    rig = load_rig(args.rig or RIGS / RIG_FOR[args.protocol])
    sim = Simulator(rig)
    broker = None
    try:
        shost, sport = sim.start_tcp("127.0.0.1", 0)
        chost, cport = sim.start_camera("127.0.0.1", 0)
        print(f"pantilt demo: simulated {rig.head.protocol} on socket://{shost}:{sport}, "
              f"camera http://{chost}:{cport}/snapshot.png", flush=True)
        config = demo_config(rig, f"socket://{shost}:{sport}", f"http://{chost}:{cport}/snapshot.png",
                             host=args.host, port=args.port, database=args.database,
                             onvif_port=_onvif_port(args))
        if not getattr(args, "no_mqtt", False):
            from ..mqtt.demo import start_demo_broker
            started = start_demo_broker()
            if started is not None:
                broker, config.mqtt = started
        return serve(config, banner="pantilt demo")
    finally:
        sim.close()
        if broker is not None:
            broker.stop()
