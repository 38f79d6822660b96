"""A whole simulated head: mechanics, the unit's firmware (protocol engine), its ports and its camera.

``Simulator(rig)`` builds the :class:`~drivers.sim.motion.SimHead` and the
engine for ``rig.head.protocol`` once, so the unit's modes survive reconnects
as on real hardware. Ports: :meth:`start_tcp`, :meth:`start_pty`, and the
in-process ``sim://`` pyserial URL (:mod:`drivers.sim.protocol_sim`); the unit
has one serial port, so whichever client comes first is served and the others
wait until it leaves. :meth:`start_camera` serves snapshots of the board at
the head's true pose.
"""

from __future__ import annotations

import importlib
import random
import threading

from calibration.errors import ConfigError

from .motion import SimHead
from .rig import Rig, load_rig
from .server import PacedLink, PtyServer, TcpServer, run_engine

ENGINES = {
    "flir-ptu": "drivers.sim.flir_engine:FlirEngine",
    "pelco-d": "drivers.sim.pelco_engine:PelcoEngine",
}


def engine_class(protocol: str) -> type:
    """The engine class for a protocol, imported on first use."""
    if protocol not in ENGINES:
        raise ConfigError(f"no simulator engine for protocol {protocol!r}; known: {', '.join(sorted(ENGINES))}",
                          "head.protocol")
    module, _, name = ENGINES[protocol].partition(":")
    return getattr(importlib.import_module(module), name)


class Simulator:
    """A simulated head from a rig (a :class:`~drivers.sim.rig.Rig` or a rig file path).

    Attributes
    ----------
    rig : Rig
    head : SimHead
        The true mechanical state (tests read the true position here).
    engine
        The protocol engine (one per simulator).
    links : list[PacedLink]
        Every connection served so far, newest last (counters: bytes_in/out, dropped, corrupted).
    """

    def __init__(self, rig: Rig | str, *, seed: int = 0):
        self.rig = load_rig(rig) if not isinstance(rig, Rig) else rig
        self.head = SimHead(self.rig.head)
        self.engine = engine_class(self.rig.head.protocol)(self.head, self.rig)
        self.seed = seed
        self._rng = random.Random(seed)
        self._port_lock = threading.Lock()      # the unit has one serial port
        self._closing = threading.Event()
        self._servers: list = []
        self._cameras: list = []
        self.links: list[PacedLink] = []
        self.connections = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the serial port ---------------------------------------------------------------
    def make_link(self, fd: int, sock=None, initial: bytes = b"", name: str = "link") -> PacedLink:
        """A paced, fault-injecting link over ``fd`` with this rig's baud rate and faults."""
        rng = random.Random(self._rng.getrandbits(64))
        link = PacedLink(fd, baudrate=self.rig.head.baudrate, faults=self.rig.faults, rng=rng, sock=sock,
                         initial=initial, name=name)
        self.links.append(link)
        del self.links[:-20]
        return link

    def serve_link(self, link) -> None:
        """Run the engine on ``link`` until it ends, once the port is free (one client at a time)."""
        while not self._port_lock.acquire(timeout=0.05):
            if self._closing.is_set() or link.closed:
                link.close()
                return
        try:
            if self._closing.is_set():
                link.close()
                return
            self.connections += 1
            run_engine(self.engine, link, getattr(link, "name", "link"))
        finally:
            self._port_lock.release()

    def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Listen on TCP (reach it with pyserial's ``socket://HOST:PORT``); returns the bound (host, port)."""
        server = TcpServer(self.serve_link, lambda fd, sock: self.make_link(fd, sock, name=f"tcp {host}:{port}"),
                           host, port)
        self._servers.append(server)
        return server.address[0], server.address[1]

    def start_pty(self) -> str:
        """Serve on a new pseudo-terminal; returns its path (e.g. ``/dev/pts/5``)."""
        server = PtyServer(self.serve_link,
                           lambda fd, sock, initial: self.make_link(fd, sock, initial, name="pty"))
        self._servers.append(server)
        return server.path

    # -- the camera ----------------------------------------------------------------------
    def start_camera(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Serve ``GET /snapshot.png`` and ``/snapshot.jpg`` at the head's true pose; returns (host, port)."""
        from .camera import Renderer
        from .camera_server import serve_camera
        server = serve_camera(Renderer(self.rig), self.head, host, port)
        self._cameras.append(server)
        return tuple(server.server_address[:2])

    # -- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        """Stop every listener, connection and camera (within about a second); safe to call twice."""
        self._closing.set()
        for link in list(self.links):
            link.close()
        for server in self._servers:
            server.close()
        self._servers.clear()
        for cam in self._cameras:
            try:
                cam.shutdown()
            except Exception:
                pass
            close = getattr(cam, "server_close", None)
            if close:
                close()
        self._cameras.clear()
