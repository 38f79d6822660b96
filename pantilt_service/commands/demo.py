"""``pantilt demo``: simulated heads and cameras plus the service and dashboard, no hardware or config.

Two heads look at one board in one world (``make run``): the FLIR PTU of ``ptu-d46.toml`` and the
Pelco-D dome of ``pelco-d-side.toml``, 40 degrees round it, so the hand-off, triangulation and
registration have the two heads they need. Each simulator (``drivers.sim.simulator.Simulator``, the
one the tests drive) listens on ephemeral loopback ports for its serial line (TCP, as a device server
would give) and its camera; the service is configured in memory to reach them and keeps its SQLite
file at ``--database`` (``./pantilt-demo.db``). A head without a calibration there starts with its
simulator's true model as one (source ``demo-truth``, said at start), so the world works at once;
a calibration run from the page replaces it. ``--protocol`` or ``--rig`` runs one head instead.
"""

from __future__ import annotations

import argparse
from pathlib import Path

RIGS = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "rigs"
RIG_FOR = {"flir-ptu": "ptu-d46.toml", "pelco-d": "pelco-d.toml"}
TWO_HEADS = ("ptu-d46.toml", "pelco-d-side.toml")   # one board, one world, 40 degrees apart
TRUTH_SOURCE = "demo-truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="listen address (default %(default)s; loopback only: the demo has no tokens)")
    p.add_argument("--port", type=int, default=8000, help="listen port (default %(default)s; 0 = any free port)")
    p.add_argument("--protocol", choices=sorted(RIG_FOR), default=None,
                   help="one simulated head speaking this (default: two heads, a FLIR PTU and a Pelco-D dome)")
    p.add_argument("--rig", help="one head, from this rig file")
    p.add_argument("--uncalibrated", action="store_true",
                   help="start the heads without their simulators' true model as a calibration")
    p.add_argument("--database", default="pantilt-demo.db", help="SQLite file (default ./pantilt-demo.db)")
    p.add_argument("--onvif-port", type=int, default=None,
                   help="the ONVIF device's port (default 8080, or any free port when that is taken or --port is 0; "
                        "-1 = no ONVIF device)")
    p.add_argument("--no-mqtt", action="store_true",
                   help="don't start a Mosquitto for the demo (by default it does when Mosquitto is installed)")


def demo_config(rig, serial_url: str, camera_url: str, *, host="127.0.0.1", port=8000, database="pantilt-demo.db",
                onvif_port: int | None = None, more=()):
    """The in-memory configuration of the demo's heads: ``rig`` at those URLs, then each of ``more``
    (``(rig, serial_url, camera_url)``).

    The rig's limits are the head's: a Pelco-D unit can't report its own, and without them the
    service would take the driver's defaults and accept moves the simulated unit then refuses.
    ``onvif_port``: an ONVIF device on that port (no users: loopback clients only; no WS-Discovery,
    whose multicast a loopback-only device couldn't answer anyway).
    """
    from ..config import Config, HeadConfig, OnvifConfig, ServerConfig, SoftLimits
    heads = []
    for r, serial, camera in ((rig, serial_url, camera_url), *more):
        h = r.head
        stem = "ptu" if h.protocol == "flir-ptu" else "pelco" if h.protocol == "pelco-d" else h.protocol
        n = 1 + sum(x.id.startswith(stem) for x in heads)
        heads.append(HeadConfig(id=f"{stem}{n}", protocol=h.protocol, port=serial, baudrate=h.baudrate,
                                address=h.address, camera=camera, board=r.board,
                                limits=SoftLimits(pan_steps=tuple(h.pan_limits), tilt_steps=tuple(h.tilt_limits)),
                                name=f"simulated {h.protocol}"))
    return Config(server=ServerConfig(host=host, port=port, database=str(database)), heads=heads,
                  source="<demo>",
                  onvif=None if onvif_port is None else OnvifConfig(port=onvif_port, discovery=False))


def calibrate_with_truth(core, heads_and_rigs) -> list[str]:
    """Upload each rig's true model as its head's active calibration where the head has none, through
    ``Control.upload_calibration`` like any calibration from outside (checked, audited as the demo's);
    the stored ids."""
    from calibration.result import jsonable, result_from_model

    from ..auth import Principal
    demo = Principal(role="admin", name="demo")
    done = []
    for head, rig in heads_and_rigs:
        if core.service.model(head) is not None:
            continue
        result = jsonable(result_from_model(rig.model(), head=head, rms_px=0.1, stations=25))
        done.append(core.control.upload_calibration(head, result, demo, source=TRUTH_SOURCE)["id"])
    return done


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
    if args.rig or args.protocol:
        rigs = [load_rig(args.rig or RIGS / RIG_FOR[args.protocol])]
    else:
        rigs = [load_rig(RIGS / name) for name in TWO_HEADS]
    sims = [Simulator(rig) for rig in rigs]
    broker = None
    try:
        urls = []
        for rig, sim in zip(rigs, sims):
            shost, sport = sim.start_tcp("127.0.0.1", 0)
            chost, cport = sim.start_camera("127.0.0.1", 0)
            urls.append((rig, f"socket://{shost}:{sport}", f"http://{chost}:{cport}/snapshot.png"))
            print(f"pantilt demo: simulated {rig.head.protocol} on socket://{shost}:{sport}, "
                  f"camera http://{chost}:{cport}/snapshot.png", flush=True)
        config = demo_config(*urls[0], host=args.host, port=args.port, database=args.database,
                             onvif_port=_onvif_port(args), more=urls[1:])
        def seed_truth(core):
            ids = calibrate_with_truth(core, [(h.id, r) for h, r in zip(config.heads, rigs)])
            if ids:
                print(f"pantilt demo: {', '.join(ids)}: the simulators' true models as calibrations (source "
                      f"{TRUTH_SOURCE!r}), so pointing, the hand-off and triangulation work at once; a "
                      "calibration run from the page makes a real one (--uncalibrated starts without)", flush=True)
        if not getattr(args, "no_mqtt", False):
            from ..mqtt.demo import start_demo_broker
            started = start_demo_broker()
            if started is not None:
                broker, config.mqtt = started
        return serve(config, banner="pantilt demo",
                     prepare=None if getattr(args, "uncalibrated", False) else seed_truth)
    finally:
        for sim in sims:
            sim.close()
        if broker is not None:
            broker.stop()
