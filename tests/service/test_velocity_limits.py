"""Continuous (velocity) moves stop before the configured soft limits, and don't start into them.

The real app under uvicorn on the simulator over TCP at 9600 baud. Pelco-D has no
soft limits of its own and runs a speed move until its hard stop; a FLIR PTU stops
at its own limits but not at the narrower ones of the configuration. The head's
worker stops the move from its polls (``pantilt_service.core.guard``: position plus the
distance needed to stop must stay inside the limit), so the true position, sampled
in the simulator every few milliseconds, never passes the limit: no overshoot
margin is allowed.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest

from pantilt_service.config import SoftLimits

CASES = {
    # protocol: (head id, soft pan limits in steps, speed deg/s)
    "pelco-d": ("pelco1", (-2000, 2000), 20.0),
    "flir-ptu": ("ptu1", (-1000, 1000), 20.0),
}


class Watch:
    """The simulator's true pan position, sampled in a thread: its extremes."""

    def __init__(self, sim):
        self.sim, self.hi, self.lo = sim, -1e18, 1e18
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            p = self.sim.true_steps()[0]
            self.hi, self.lo = max(self.hi, p), min(self.lo, p)
            time.sleep(0.003)

    def stop(self):
        self._stop.set()
        self._t.join(2)


def start(protocol, sim_factory, serve_factory, config_factory):
    head, soft, speed = CASES[protocol]
    sim = sim_factory(protocol, camera=False)
    cfg = config_factory([sim])
    cfg.heads[0] = dataclasses.replace(cfg.heads[0], limits=SoftLimits(pan_steps=soft))
    live = serve_factory(cfg)
    live.wait_connected(head, 15)
    return sim, live, head, soft, speed


@pytest.mark.timeout(90)
@pytest.mark.parametrize("protocol", sorted(CASES))
def test_a_velocity_move_stops_before_the_soft_limit(protocol, sim_factory, serve_factory, config_factory):
    sim, live, head, (lo, hi), speed = start(protocol, sim_factory, serve_factory, config_factory)
    c = live.client
    w = Watch(sim)
    try:
        for sign, bound in ((+1, hi), (-1, lo)):
            # a long dead-man: only the limit guard can stop it in time
            r = c.post(f"/heads/{head}/velocity", json={"pan_deg_s": sign * speed, "timeout_s": 8.0})
            assert r.status_code == 202, r.text
            t0 = time.monotonic()
            live.wait_idle(head, 15)
            took = time.monotonic() - t0
            assert sim.sim.head.wait_idle(3)
            p = sim.true_steps()[0]
            assert took < 6.0, f"stopped by the dead-man after {took:.1f} s, not by the limit guard"
            # it went most of the way there ...
            assert sign * p > 0.4 * abs(bound), f"stopped at {p}, far short of the limit {bound}"
    finally:
        w.stop()
    # ... and never past the limit, on either side
    assert w.hi <= hi and w.lo >= lo, f"pan went to [{w.lo:.0f}, {w.hi:.0f}], outside the soft limits [{lo}, {hi}]"


@pytest.mark.timeout(90)
@pytest.mark.parametrize("protocol", sorted(CASES))
def test_a_velocity_into_a_limit_the_head_is_at_is_refused(protocol, sim_factory, serve_factory, config_factory):
    sim, live, head, (lo, hi), speed = start(protocol, sim_factory, serve_factory, config_factory)
    c = live.client
    r = c.post(f"/heads/{head}/move", json={"pan_steps": hi})
    assert r.status_code == 202, r.text
    live.wait_idle(head, 15)
    assert sim.sim.head.wait_idle(3)
    assert sim.true_steps()[0] == pytest.approx(hi, abs=1)

    w = Watch(sim)
    try:
        r = c.post(f"/heads/{head}/velocity", json={"pan_deg_s": speed, "timeout_s": 2.0})
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["error"] == "limit" and body["axis"] == "pan"
        assert f"limit {hi}" in body["detail"] and "upper" in body["detail"], body["detail"]
        time.sleep(0.4)
    finally:
        w.stop()
    assert w.hi <= hi + 0.5 and w.lo >= hi - 1, f"the head moved ({w.lo:.0f}..{w.hi:.0f}) on a refused velocity"
    assert not live.service.worker(head).busy   # no move in flight, no dead-man armed

    # inward is fine
    r = c.post(f"/heads/{head}/velocity", json={"pan_deg_s": -speed / 2, "timeout_s": 0.4})
    assert r.status_code == 202, r.text
    live.wait_idle(head, 15)
    assert sim.sim.head.wait_idle(3)
    assert sim.true_steps()[0] < hi - 20


@pytest.mark.timeout(90)
@pytest.mark.parametrize("body", [{"pan_steps": 100}, {"pan_steps": 50, "relative": True}],
                         ids=["absolute", "relative"])
@pytest.mark.parametrize("protocol", sorted(CASES))
def test_a_position_move_naming_one_axis_stops_a_continuous_move_on_the_other(
        protocol, body, sim_factory, serve_factory, config_factory):
    """A pan-only move during a pan+tilt velocity move: the omitted tilt stays, it doesn't spin on.

    The position move ends the continuous one (and its dead-man); Pelco-D's pan-position
    command leaves a running tilt speed move alone, so the worker must stop that axis itself.
    """
    head = CASES[protocol][0]
    sim = sim_factory(protocol, camera=False)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(head, 15)
    c = live.client
    r = c.post(f"/heads/{head}/velocity", json={"pan_deg_s": 5.0, "tilt_deg_s": 3.0, "timeout_s": 1.0})
    assert r.status_code == 202, r.text
    time.sleep(0.3)
    r = c.post(f"/heads/{head}/move", json=body)
    assert r.status_code == 202, r.text
    # well past the 1 s dead-man the velocity move had: everything must have stopped
    assert sim.sim.head.wait_idle(4), f"still moving at {sim.true_steps()} 4 s after a pan-only move"
    tilt = sim.true_steps()[1]
    time.sleep(0.5)
    assert sim.true_steps()[1] == pytest.approx(tilt, abs=0.5), "the omitted tilt axis kept moving"
    live.wait_idle(head, 10)
    r = c.get(f"/heads/{head}").json()
    assert r["move_status"] == "IDLE"
    assert r["tilt"]["steps"] == pytest.approx(sim.true_steps()[1], abs=1)
