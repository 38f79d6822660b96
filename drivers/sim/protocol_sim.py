"""``sim://`` for pyserial: a simulated head in this process, through the same engine, pacing and faults.

    serial.serial_for_url("sim://?rig=drivers/sim/rigs/ptu-d46.toml")
    serial.serial_for_url("sim://?rig=RIG.toml&id=bench")     # one simulator shared by every open of id=bench
    serial.serial_for_url("sim://?id=bench")                  # a simulator registered with register("bench", sim)

Query keys: ``rig`` (rig file), ``id`` (share), ``seed`` (fault RNG, default 0).
Each open gets a socket pair whose unit end is a :class:`~drivers.sim.server.PacedLink`
served by the simulator's engine in a thread, so the bytes take the same
path as over TCP. Without ``id`` the simulator lives as long as the port.
``drivers.transport`` registers this handler on import (pyserial finds it as
``drivers.sim.protocol_sim``).
"""

from __future__ import annotations

import socket
import threading
import urllib.parse

from serial.serialutil import SerialException
from serial.urlhandler.protocol_socket import Serial as _SocketSerial

_simulators: dict = {}
_lock = threading.Lock()


def register(sim_id: str, simulator) -> None:
    """Make ``sim://?id=SIM_ID`` reach ``simulator`` (the caller keeps ownership and closes it)."""
    with _lock:
        _simulators[sim_id] = simulator


def unregister(sim_id: str) -> None:
    with _lock:
        _simulators.pop(sim_id, None)


def get_simulator(sim_id: str):
    """The shared simulator behind ``sim://?...&id=SIM_ID`` (KeyError when none)."""
    with _lock:
        return _simulators[sim_id]


def close_all() -> None:
    """Close every shared simulator this module created or was given."""
    with _lock:
        sims = list(_simulators.values())
        _simulators.clear()
    for sim in sims:
        sim.close()


def parse_sim_url(url: str) -> dict:
    """``{"rig": path|None, "id": str|None, "seed": int}`` from a ``sim://`` URL (SerialException when malformed)."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "sim":
        raise SerialException(f"expected a sim:// URL, not {url!r}")
    query = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
    unknown = sorted(set(query) - {"rig", "id", "seed"})
    if unknown:
        raise SerialException(f"unknown option {unknown[0]!r} in {url!r} (known: rig, id, seed)")
    one = {k: v[-1] for k, v in query.items()}
    rig = one.get("rig") or (parts.netloc + parts.path) or None
    try:
        seed = int(one.get("seed", "0"))
    except ValueError:
        raise SerialException(f"seed must be a whole number in {url!r}") from None
    if not rig and not one.get("id"):
        raise SerialException(f"{url!r} names no simulator: give ?rig=RIG.toml or the id of a registered one")
    return {"rig": rig, "id": one.get("id") or None, "seed": seed}


class Serial(_SocketSerial):
    """A pyserial port whose far end is an in-process simulated unit."""

    def open(self):
        self.logger = None
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        opts = parse_sim_url(self.portstr)
        self._sim, self._owns_sim = self._simulator(opts)
        client, unit_end = socket.socketpair()
        self._unit_end = unit_end
        link = self._sim.make_link(unit_end.fileno(), unit_end, name=self.portstr)
        self._serve_thread = threading.Thread(target=self._serve, args=(link, unit_end),
                                              name=f"sim-inproc-{opts['id'] or 'private'}", daemon=True)
        self._serve_thread.start()
        self._socket = client
        self._socket.setblocking(False)
        self.is_open = True
        self.reset_input_buffer()

    def _serve(self, link, unit_end) -> None:
        try:
            self._sim.serve_link(link)
        finally:
            try:
                unit_end.close()
            except OSError:
                pass

    def _simulator(self, opts):
        from calibration.errors import ConfigError
        from .simulator import Simulator
        with _lock:
            if opts["id"] and opts["id"] in _simulators:
                return _simulators[opts["id"]], False
            if not opts["rig"]:
                raise SerialException(f"no simulator registered as {opts['id']!r} and no rig given")
            try:
                sim = Simulator(opts["rig"], seed=opts["seed"])
            except ConfigError as e:
                raise SerialException(f"can't start simulator: {e}") from e
            if opts["id"]:
                _simulators[opts["id"]] = sim
                return sim, False
            return sim, True

    def close(self):
        if not self.is_open:
            return
        if self._socket:
            try:
                self._socket.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._socket.close()
            self._socket = None
        self.is_open = False
        # the unit end sees EOF and the engine returns; no 0.3 s courtesy sleep as for a remote server
        self._serve_thread.join(1.0)
        if self._owns_sim:
            self._sim.close()

    def _reconfigure_port(self):
        pass

    def from_url(self, url):
        return parse_sim_url(url)
