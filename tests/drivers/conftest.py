"""Fixtures that run the simulated head on a real TCP socket or pty for driver tests.

- ``make_rig(protocol, faults=None, **head_overrides) -> Rig``: an example rig
  (``drivers/sim/rigs``), modified and re-validated.
- ``start_sim(protocol_or_rig, transport="tcp", *, faults=None, seed=0, **head_overrides) -> SimHandle``:
  a running :class:`~drivers.sim.simulator.Simulator` with ``.url`` (``socket://127.0.0.1:PORT``,
  the pty path, or with transport "udp" ``visca-udp://127.0.0.1:PORT``, a VISCA camera's VISCA over IP),
  ``.sim`` (read the true position at ``.sim.head``), ``.rig``,
  ``.protocol`` and ``.head_config()`` (what ``drivers.registry.open_unit`` takes).
  Everything started is closed at teardown.
- ``sim_tcp`` / ``sim_pty``: ``start_sim`` for the FLIR PTU rig, for quick use.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

RIG_DIR = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "rigs"
RIG_FILES = {"flir-ptu": RIG_DIR / "ptu-d46.toml", "pelco-d": RIG_DIR / "pelco-d.toml",
             "visca": RIG_DIR / "visca.toml"}


def rig_table(protocol: str) -> dict:
    """The parsed example rig for ``protocol`` (a fresh copy)."""
    return copy.deepcopy(tomllib.loads(RIG_FILES[protocol].read_text()))


def build_rig(protocol: str, faults: dict | None = None, **head_overrides):
    """An example rig with ``[head]`` keys overridden and ``[faults]`` set, validated like a rig file
    (once per process: tests.harness.built_rig)."""
    from tests.harness import built_rig
    table = rig_table(protocol)
    table["head"].update(head_overrides)
    if faults:
        table["faults"] = dict(faults)
    rig = built_rig(table)
    rig.source = f"{RIG_FILES[protocol].name} (+{sorted(head_overrides)}, faults={faults})"
    return rig


@dataclass
class SimHandle:
    sim: object
    url: str
    transport: str
    rig: object = None
    extra: dict = field(default_factory=dict)

    @property
    def protocol(self) -> str:
        return self.rig.head.protocol

    def head_config(self, timeout: float = 0.5) -> dict:
        h = self.rig.head
        return {"protocol": h.protocol, "port": self.url, "baudrate": h.baudrate, "address": h.address,
                "timeout": timeout}


@pytest.fixture
def make_rig():
    return build_rig


@pytest.fixture
def start_sim():
    from drivers.sim.simulator import Simulator
    started: list = []

    def start(protocol_or_rig="flir-ptu", transport: str = "tcp", *, faults: dict | None = None, seed: int = 0,
              **head_overrides) -> SimHandle:
        if isinstance(protocol_or_rig, str):
            rig = build_rig(protocol_or_rig, faults, **head_overrides)
        else:
            if faults or head_overrides:
                raise TypeError("give overrides with a protocol name, not with a ready Rig")
            rig = protocol_or_rig
        sim = Simulator(rig, seed=seed)
        started.append(sim)
        if transport == "tcp":
            host, port = sim.start_tcp("127.0.0.1", 0)
            url = f"socket://{host}:{port}"
        elif transport == "pty":
            url = sim.start_pty()
        elif transport == "udp":
            host, port = sim.start_udp("127.0.0.1", 0)
            url = f"visca-udp://{host}:{port}"
        else:
            raise ValueError(f"transport must be 'tcp', 'pty' or 'udp', not {transport!r}")
        return SimHandle(sim, url, transport, rig)

    yield start
    for sim in started:
        sim.close()


@pytest.fixture
def sim_tcp(start_sim):
    return start_sim("flir-ptu", "tcp")


@pytest.fixture
def sim_pty(start_sim):
    return start_sim("flir-ptu", "pty")
