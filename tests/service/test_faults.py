"""Link faults while the service is in use: it reports the head offline, recovers, never answers 5xx but 503/504."""

from __future__ import annotations

import time

import httpx
import pytest

from tests.harness import Sim


def _wait(pred, timeout=10.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_simulator_killed_and_restarted(sim_factory, serve_factory, config_factory):
    from drivers.sim.simulator import Simulator
    sim = sim_factory("flir-ptu", camera=False)
    live = serve_factory(config_factory([sim]))
    live.wait_connected("ptu1")
    c = live.client
    c.post("/heads/ptu1/move", json={"pan_steps": 500})
    live.wait_idle("ptu1")
    port = int(sim.url.rsplit(":", 1)[1])
    sim.sim.close()                                   # the unit goes away
    h = _wait(lambda: (j := c.get("/heads/ptu1").json()) and not j["connected"] and j, what="offline")
    assert h["move_status"] == "UNKNOWN" and h["position_source"] == "unknown" and h["error"]
    r = c.post("/heads/ptu1/move", json={"pan_steps": 100})
    assert r.status_code in (503, 504) and r.json()["error"] in ("unavailable", "timeout")
    assert c.post("/heads/ptu1/halt").status_code in (503, 504)
    assert c.get("/heads").status_code == 200
    # a new unit on the same port (it starts at 0, as a power-cycled head would)
    sim2 = Simulator(sim.rig)
    try:
        sim2.start_tcp("127.0.0.1", port)
        h = _wait(lambda: (j := c.get("/heads/ptu1").json()) and j["connected"] and j["position_source"] == "unit"
                  and j, timeout=20, what="recovery")
        assert h["pan"]["steps"] == 0                  # re-read, not the stale 500
        assert c.post("/heads/ptu1/move", json={"pan_steps": -300}).status_code == 202
        live.wait_idle("ptu1")
        assert sim2.head.steps(time.monotonic())[0] == pytest.approx(-300, abs=0.5)
        m = c.get("/metrics").text
        assert 'pantilt_head_link_down_total{head="ptu1"} 1.0' in m
    finally:
        sim2.close()


@pytest.mark.parametrize("faults", [{"drop_rate": 0.01, "corrupt_rate": 0.01}, {"disconnect_after_s": 1.5}])
def test_moves_complete_through_faults(faults, sim_factory, serve_factory, config_factory):
    sim = sim_factory("pelco-d", camera=False, faults=faults)
    live = serve_factory(config_factory([sim]))
    live.wait_connected("pelco1", timeout=20)
    c = live.client
    codes = []
    targets = [(800, 0), (-600, 200), (1200, -300), (0, 0), (300, 300), (-900, -100)]
    for pan, tilt in targets:
        for attempt in range(8):    # a client retries what the service says is temporarily unavailable
            r = c.post("/heads/pelco1/move", json={"pan_steps": pan, "tilt_steps": tilt})
            codes.append(r.status_code)
            if r.status_code == 202:
                break
            assert r.status_code in (503, 504), r.text
            time.sleep(0.3)
        assert r.status_code == 202
        _wait(lambda: sim.true_steps() == pytest.approx((pan, tilt), abs=0.5)
              and not sim.sim.head.moving(time.monotonic()), timeout=15, what=f"arrival at {(pan, tilt)}")
        for _ in range(3):
            assert c.get("/heads/pelco1").status_code == 200
    assert all(code < 500 or code in (503, 504) for code in codes)
    if "disconnect_after_s" in faults:
        assert live.service.worker("pelco1").health()["reconnects"] >= 1
