"""Halt on its own path: a flood of slow requests in the shared thread pool doesn't delay it.

Issue 17: with 45 clients polling snapshots, ``POST /halt`` answered after 845 ms, because it ran
in the same thread pool as the snapshot route (which serialises on the camera). Here the camera
takes 0.2 s per image and 45 snapshot pollers fill the pool; the halt must still answer at once.
"""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest

HEAD = "pelco1"


class SlowCamera:
    def __init__(self, delay: float, released: threading.Event):
        self.delay, self.released = delay, released

    def snapshot(self):
        self.released.wait(self.delay)       # slow until the test is done with it
        return np.zeros((48, 64, 3), np.uint8)


@pytest.mark.timeout(90)
def test_halt_answers_at_once_while_snapshots_fill_the_thread_pool(sim_factory, serve_factory, config_factory):
    sim = sim_factory("pelco-d", camera=True)
    stop = threading.Event()
    live = serve_factory(config_factory([sim]), camera_factory=lambda source: SlowCamera(0.2, stop))
    live.wait_connected(HEAD, 15)
    idle = []
    for _ in range(3):
        t0 = time.perf_counter()
        assert live.client.post(f"/heads/{HEAD}/halt").status_code == 200
        idle.append(time.perf_counter() - t0)
    def poll():
        with httpx.Client(base_url=live.url + "/api/v1", timeout=60) as c:
            while not stop.is_set():
                try:
                    c.get(f"/heads/{HEAD}/snapshot")
                except httpx.HTTPError:
                    return
    threads = [threading.Thread(target=poll, daemon=True) for _ in range(45)]
    for t in threads:
        t.start()
    try:
        time.sleep(1.0)                      # every pool thread now waits for the camera
        r = live.client.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 5.0, "timeout_s": 5.0})
        assert r.status_code == 202, r.text
        t0 = time.perf_counter()
        r = live.client.post(f"/heads/{HEAD}/halt")
        took = time.perf_counter() - t0
        assert r.status_code == 200 and r.json() == {"halted": True}
        print(f"halt: idle {1000 * min(idle):.1f} ms, under 45 snapshot pollers {1000 * took:.1f} ms")
        assert took < 0.5, f"halt took {took:.2f} s behind the snapshots (idle {min(idle):.3f} s)"
        time.sleep(0.3)
        assert not sim.sim.head.moving(time.monotonic())
    finally:
        stop.set()
        for t in threads:
            t.join(10)


@pytest.mark.timeout(60)
def test_a_slow_disk_neither_delays_a_halts_answer_nor_stalls_the_event_loop(sim_factory, serve_factory,
                                                                              config_factory):
    """An audit record is a committed SQLite write, which waits for the disk (tens of milliseconds on a
    busy machine, here a second). It is written on a thread of its own: a move's answer waits for its
    record, but the event loop, and the state reads and halts it serves meanwhile, don't; a halt is
    answered once it went out, and its record follows (the audit log, read through the API, has it)."""
    sim = sim_factory("pelco-d", camera=False)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    store = live.service.store
    real = store.audit
    SLOW = 1.0

    def slow_audit(*a, **kw):
        time.sleep(SLOW)
        return real(*a, **kw)
    store.audit = slow_audit
    answered = {}

    def velocity():
        with httpx.Client(base_url=live.url + "/api/v1", timeout=30) as c:
            t0 = time.perf_counter()
            r = c.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 5.0, "timeout_s": 5.0})
            answered["velocity"] = (r.status_code, time.perf_counter() - t0)
    t = threading.Thread(target=velocity, daemon=True)
    t.start()
    end = time.monotonic() + 10
    while not sim.sim.head.moving(time.monotonic()):
        assert time.monotonic() < end, "the head did not start"
        time.sleep(0.01)
    t0 = time.perf_counter()
    assert live.client.get(f"/heads/{HEAD}").status_code == 200
    read = time.perf_counter() - t0
    t.join(30)
    assert answered["velocity"][0] == 202 and answered["velocity"][1] >= SLOW   # it waited for its record
    assert read < SLOW / 2, f"a state read took {read:.2f} s while a move's record was written"
    t0 = time.perf_counter()
    r = live.client.post(f"/heads/{HEAD}/halt")
    took = time.perf_counter() - t0
    assert r.status_code == 200 and r.json() == {"halted": True}
    assert took < SLOW / 2, f"the halt's answer waited {took:.2f} s for the disk"
    assert sim.sim.head.wait_idle(3)
    actions = [a["action"] for a in live.client.get("/audit", params={"head": HEAD}).json()]
    assert actions[:2] == ["halt", "velocity"], actions
