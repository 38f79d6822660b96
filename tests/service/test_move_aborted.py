"""``move_aborted`` says where the head came to rest after a halt, not where the last poll saw it while
it was still running and braking. Real app under uvicorn, a simulated FLIR head over TCP, events
taken from the core as every door's stream gets them.
"""

from __future__ import annotations

import threading
import time

import pytest


HEAD = "ptu1"


@pytest.fixture(scope="module")
def live(module_harness):
    return module_harness.stack("flir-ptu", camera=False)


class Events:
    def __init__(self, control):
        self.got: list[dict] = []
        self.cv = threading.Condition()
        control.listen(self._add)

    def _add(self, ev):
        with self.cv:
            self.got.append(ev)
            self.cv.notify_all()

    def wait(self, kind: str, timeout: float = 10.0) -> dict:
        end = time.monotonic() + timeout
        with self.cv:
            while True:
                found = [e for e in self.got if e.get("type") == kind and e.get("head") == HEAD]
                if found:
                    return found[0]
                left = end - time.monotonic()
                assert left > 0, f"no {kind} within {timeout} s: {[e.get('type') for e in self.got]}"
                self.cv.wait(left)


@pytest.mark.timeout(60)
def test_a_halted_moves_event_has_the_position_it_came_to_rest_at(live):
    c, sim = live.client, live.sim
    events = Events(live.control)
    start = sim.true_steps()[0]
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": int(start) + 3000, "tilt_steps": 0}).status_code == 202
    end = time.monotonic() + 10
    while sim.true_steps()[0] < start + 600:      # well under way, at speed
        assert time.monotonic() < end, "the head did not move"
        time.sleep(0.01)
    assert c.post(f"/heads/{HEAD}/halt").status_code == 200
    assert sim.sim.head.wait_idle(5)
    rest = sim.true_steps()
    ev = events.wait("move_aborted")
    assert ev["reason"] == "halt" and ev["target_steps"][0] == int(start) + 3000, ev
    assert ev["position_steps"] == pytest.approx(list(rest), abs=1.0), (ev, rest)
    assert c.get(f"/heads/{HEAD}").json()["pan"]["steps"] == pytest.approx(rest[0], abs=1.0)
