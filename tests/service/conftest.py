"""Service test fixtures: the real simulator over TCP, the real app under uvicorn, a real SQLite file.

- ``sim_factory(protocol="pelco-d", camera=True, **head_overrides) -> Sim``: a running simulator
  (``.sim``, ``.url``, ``.camera_url``, ``.rig``, ``.true_steps()``).
- ``serve_factory(config, db_path) -> Live``: ``create_app`` under uvicorn on 127.0.0.1:0 in a thread;
  ``.url``, ``.client`` (httpx, base URL ``.../api/v1``), ``.app``, ``.stop()``.
- ``make_config(sims, tokens=None, **server) -> Config``.
- ``truth_result(sim, head) -> dict``: the rig's true model as a calibration result.
Everything started is stopped at teardown.
"""

from __future__ import annotations

import copy
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

RIG_DIR = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "rigs"
RIG_FILES = {"flir-ptu": RIG_DIR / "ptu-d46.toml", "pelco-d": RIG_DIR / "pelco-d.toml"}
HEAD_IDS = {"flir-ptu": "ptu1", "pelco-d": "pelco1"}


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


class SimPool:
    """Starts simulators; ``close()`` stops them all."""

    def __init__(self):
        self.started = []

    def __call__(self, protocol: str = "pelco-d", camera: bool = True, faults: dict | None = None, **head) -> Sim:
        from drivers.sim.rig import rig_from_mapping
        from drivers.sim.simulator import Simulator
        table = copy.deepcopy(tomllib.loads(RIG_FILES[protocol].read_text()))
        table["head"].update(head)
        if faults:
            table["faults"] = faults
        rig = rig_from_mapping(table)
        sim = Simulator(rig)
        self.started.append(sim)
        h, p = sim.start_tcp("127.0.0.1", 0)
        cam = None
        if camera:
            ch, cp = sim.start_camera("127.0.0.1", 0)
            cam = f"http://{ch}:{cp}/snapshot.png"
        return Sim(sim, f"socket://{h}:{p}", cam, rig)

    def close(self):
        for s in self.started:
            s.close()


@pytest.fixture
def sim_factory():
    pool = SimPool()
    yield pool
    pool.close()


def make_config(sims, tokens=None, ids=None, **server):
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


@pytest.fixture
def config_factory():
    return make_config


class Live:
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
            time.sleep(0.02)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.client = httpx.Client(base_url=self.url + "/api/v1", headers=headers, timeout=15)

    @property
    def service(self):
        return self.app.state.service

    def wait_connected(self, head: str, timeout: float = 10.0) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = self.service.worker(head).state()
            if s.connected and s.position_source == "unit":
                return s
            time.sleep(0.05)
        raise AssertionError(f"head {head} did not connect: {self.service.worker(head).state()}")

    def wait_idle(self, head: str, timeout: float = 15.0) -> None:
        w = self.service.worker(head)
        end = time.monotonic() + timeout
        time.sleep(0.3)
        while time.monotonic() < end:
            s = w.state()
            if not s.moving and w._move is None and w._deadline is None:
                return
            time.sleep(0.05)
        raise AssertionError(f"head {head} still moving")

    def stop(self) -> None:
        self.client.close()
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()


@pytest.fixture
def serve_factory(tmp_path):
    from pantilt_service.app import create_app
    lives = []

    def serve(config, db=None, token=None, log_level="warning", **kw) -> Live:
        live = Live(create_app(config, store_path=db or (tmp_path / "pantilt.db"), **kw), token=token,
                    log_level=log_level)
        lives.append(live)
        return live
    yield serve
    for live in lives:
        live.stop()
