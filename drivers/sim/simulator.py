"""A whole simulated head: mechanics, the unit's firmware (protocol engine), its ports and its camera.

``Simulator(rig)`` builds the :class:`~drivers.sim.motion.SimHead` and the
engine for ``rig.head.protocol`` once, so the unit's modes survive reconnects
as on real hardware. Ports: :meth:`start_tcp`, :meth:`start_pty`, and the
in-process ``sim://`` pyserial URL (:mod:`drivers.sim.protocol_sim`); the unit
has one serial port, so whichever client comes first is served and the others
wait until it leaves. :meth:`start_camera` serves snapshots of the board at
the head's true pose.

:meth:`disturb` changes the head's truth while it runs, as a knock or wear does
to a real one (a step scale off, the camera turned in its mount, steps lost on
an axis); :meth:`restore` undoes it. The camera server offers the same over
HTTP (``POST /sim/disturb``, ``POST /sim/restore``, ``GET /sim/truth``), so a
test can disturb a simulator it only reaches over the network.
"""

from __future__ import annotations

import copy
import importlib
import math
import random
import threading
import time

import numpy as np

from calibration.errors import ConfigError
from calibration.transforms import T_from_R_t, matrix_from_rotvec

from .motion import SimHead
from .rig import Rig, load_rig
from .server import PacedLink, PtyServer, TcpServer, run_engine

ENGINES = {
    "flir-ptu": "drivers.sim.flir_engine:FlirEngine",
    "pelco-d": "drivers.sim.pelco_engine:PelcoEngine",
    "visca": "drivers.sim.visca_engine:ViscaEngine",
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
        The simulator's own copy of the rig it was given: its truth, changed by :meth:`disturb`.
    head : SimHead
        The true mechanical state (tests read the true position here).
    engine
        The protocol engine (one per simulator).
    links : list[PacedLink]
        Every connection served so far, newest last (counters: bytes_in/out, dropped, corrupted).
    """

    def __init__(self, rig: Rig | str, *, seed: int = 0):
        # its own copy: disturb() changes this simulator's truth, never the caller's rig
        self.rig = load_rig(rig) if not isinstance(rig, Rig) else copy.deepcopy(rig)
        self.head = SimHead(self.rig.head)
        self.engine = engine_class(self.rig.head.protocol)(self.head, self.rig)
        self.seed = seed
        self._rng = random.Random(seed)
        self._port_lock = threading.Lock()      # the unit has one serial port
        self._closing = threading.Event()
        self._servers: list = []
        self._cameras: list = []
        self._renderer = None
        from .targets import SceneTargets
        self.targets = SceneTargets(self.rig.scene.targets, clock=self.head.clock)
        self.links: list[PacedLink] = []
        self.udp_servers: list = []             # VISCA over IP ports (counters: dropped, duplicated, replayed...)
        self.connections = 0
        h = self.rig.head
        self._original = (h.pan_scale, h.tilt_scale, self.rig.T_tilt_cam.copy())
        self.disturbances: list[dict] = []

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

    def start_udp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Serve VISCA over IP on UDP (reach it with ``visca-udp://HOST:PORT``); returns the bound (host, port).

        Only a VISCA camera has one; it runs beside the serial port (the rig's datagram faults apply)."""
        if self.rig.head.protocol != "visca":
            raise ConfigError(f"only a VISCA camera speaks VISCA over IP, not a {self.rig.head.protocol} unit",
                              "head.protocol")
        from .visca_ip import UdpServer
        server = UdpServer(self.engine, self.rig.faults, random.Random(self._rng.getrandbits(64)), host, port)
        self._servers.append(server)
        self.udp_servers.append(server)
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
        renderer = Renderer(self.rig)
        renderer.targets = self.targets
        server = serve_camera(renderer, self.head, host, port, control=self)
        self._cameras.append(server)
        return tuple(server.server_address[:2])

    @property
    def renderer(self):
        """A renderer of this head's camera for in-process use (:meth:`render`); the camera servers have their own."""
        if self._renderer is None:
            from .camera import Renderer
            self._renderer = Renderer(self.rig, seed=self.seed)
            self._renderer.targets = self.targets
        return self._renderer

    def render(self, pan_steps: float, tilt_steps: float, rng=None):
        """The settled image the camera gives with the axes counting these steps (the current truth:
        disturbances and lost steps included); uint8 (height, width)."""
        return self.renderer.render(*self.head.true_angles(pan_steps, tilt_steps), rng)

    # -- the truth, and changing it ------------------------------------------------------
    DISTURBANCES = ("pan_scale_rel", "tilt_scale_rel", "camera_rotvec_deg", "pan_lost_steps", "tilt_lost_steps",
                    "pan_backlash_steps", "tilt_backlash_steps")

    def disturb(self, *, pan_scale_rel: float = 0.0, tilt_scale_rel: float = 0.0, camera_rotvec_deg=(0.0, 0.0, 0.0),
                pan_lost_steps: float = 0.0, tilt_lost_steps: float = 0.0, pan_backlash_steps: float = 0.0,
                tilt_backlash_steps: float = 0.0) -> dict:
        """Change the head's truth now, on top of earlier disturbances; returns :meth:`truth`.

        Parameters
        ----------
        pan_scale_rel, tilt_scale_rel : the axis's true radians per step become ``(1 + rel)`` times what
            they were (so the true angle at a given count changes at once, in proportion to the count)
        camera_rotvec_deg : the camera turns in its mount by this rotation vector (degrees) about its
            own axes (x right, y down, z along the optical axis): ``T_tilt_cam @ Rot(rotvec)``
        pan_lost_steps, tilt_lost_steps : the axis stops this many steps short of what it counts (true
            position = count - lost); a reset of the unit (re-homing) finds them again
        pan_backlash_steps, tilt_backlash_steps : the axis's dead band (``head.backlash``) grows by this many
            steps, as worn gears' does (from the next reversal on)

        Raises
        ------
        ConfigError
            a value that is not a finite number (or three of them), or a scale change of -100 % or more.
        """
        values = {"pan_scale_rel": pan_scale_rel, "tilt_scale_rel": tilt_scale_rel,
                  "pan_lost_steps": pan_lost_steps, "tilt_lost_steps": tilt_lost_steps,
                  "pan_backlash_steps": pan_backlash_steps, "tilt_backlash_steps": tilt_backlash_steps}
        for key, v in values.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"disturbance {key} must be a finite number, not {v!r}", key)
        for key in ("pan_scale_rel", "tilt_scale_rel"):
            if values[key] <= -1.0:
                raise ConfigError(f"disturbance {key} must be above -1 (a scale can't reach zero), not {values[key]!r}",
                                  key)
        for key, axis in (("pan_backlash_steps", self.head.pan), ("tilt_backlash_steps", self.head.tilt)):
            if axis.backlash + values[key] < 0:
                raise ConfigError(f"disturbance {key} would make the dead band negative ({axis.backlash:g} steps now)",
                                  key)
        rv = camera_rotvec_deg
        if (not isinstance(rv, (list, tuple)) or len(rv) != 3
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in rv)):
            raise ConfigError(f"disturbance camera_rotvec_deg must be three finite numbers (degrees), not {rv!r}",
                              "camera_rotvec_deg")
        h = self.rig.head
        with self.head.lock:
            h.pan_scale *= 1.0 + float(pan_scale_rel)
            h.tilt_scale *= 1.0 + float(tilt_scale_rel)
            if any(rv):
                # a new array: models built from the rig before keep the truth they were built with
                turn = T_from_R_t(matrix_from_rotvec(np.radians(np.array(rv, float))))
                self.rig.T_tilt_cam = self.rig.T_tilt_cam @ turn
            self.head.pan.slip -= float(pan_lost_steps)
            self.head.tilt.slip -= float(tilt_lost_steps)
            self.head.pan.backlash += float(pan_backlash_steps)
            self.head.tilt.backlash += float(tilt_backlash_steps)
            self.disturbances.append({**values, "camera_rotvec_deg": [float(x) for x in rv]})
            self._refresh_renderers()
        return self.truth()

    def restore(self) -> dict:
        """Undo every disturbance (and lost step): the rig's truth as it was built; returns :meth:`truth`."""
        h = self.rig.head
        with self.head.lock:
            h.pan_scale, h.tilt_scale, T8 = self._original
            self.rig.T_tilt_cam = T8.copy()
            self.head.pan.slip = self.head.tilt.slip = 0.0
            for axis, play in zip(("pan", "tilt"), self.rig.head.backlash):   # the rig's band, in today's counts
                self.head.axis(axis).backlash = float(play) * self.head.counts[axis]
            self.disturbances.clear()
            self._refresh_renderers()
        return self.truth()

    def set_targets(self, tables: list) -> dict:
        """Replace the scene's moving targets (``[[scene.targets]]`` tables); their clock starts now.
        Returns :meth:`truth`."""
        from .targets import parse_targets
        self.targets.replace(parse_targets(tables, "targets"))
        return self.truth()

    CAMERA_TIMING = ("exposure_s", "latency_s", "stamps")

    def set_camera(self, **timing) -> None:
        """Change the camera's timing from now on: ``exposure_s``, ``latency_s`` (seconds, not negative),
        ``stamps`` (bool), as the rig's ``[camera]`` has them."""
        for key, value in timing.items():
            if key not in self.CAMERA_TIMING:
                raise ConfigError(f"unknown camera key '{key}' (known: {', '.join(self.CAMERA_TIMING)})", key)
            if key == "stamps" and not isinstance(value, bool):
                raise ConfigError(f"camera.stamps must be true or false, not {value!r}", "camera.stamps")
            if key != "stamps" and (isinstance(value, bool) or not isinstance(value, (int, float))
                                    or not math.isfinite(value) or value < 0):
                raise ConfigError(f"camera.{key} must be a number of seconds, not negative, not {value!r}",
                                  f"camera.{key}")
        with self.head.lock:
            for key, value in timing.items():
                setattr(self.rig.camera, key, value)
            for r in [self._renderer] + [getattr(c, "renderer", None) for c in self._cameras]:
                if r is not None:
                    r.exposure_s = float(self.rig.camera.exposure_s)

    def truth(self) -> dict:
        """The head's truth now: scales and offsets (radians), T_tilt_cam, steps lost per axis, disturbances so
        far, and each moving target's world position (metres), with the time it is for (``time``: Unix seconds,
        ``monotonic``: the simulator's clock, which is ``time.monotonic`` and so the service's on this host)."""
        h = self.rig.head
        now = self.head.clock()
        wall = time.time()
        with self.head.lock:
            return {"time": wall, "monotonic": now, "targets": self.targets.positions(now),"pan_scale": h.pan_scale, "tilt_scale": h.tilt_scale, "pan_offset": h.pan_offset,
                    "tilt_offset": h.tilt_offset,
                    "T_tilt_cam": [[float(v) for v in row] for row in self.rig.T_tilt_cam],
                    "pan_lost_steps": -self.head.pan.slip, "tilt_lost_steps": -self.head.tilt.slip,
                    "disturbances": [dict(d) for d in self.disturbances]}

    def place_base(self, T_base_world) -> np.ndarray:
        """Carry the head's base to ``T_base_world`` (4x4, world from base) in the world, as a person moving
        its mast would: its camera sees the world from there on; a copy of the place it left."""
        with self.head.lock:
            old = self.rig.T_base_world.copy()
            self.rig.T_base_world = np.array(T_base_world, float)
            self._refresh_renderers()
        return old

    def _refresh_renderers(self) -> None:
        model = self.rig.model()
        for r in [self._renderer] + [getattr(c, "renderer", None) for c in self._cameras]:
            if r is not None:
                r.model = model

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
