"""The head-control core (pantilt_service.core.control) on a simulated FLIR PTU over ``sim://``.

Deadlines and duplicates are refused before anything is queued (the unit's frame log shows no
move went out), roles are the core's, refusals carry one error kind, and a failing audit write
never turns a command that reached the head into an error.
"""

from __future__ import annotations

import asyncio
import itertools
import re
import time

import pytest

from drivers.sim import protocol_sim
from drivers.sim.simulator import Simulator
from pantilt_service.auth import Principal
from pantilt_service.config import Config, HeadConfig
from pantilt_service.core.commands import (Axis, GotoPreset, Halt, Meta, Move, SavePreset, StartRun, Velocity,
                                           required_role)
from pantilt_service.core.control import Control
from pantilt_service.core.errors import Duplicate, Expired, Forbidden, LimitError, NotFound, error_kind
from pantilt_service.core.service import Service
from pantilt_service.store import Store
from tests.conftest import RIGS

_ids = itertools.count()
OPERATOR = Principal("operator", "op-test")


@pytest.fixture
def core(tmp_path):
    sim = Simulator(RIGS / "ptu-d46.toml")
    sid = f"test-control-{next(_ids)}"
    protocol_sim.register(sid, sim)
    head = HeadConfig(id="ptu1", protocol="flir-ptu", port=f"sim://?id={sid}", baudrate=sim.rig.head.baudrate,
                      timeout=0.5)
    store = Store(tmp_path / "core.db")
    svc = Service(Config(heads=[head]), store)
    control = Control(svc)
    svc.start()
    svc.worker("ptu1").wait_ready(10)
    control.sim = sim
    yield control
    svc.stop()
    control.close()
    store.close()
    protocol_sim.unregister(sid)
    sim.close()


def moves_on_wire(control) -> list[str]:
    return [f["text"] for f in control.service.worker("ptu1").frames(200)
            if f["dir"] == "tx" and re.match(r"\s*[PT]P-?\d", f["text"])]


def run(coro):
    return asyncio.run(coro)


@pytest.mark.timeout(30)
def test_an_expired_command_never_reaches_the_wire(core):
    late = Meta(expires_at=time.time() - 0.5, origin="mqtt")
    with pytest.raises(Expired, match="expired") as e:
        run(core.execute("ptu1", Move(Axis(steps=800)), OPERATOR, late))
    assert error_kind(e.value) == "expired"
    with pytest.raises(Expired):
        run(core.execute("ptu1", Velocity(10.0), OPERATOR, late))
    time.sleep(0.3)
    assert moves_on_wire(core) == [] and not core.sim.head.moving(time.monotonic())
    assert core.sim.head.steps(time.monotonic()) == pytest.approx((0, 0))
    # one still in time goes out
    out = run(core.execute("ptu1", Move(Axis(steps=800)), OPERATOR, Meta(expires_at=time.time() + 5)))
    assert out.pan.steps == 800 and not out.superseded
    assert any("PP800" in t for t in moves_on_wire(core))


@pytest.mark.timeout(30)
def test_a_duplicated_request_id_is_done_once(core):
    meta = Meta(request_id="req-1", origin="onvif")
    run(core.execute("ptu1", Move(Axis(steps=300)), OPERATOR, meta))
    core.service.worker("ptu1").wait_idle(10)
    with pytest.raises(Duplicate, match="req-1") as e:
        run(core.execute("ptu1", Move(Axis(steps=-300)), OPERATOR, meta))
    assert error_kind(e.value) == "duplicate"
    time.sleep(0.3)
    assert [t.strip() for t in moves_on_wire(core)] == ["PP300"]
    assert core.sim.head.steps(time.monotonic())[0] == pytest.approx(300, abs=0.5)
    # ids are per head and per id: another id goes through
    run(core.execute("ptu1", Move(Axis(steps=-300)), OPERATOR, Meta(request_id="req-2")))
    audit = core.service.store.audit_log("ptu1")
    assert [a["detail"]["request_id"] for a in audit if a["action"] == "move"] == ["req-2", "req-1"]
    assert audit[-1]["detail"]["origin"] == "onvif"


@pytest.mark.timeout(30)
def test_roles_and_refusals_are_the_cores(core):
    assert required_role(Move(Axis(steps=1))) == "operator" and required_role(StartRun()) == "admin"
    with pytest.raises(Forbidden):
        run(core.execute("ptu1", Move(Axis(steps=10)), Principal("viewer", "v"), Meta()))
    with pytest.raises(Forbidden):
        run(core.execute("ptu1", StartRun(), OPERATOR, Meta()))
    with pytest.raises(NotFound, match="ptu1"):
        run(core.execute("nope", Halt(), OPERATOR, Meta()))
    with pytest.raises(LimitError):
        run(core.execute("ptu1", Move(Axis(steps=10 ** 6)), OPERATOR, Meta()))
    with pytest.raises(NotFound):
        run(core.execute("ptu1", GotoPreset("door"), OPERATOR, Meta()))
    time.sleep(0.2)
    assert moves_on_wire(core) == []


@pytest.mark.timeout(30)
def test_execute_sync_and_halt_now_from_a_plain_thread(core):
    out = core.execute_sync("ptu1", Velocity(5.0, 0.0, 2.0), OPERATOR, Meta(origin="cli"))
    assert out.accepted and out.move_seq is not None and out.pan_steps_s > 0
    deadline = time.monotonic() + 2
    while not core.sim.head.moving(time.monotonic()) and time.monotonic() < deadline:
        time.sleep(0.01)
    t0 = time.perf_counter()
    assert core.halt_now("ptu1", OPERATOR, "test").halted
    assert time.perf_counter() - t0 < 0.5
    time.sleep(0.3)
    assert not core.sim.head.moving(time.monotonic())


@pytest.mark.timeout(30)
def test_a_failing_audit_write_does_not_fail_a_command_that_reached_the_head(core):
    store = core.service.store

    def full_disk(*a, **k):
        import sqlite3
        raise sqlite3.OperationalError("database or disk is full")
    store.audit = full_disk
    out = run(core.execute("ptu1", Move(Axis(steps=500)), OPERATOR, Meta()))
    assert out.pan.steps == 500 and core.audit_failures == 1
    assert core.halt_now("ptu1", OPERATOR).halted and core.audit_failures == 2
    p = run(core.execute("ptu1", SavePreset("door", Axis(steps=100), Axis(steps=0)), OPERATOR, Meta()))
    assert p.name == "door" and p.pan.steps == 100
