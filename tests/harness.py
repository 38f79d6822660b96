"""The one "simulator + service" harness every test package builds on.

Real parts only: simulators on real TCP ports (``socket://``), the real app (``create_app``) under
uvicorn on a real loopback port in a thread, a real SQLite file, and the optional doors (ONVIF's
server, the MQTT adapter) as ``pantilt serve`` composes them.

- ``Harness(tmp_dir)`` (or ``with harness(tmp_dir) as h``): owns what it starts; ``close()`` stops
  it all, newest first.
  - ``h.sim(protocol="pelco-d", camera=True, faults=None, rig=None, **head) -> Sim`` (``rig``: a rig
    file or table instead of ``protocol``'s example; ``head``: its ``[head]`` keys overridden)
  - ``h.serve(config, db=None, token=None, **create_app_kw) -> Live``
  - ``h.stack(protocols=("pelco-d",), *, camera=True, tokens=None, ids=None, onvif=None, mqtt=None,
    configure=None, token=None, db=None, **create_app_kw) -> Stack``: simulators, a config, the
    service, its doors, every head connected.
- ``make_config(sims, tokens=None, ids=None, **server) -> Config``; ``truth_result(sim, head)``.
- ``built_rig(table) -> Rig``: ``rig_from_mapping(table)`` validated once per process and table (a
  rig's validation projects the board through ~400 poses, 0.1-0.2 s; a module starts dozens).

Share a stack per module (``scope="module"``) when the module's tests leave the head as they
found it; wait on conditions (``wait_for``, ``Live.wait_connected``, ``Live.wait_idle``), never on
fixed sleeps.
"""

from __future__ import annotations

import contextlib
import copy
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import httpx

RIG_DIR = Path(__file__).resolve().parents[1] / "drivers" / "sim" / "rigs"
RIG_FILES = {"flir-ptu": RIG_DIR / "ptu-d46.toml", "pelco-d": RIG_DIR / "pelco-d.toml"}
HEAD_IDS = {"flir-ptu": "ptu1", "pelco-d": "pelco1"}


def wait_for(cond, timeout: float = 10.0, step: float = 0.02, what: str = "condition"):
    """``cond()``'s first truthy value, polled every ``step`` s; AssertionError naming ``what`` after ``timeout``."""
    end = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"{what} not met within {timeout} s")
        time.sleep(step)


@dataclass
class Sim:
    sim: object
    url: str
    camera_url: str | None
    rig: object

    @property
    def protocol(self) -> str:
        return self.rig.head.protocol

    def true_steps(self) -> tuple[float, float]:
        return self.sim.head.steps(time.monotonic())


def rig_table(protocol: str = "pelco-d", rig: str | Path | dict | None = None) -> dict:
    """A fresh copy of a rig's table (``rig``: a rig file or a parsed table; default: ``protocol``'s example)."""
    if isinstance(rig, dict):
        return copy.deepcopy(rig)
    return copy.deepcopy(tomllib.loads(Path(rig or RIG_FILES[protocol]).read_text()))


_BUILT_RIGS: dict = {}


def built_rig(table: dict):
    """``rig_from_mapping(table)``, a fresh copy each call; the table is validated (and refused) as a rig file is,
    but only the first time this process sees it: an equal table is the same rig."""
    import json

    from drivers.sim.rig import rig_from_mapping
    key = json.dumps(table, sort_keys=True, default=repr)
    if key not in _BUILT_RIGS:
        _BUILT_RIGS[key] = rig_from_mapping(table)
    return copy.deepcopy(_BUILT_RIGS[key])


class SimPool:
    """Starts simulators; ``close()`` stops them all."""

    def __init__(self):
        self.started = []

    def __call__(self, protocol: str = "pelco-d", camera: bool = True, faults: dict | None = None,
                 rig: str | Path | dict | None = None, **head) -> Sim:
        from drivers.sim.simulator import Simulator
        table = rig_table(protocol, rig)
        table["head"].update(head)
        if faults:
            table["faults"] = faults
        rig = built_rig(table)     # the rig as built: the simulator disturbs a copy of its own
        sim = Simulator(rig)
        self.started.append(sim)
        h, p = sim.start_tcp("127.0.0.1", 0)
        cam = None
        if camera:
            ch, cp = sim.start_camera("127.0.0.1", 0)
            cam = f"http://{ch}:{cp}/snapshot.png"
        return Sim(sim, f"socket://{h}:{p}", cam, rig)

    def stop(self):
        for s in self.started:
            s.close()
        self.started.clear()

    close = stop


def make_config(sims, tokens=None, ids=None, **server):
    """A Config for ``sims`` (head ids ``ptu1``/``pelco1``, ``-1``, ``-2``... after the first, or ``ids``);
    ``tokens``: {token: role}."""
    from pantilt_service.config import Config, HeadConfig, ServerConfig, TokenConfig
    heads = []
    for i, s in enumerate(sims):
        hid = (ids or [None] * len(sims))[i] or HEAD_IDS[s.protocol] + ("" if i == 0 else f"-{i}")
        heads.append(HeadConfig(id=hid, protocol=s.protocol, port=s.url, baudrate=s.rig.head.baudrate,
                                address=s.rig.head.address, camera=s.camera_url, board=s.rig.board, timeout=0.5))
    toks = [TokenConfig(role=r, token=t, name=f"{r}-test") for t, r in (tokens or {}).items()]
    return Config(server=ServerConfig(**server), heads=heads, tokens=toks)


def truth_result(sim, head: str) -> dict:
    """The simulator rig's true model as a section 4 result, JSON-clean (what a PUT /calibration takes)."""
    import json

    from calibration.result import result_from_model
    return json.loads(json.dumps(result_from_model(sim.rig.model(), head=head, rms_px=0.1, stations=20),
                                 default=lambda o: o.tolist() if hasattr(o, "tolist") else float(o)))


class Live:
    """``app`` under uvicorn on 127.0.0.1, port 0, in a thread; ``.url``, ``.port``, ``.client`` (httpx,
    base URL ``.../api/v1``), ``.service``, ``.control``, ``stop()``."""

    def __init__(self, app, token: str | None = None, log_level: str = "warning"):
        import uvicorn

        from pantilt_service.commands.serve import bind
        self.app = app
        self.sock = bind("127.0.0.1", 0)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, log_level=log_level, lifespan="on",
                                                    timeout_graceful_shutdown=1))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)
        self.thread.start()
        end = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > end or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.client = httpx.Client(base_url=self.url + "/api/v1", headers=headers, timeout=15)

    @property
    def service(self):
        return self.app.state.service

    @property
    def control(self):
        return self.app.state.control

    def wait_connected(self, head: str, timeout: float = 10.0):
        """The head's state once it is connected and its position comes from the unit."""
        w = self.service.worker(head)
        return wait_for(lambda: (lambda s: s if s.connected and s.position_source == "unit" else None)(w.state()),
                        timeout, what=f"head {head} connected ({w.state()})")

    def wait_idle(self, head: str, timeout: float = 15.0) -> None:
        """Until no move (position or continuous) is in flight or queued and the head is still."""
        w = self.service.worker(head)
        wait_for(lambda: not w.busy and not w.state().moving, timeout, what=f"head {head} idle")

    def stop(self) -> None:
        self.client.close()
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()


@dataclass
class Stack:
    """One ``pantilt serve`` in this process: its simulators, the service (``live``) and its doors."""
    sims: list[Sim]
    config: object
    live: Live
    onvif: object = None       # the OnvifServer, with ``onvif=`` given
    adapter: object = None     # the MQTT adapter, with ``mqtt=`` given
    extra: dict = field(default_factory=dict)

    @property
    def sim(self) -> Sim:
        return self.sims[0]

    @property
    def heads(self) -> list[str]:
        return [h.id for h in self.config.heads]

    @property
    def head(self) -> str:
        return self.heads[0]

    @property
    def url(self) -> str:
        return self.live.url

    @property
    def client(self) -> httpx.Client:
        return self.live.client

    @property
    def service(self):
        return self.live.service

    @property
    def control(self):
        return self.live.control

    def true_steps(self) -> tuple[float, float]:
        return self.sim.true_steps()


class Harness:
    """Starts simulators, services and stacks under ``tmp_dir``; ``close()`` stops them, newest first."""

    def __init__(self, tmp_dir: Path):
        self.tmp_dir = Path(tmp_dir)
        self.pool = SimPool()
        self._started: list = []     # things with stop(), in start order
        self._dbs = 0

    def sim(self, protocol: str = "pelco-d", camera: bool = True, faults: dict | None = None,
            rig: str | Path | dict | None = None, **head) -> Sim:
        return self.pool(protocol, camera, faults, rig, **head)

    def db_path(self, name: str = "pantilt") -> Path:
        self._dbs += 1
        return self.tmp_dir / (f"{name}.db" if self._dbs == 1 else f"{name}-{self._dbs}.db")

    def serve(self, config, db=None, token: str | None = None, log_level: str = "warning", **create_app_kw) -> Live:
        from pantilt_service.app import create_app
        live = Live(create_app(config, store_path=db or self.db_path(), **create_app_kw), token=token,
                    log_level=log_level)
        self._started.append(live)
        return live

    def stack(self, protocols=("pelco-d",), *, camera: bool = True, tokens: dict | None = None, ids=None,
              onvif: dict | None = None, mqtt=None, mqtt_client_id: str | None = None, configure=None,
              token: str | None = None,
              db=None, sims: list[Sim] | None = None, wait: bool = True, **create_app_kw) -> Stack:
        """Simulators for ``protocols`` (or the given ``sims``), their config (``configure(config)`` may
        change it), the service, ONVIF (``onvif``: OnvifConfig's keys beside ``users``: (user, password,
        role) triples) and MQTT (``mqtt``: an MqttConfig; the adapter's client id ``mqtt_client_id``), every
        head connected (and the adapter to its broker)."""
        from pantilt_service.app import create_app
        if sims is None:
            sims = [self.sim(p, camera=camera) for p in ([protocols] if isinstance(protocols, str) else protocols)]
        config = make_config(sims, tokens=tokens, ids=ids)
        adapter = None
        if onvif is not None:
            from pantilt_service.config import OnvifConfig, OnvifUserConfig
            o = dict(onvif)
            users = [OnvifUserConfig(u, p, r) for u, p, r in o.pop("users", ())]
            config.onvif = OnvifConfig(port=0, discovery=o.pop("discovery", False), users=users, **o)
        if mqtt is not None:
            config.mqtt = mqtt
        if configure is not None:
            configure(config)
        app = create_app(config, store_path=db or self.db_path(), **create_app_kw)
        if mqtt is not None:
            from pantilt_service.mqtt.adapter import attach
            adapter = attach(app, config.mqtt, **({"client_id": mqtt_client_id} if mqtt_client_id else {}))
        live = Live(app, token=token)
        self._started.append(live)
        stack = Stack(sims, config, live, adapter=adapter)
        if wait:
            for h in config.heads:
                live.wait_connected(h.id)
            if adapter is not None:
                assert adapter.link.wait_connected(10), adapter.link.last_error
        if onvif is not None:
            from pantilt_service.onvif.server import OnvifServer
            stack.onvif = OnvifServer(live.control, config, rest_port=live.port, host="127.0.0.1", port=0).start()
            self._started.append(stack.onvif)
        return stack

    def close(self) -> None:
        for s in reversed(self._started):
            s.stop()
        self._started.clear()
        self.pool.stop()


@contextlib.contextmanager
def harness(tmp_dir: Path):
    h = Harness(tmp_dir)
    try:
        yield h
    finally:
        h.close()
