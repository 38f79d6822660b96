"""The head-control core (pantilt_service.core.control) on a simulated FLIR PTU over ``sim://``.

Deadlines and duplicates are refused before anything is queued (the unit's frame log shows no
move went out), roles are the core's, refusals carry one error kind, and a failing audit write
never turns a command that reached the head into an error. A move's speed is set on the unit
before the move (a speed the unit refuses moves nothing); an uncalibrated FOV move turns through
the nominal lens, the right way by the rig's truth.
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
from pantilt_service.core.commands import (Axis, Center, CenterFov, GotoPreset, Halt, Meta, Move, SavePreset, SetSpeed,
                                           StartRun, Velocity, required_role)
from pantilt_service.core.control import Control
from pantilt_service.core.errors import (Duplicate, Expired, Forbidden, LimitError, NoCalibration, NotFound, Superseded,
                                         error_kind)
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


@pytest.mark.timeout(30)
def test_a_halt_while_a_point_is_being_solved_cancels_its_move(core, monkeypatch):
    """The target is worked out before the move is queued: a halt in between still wins."""
    import threading

    import calibration.reposition as reposition
    from pantilt_service.core.commands import Point
    from tests.harness import truth_result
    truth = truth_result(core.sim, "ptu1")
    core.service.store_calibration("ptu1", truth, source="test", activate=True)
    solving, real = threading.Event(), reposition.solve

    def slow_solve(*args, **kwargs):
        solving.set()
        time.sleep(0.5)
        return real(*args, **kwargs)
    monkeypatch.setattr(reposition, "solve", slow_solve)

    async def scenario():
        task = asyncio.ensure_future(core.execute("ptu1", Point((0.2, 0.1, 0.0)), OPERATOR))
        while not solving.is_set():
            await asyncio.sleep(0.01)
        core.halt_now("ptu1", OPERATOR)
        return await task
    out = run(scenario())
    assert out.superseded, out
    time.sleep(0.3)
    assert moves_on_wire(core) == [] and not core.sim.head.moving(time.monotonic())
def test_a_moves_speed_is_set_on_the_unit_first_and_a_refused_speed_moves_nothing(core):
    axes = core.sim.engine.axes
    top = axes["pan"].desired_speed
    out = run(core.execute("ptu1", Move(Axis(steps=400), Axis(steps=-100), speed=SetSpeed(10.0, 5.0)), OPERATOR,
                           Meta()))
    deg_per_step = 185.1428 / 3600
    assert out.speed.accepted and out.speed.pan_steps_s == pytest.approx(10.0 / deg_per_step, abs=0.01)
    assert (axes["pan"].desired_speed, axes["tilt"].desired_speed) == (round(10.0 / deg_per_step),
                                                                       round(5.0 / deg_per_step)) != (top, top)
    core.service.worker("ptu1").wait_idle(10)
    assert core.sim.head.steps(time.monotonic()) == pytest.approx((400, -100), abs=0.5)
    # GotoPreset and a relative Move carry one too; a move without one keeps what the unit has
    run(core.execute("ptu1", SavePreset("door", Axis(steps=0), Axis(steps=0)), OPERATOR, Meta()))
    run(core.execute("ptu1", GotoPreset("door", speed=SetSpeed(pan_deg_s=20.0)), OPERATOR, Meta()))
    assert axes["pan"].desired_speed == round(20.0 / deg_per_step)
    core.service.worker("ptu1").wait_idle(10)
    run(core.execute("ptu1", Move(Axis(steps=50), relative=True), OPERATOR, Meta()))
    assert axes["pan"].desired_speed == round(20.0 / deg_per_step)
    core.service.worker("ptu1").wait_idle(10)
    sent = len(moves_on_wire(core))
    # below the unit's lowest speed: refused by the unit, and the move is never sent
    with pytest.raises(LimitError, match="speed"):
        run(core.execute("ptu1", Move(Axis(steps=-600), speed=SetSpeed(0.1)), OPERATOR, Meta()))
    time.sleep(0.3)
    assert len(moves_on_wire(core)) == sent
    assert core.sim.head.steps(time.monotonic())[0] == pytest.approx(50, abs=0.5)


@pytest.mark.timeout(30)
def test_an_uncalibrated_fov_move_turns_through_the_nominal_lens_the_right_way(core):
    import math

    import numpy as np

    from calibration.reposition import ray_world_at
    w = core.service.worker("ptu1")
    w.config.fov_deg = (60.0, 45.0)
    with pytest.raises(NoCalibration):   # Center itself still needs a calibration
        run(core.execute("ptu1", Center((900.0, 480.0)), OPERATOR, Meta()))
    truth = core.sim.rig.model()
    cam = core.sim.rig.camera
    start = core.sim.head.steps(time.monotonic())
    # what the image point x = 0.5, y = 0.25 sees, 3 m out (the nominal lens ignores parallax)
    u, v = 0.75 * cam.width, 0.375 * cam.height
    origin, d = ray_world_at(truth, np.array([u, v]), *start)
    P = origin + 3.0 * d
    out = run(core.execute("ptu1", CenterFov(0.5, 0.25), OPERATOR, Meta(origin="mqtt")))
    assert out.uncalibrated and out.nominal_fov_deg == (60.0, 45.0) and out.world is None
    assert "no active calibration" in out.note
    deg_per_step = 185.1428 / 3600
    dpan = -math.degrees(math.atan(0.5 * math.tan(math.radians(30))))   # right of centre: negative pan
    assert out.pan.steps == pytest.approx(start[0] + dpan / deg_per_step, abs=1.0)
    assert out.tilt.steps > start[1]                                     # above the centre: tilt up
    w.wait_idle(10)
    uv = np.asarray(truth.project_steps(P[None], *core.sim.head.steps(time.monotonic())), float).reshape(2)
    before = math.hypot(u - truth.K[0, 2], v - truth.K[1, 2])
    assert math.hypot(uv[0] - truth.K[0, 2], uv[1] - truth.K[1, 2]) < 0.1 * before
    assert core.service.store.audit_log("ptu1")[0]["detail"]["uncalibrated"] is True


def test_a_command_a_door_held_while_a_halt_came_is_void_and_never_sent(core):
    # a door that queues (MQTT's lanes) passes the halt count from when the command reached it
    arrived = core.halt_count("ptu1")
    core.halt_now("ptu1", OPERATOR, meta=Meta(origin="rest"))      # any door's halt, while it waits
    with pytest.raises(Superseded, match="halted after this command arrived"):
        run(core.execute("ptu1", Move(Axis(steps=500)), OPERATOR, Meta(origin="mqtt", halt_count=arrived)))
    with pytest.raises(Superseded):
        run(core.execute("ptu1", SavePreset("late"), OPERATOR, Meta(origin="mqtt", halt_count=arrived)))
    time.sleep(0.3)
    assert moves_on_wire(core) == [] and core.presets("ptu1") == []
    out = run(core.execute("ptu1", Move(Axis(steps=50)), OPERATOR, Meta(halt_count=core.halt_count("ptu1"))))
    assert out.accepted and not out.superseded
