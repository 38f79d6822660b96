"""Review findings (H12): races and holes found by reading the service against the spec.

Real app under uvicorn, real simulator over TCP, real SQLite file (see conftest.py).
"""

from __future__ import annotations

import concurrent.futures
import time

import pytest

from tests.service.test_link_faults import FAST, CuttableLink, _wait_for

HEAD = "pelco1"


@pytest.mark.timeout(60)
def test_halt_during_an_outage_keeps_the_deadman_armed(sim_factory, serve_factory, config_factory):
    """A halt that can't reach the unit (link down) must not disarm the continuous move's dead-man.

    Otherwise the head, still spinning by itself, spins on for ever once the link is back.
    """
    from tests.harness import Sim
    sim = sim_factory("pelco-d", camera=False, **FAST)
    relay = CuttableLink(int(sim.url.rsplit(":", 1)[1]))
    try:
        live = serve_factory(config_factory([Sim(sim.sim, relay.url, None, sim.rig)]))
        live.wait_connected(HEAD, 15)
        r = live.client.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 4.0, "timeout_s": 1.0})
        assert r.status_code == 202, r.text
        _wait_for(lambda: sim.sim.head.moving(time.monotonic()), 3, "the head spinning")
        relay.cut()
        r = live.client.post(f"/heads/{HEAD}/halt")
        assert r.status_code in (502, 503, 504), r.text      # the halt could not get through
        assert sim.sim.head.moving(time.monotonic())
        time.sleep(1.5)
        relay.restore()
        _wait_for(lambda: not sim.sim.head.moving(time.monotonic()), 8,
                  "the service halting the head once the link is back")
    finally:
        relay.close()


def _latency_live(sim_factory, serve_factory, config_factory):
    # every reply 250 ms late: a command the worker has picked up stays on the wire long enough to race
    sim = sim_factory("pelco-d", camera=False, faults={"latency_ms": 250.0}, **FAST)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    live.wait_idle(HEAD)
    return sim, live


def _wait_running(fut, w, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if fut.running() and not w.queued:
            return
        time.sleep(0.005)
    raise AssertionError("the worker did not pick the command up")


@pytest.mark.timeout(60)
def test_halt_cancels_a_move_the_worker_has_already_picked_up(sim_factory, serve_factory, config_factory):
    """A relative move reads the position first; a halt arriving meanwhile must stop it going out after."""
    sim, live = _latency_live(sim_factory, serve_factory, config_factory)
    w = live.service.worker(HEAD)
    start = sim.true_steps()
    fut = w.submit("move_by", 3000, 0)
    _wait_running(fut, w)                 # popped: now reading the position over the slow link
    r = live.client.post(f"/heads/{HEAD}/halt")
    assert r.status_code == 200, r.text
    with pytest.raises(Exception) as e:
        fut.result(10)
    assert "halt" in str(e.value)
    time.sleep(1.0)
    assert sim.true_steps() == pytest.approx(start, abs=0.5), "a move went out after the halt"


@pytest.mark.timeout(60)
def test_halt_drops_a_queued_calibration_run_move(sim_factory, serve_factory, config_factory):
    """A run's moves go through the worker as "call"s; a halt (or a cancel) must drop one still queued."""
    sim, live = _latency_live(sim_factory, serve_factory, config_factory)
    w = live.service.worker(HEAD)
    start = sim.true_steps()
    w.lease("r-99")
    try:
        blocker = w.submit("call", "position", owner="r-99")      # keeps the worker on the wire
        _wait_running(blocker, w)
        fut = w.submit("call", "move_to", 3000, None, owner="r-99")
        assert not fut.running()
        r = live.client.post(f"/heads/{HEAD}/halt")
        assert r.status_code == 200, r.text
        blocker.result(10)
        with pytest.raises(Exception) as e:
            fut.result(10)
        assert "halt" in str(e.value)
        time.sleep(1.0)
        assert sim.true_steps() == pytest.approx(start, abs=0.5), "the run's move went out after the halt"
    finally:
        w.release("r-99")

