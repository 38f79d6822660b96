"""The head worker driven directly (no app, no HTTP) on a simulated FLIR PTU over ``sim://``.

Halt first, newest move wins, the dead-man, leases, the limit guard, and the bring-up stop of a
head found moving. The simulator's true state (``sim.head``) and the unit's frame log show what
really reached the head.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import re
import time

import pytest

from drivers.sim import protocol_sim
from drivers.sim.simulator import Simulator
from pantilt_service.config import HeadConfig, SoftLimits
from pantilt_service.core.errors import BusyError, LimitError, Superseded
from pantilt_service.core.events import EventBus
from pantilt_service.core.worker import HeadWorker
from tests.conftest import RIGS

_ids = itertools.count()


class Rig:
    def __init__(self):
        self.sim = Simulator(RIGS / "ptu-d46.toml")
        self.id = f"test-worker-{next(_ids)}"
        protocol_sim.register(self.id, self.sim)
        self.workers: list[HeadWorker] = []
        self.events: list[dict] = []
        self.bus = EventBus()
        self.bus.listen(self.events.append)

    def worker(self, limits: SoftLimits | None = None, start=True) -> HeadWorker:
        cfg = HeadConfig(id="ptu1", protocol="flir-ptu", port=f"sim://?id={self.id}",
                         baudrate=self.sim.rig.head.baudrate, timeout=0.5, limits=limits)
        w = HeadWorker(cfg, self.bus)
        self.workers.append(w)
        if start:
            w.start()
            w.wait_ready(10)
        return w

    def moving(self) -> bool:
        return self.sim.head.moving(time.monotonic())

    def steps(self):
        return self.sim.head.steps(time.monotonic())

    def close(self):
        for w in self.workers:
            w.stop()
        protocol_sim.unregister(self.id)
        self.sim.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def wait_for(cond, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def sent(w: HeadWorker, prefix: str) -> list[str]:
    """Commands sent to the unit starting with ``prefix`` (frame log, tx side)."""
    return [f["text"] for f in w.frames(200) if f["dir"] == "tx" and f["text"].lstrip().startswith(prefix)]


def position_moves(w: HeadWorker) -> list[str]:
    """The position commands sent ("PP1500 "), not the position queries ("PP ")."""
    return [t for t in sent(w, "PP") + sent(w, "TP") if re.match(r"\s*[PT]P-?\d", t)]


@pytest.mark.timeout(30)
def test_a_halt_cancels_queued_moves_and_goes_out_first(rig):
    w = rig.worker()
    with w.unit.exchange():          # the port is busy: whatever the worker picks up waits for it
        first = w.submit("move_to", 1500, 0)
        wait_for(lambda: first.running(), 3, "the worker to pick up the first move")
        queued = [w.submit("move_to", 1000 + 100 * i, 0) for i in range(3)]
        halting = concurrent.futures.ThreadPoolExecutor(1).submit(w.halt, "test")
        time.sleep(0.1)              # the halt is counted and waits for the port
        assert not halting.done()
    halting.result(5)
    for fut in [first, *queued]:     # the picked-up one too: it had not reached the wire
        with pytest.raises(Superseded):
            fut.result(5)
    time.sleep(0.3)
    assert not rig.moving() and rig.steps() == pytest.approx((0, 0))
    assert sent(w, "H") and not position_moves(w)


@pytest.mark.timeout(30)
def test_the_newest_move_wins(rig):
    w = rig.worker()
    with w.unit.exchange():
        first = w.submit("move_to", 200, 0)
        wait_for(lambda: first.running(), 3, "the worker to pick up the first move")
        older = w.submit("move_to", 900, 0)
        newest = w.submit("move_to", -400, 100)
    with pytest.raises(Superseded, match="newer move"):
        older.result(5)
    assert newest.result(5) == {"pan_steps": -400, "tilt_steps": 100}
    assert w.wait_idle(15) == (-400, 100)
    assert rig.steps() == pytest.approx((-400, 100), abs=0.5)
    assert any("PP-400" in t for t in position_moves(w))
    assert not any("PP900" in t for t in position_moves(w))      # the replaced one never reached the wire


@pytest.mark.timeout(30)
def test_the_deadman_stops_a_velocity_move(rig):
    w = rig.worker()
    t0 = time.monotonic()
    assert w.run("velocity", 300.0, 0.0, 0.4)["stopped"] is False
    wait_for(rig.moving, 2, "the head to move")
    wait_for(lambda: not rig.moving(), 3, "the dead-man to stop the head")
    took = time.monotonic() - t0
    assert 0.35 <= took <= 1.5, took             # the timeout, plus a poll, plus the deceleration
    assert any(e["type"] == "move_completed" and e["reason"] == "deadman" for e in rig.events)
    # a newer velocity command restarts the dead-man: it runs from the newest one
    w.run("velocity", 300.0, 0.0, 0.4)
    time.sleep(0.3)
    w.run("velocity", 300.0, 0.0, 0.4)
    time.sleep(0.3)
    assert rig.moving(), "the dead-man counted from the first command, not the newest"
    wait_for(lambda: not rig.moving(), 3, "the dead-man to stop the head")


@pytest.mark.timeout(30)
def test_a_lease_refuses_other_owners_but_not_a_halt(rig):
    w = rig.worker()
    w.lease("r-1")
    with pytest.raises(BusyError, match="r-1"):
        w.submit("move_to", 300, 0)
    with pytest.raises(BusyError):
        w.lease("r-2")
    assert w.run("call", "move_to", 300, 0, owner="r-1") is None        # the lease holder moves
    w.halt("operator")                                                   # halt always works
    w.release("r-2")                                                     # not the holder's: nothing
    assert w.leased_by == "r-1"
    w.release("r-1")
    assert w.run("move_to", 0, 0) == {"pan_steps": 0, "tilt_steps": 0}


@pytest.mark.timeout(30)
def test_the_guard_stops_a_velocity_move_before_a_soft_limit(rig):
    w = rig.worker(limits=SoftLimits(pan_steps=(-3000, 400)))
    assert w.limits.pan == (-3000, 400)
    # slow enough that a stalled poll on a loaded machine (0.3 s) still stops inside: ~60 steps
    w.run("velocity", 200.0, 0.0, 5.0)
    wait_for(lambda: any(e["type"] == "move_completed" and e["reason"] == "limit" for e in rig.events), 5,
             "the guard to stop the head")
    wait_for(lambda: not rig.moving(), 3, "the head to stop")
    assert rig.steps()[0] <= 400, f"the head ran past the soft limit: {rig.steps()}"
    with pytest.raises(LimitError, match="upper pan limit 400"):      # and further in that direction is refused
        w.run("velocity", 200.0, 0.0, 5.0)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("speed", [200.0, 20.0])
def test_a_head_found_moving_at_start_up_is_stopped(rig, speed):
    """A service that died during a jog leaves the head running: the next one stops it at bring-up.

    The FLIR turning at a speed gives its target as where it is, so one round of reads shows it off its
    target only by what it turned between the two replies: at 20 steps/s not a whole step, and the head
    was left running (it failed before the bring-up read the position a second time), at 200 steps/s one
    or two steps, mostly (one suite run in a few failed)."""
    rig.sim.head.axis("pan").set_velocity(speed)         # nobody in this process commanded that
    wait_for(rig.moving, 2, "the simulated head to move")
    w = rig.worker()
    wait_for(lambda: not rig.moving(), 3, "the worker to stop the head it found moving")
    # said once a read sees it at rest, with where it came to rest
    wait_for(lambda: any(e["type"] == "move_aborted" for e in rig.events), 5, "the move_aborted event")
    ev = [e for e in rig.events if e["type"] == "move_aborted"]
    assert ev[0]["reason"] == "found moving at start-up" and ev[0]["head"] == "ptu1", rig.events
    assert ev[0]["position_steps"][0] == pytest.approx(rig.steps()[0], abs=1.0), (ev, rig.steps())
    assert sent(w, "H")


@pytest.mark.timeout(30)
def test_a_head_found_still_at_start_up_is_left_alone(rig):
    w = rig.worker()
    time.sleep(0.3)
    assert not sent(w, "H") and not any(e["type"] == "move_aborted" for e in rig.events)


@pytest.mark.timeout(30)
def test_a_limit_the_unit_reports_is_an_event(rig):
    """With its limits disabled (LD) a FLIR unit says !P when an axis runs onto its hard stop: an event."""
    rig.sim.engine.limit_mode = "D"      # as an `LD` from another program would leave it
    w = rig.worker()
    hi = rig.sim.head.axis("pan").limits[1]
    w.run("move_to", hi, None)
    wait_for(lambda: any(e["type"] == "limit_hit" for e in rig.events), 10, "a limit_hit event")
    ev = next(e for e in rig.events if e["type"] == "limit_hit")
    assert ev["head"] == "ptu1" and ev["axis"] == "pan" and ev["side"] == "max", ev


@pytest.mark.timeout(60)
def test_a_unit_that_never_answers_shows_an_estimated_position(tmp_path):
    """Pelco-D with replies = false: unknown until the first absolute move, then estimated (not UNKNOWN)."""
    rig_file = tmp_path / "silent.toml"
    rig_file.write_text((RIGS / "pelco-d.toml").read_text() + "\n[head.options]\nreplies = false\n")
    sim = Simulator(rig_file)
    sid = f"test-worker-silent-{next(_ids)}"
    protocol_sim.register(sid, sim)
    bus = EventBus()
    h = sim.rig.head
    cfg = HeadConfig(id="pelco1", protocol="pelco-d", port=f"sim://?id={sid}", baudrate=h.baudrate,
                     address=h.address, timeout=0.3,
                     options={"replies": False, "max_speed": h.max_speed, "acceleration": h.acceleration})
    w = HeadWorker(cfg, bus)
    try:
        w.start()
        w.wait_ready(10)
        wait_for(lambda: w.state().connected, 5, "the silent unit to count as connected")
        assert w.state().position_source == "unknown" and w.state().move_status == "UNKNOWN"
        w.run("move_to", 100, 50)
        wait_for(lambda: w.state().position_source == "estimated" and not w.state().moving, 40,
                 "an estimated position after the move")
        s = w.state()
        assert (s.pan_steps, s.tilt_steps) == (100, 50) and s.move_status == "IDLE"
        p, t = sim.head.steps()
        assert abs(p - 100) < 1 and abs(t - 50) < 1
    finally:
        w.stop()
        protocol_sim.unregister(sid)
        sim.close()
