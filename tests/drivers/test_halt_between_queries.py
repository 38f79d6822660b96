"""A halt goes on the wire between a poll's queries, not after the whole poll (issue 22).

A FLIR poll reads four numbers (targets, then positions) holding the port: at 9600 baud that is
~40 ms in which a halt used to wait. Now the poller lets a waiting halt go at the next query
boundary, then reads its round again. The wire says which: in the unit's frame log, between the
moment ``halt()`` is called and its frame, at most the one query already under way goes out.
Counting frames, not milliseconds, keeps the test true on a loaded machine.
"""

from __future__ import annotations

import random
import threading
import time

import pytest

from drivers.registry import open_unit

HALT_FRAMES = {"flir-ptu": lambda b: b.strip().endswith(b"H"), "pelco-d": lambda b: len(b) == 7 and b[2:6] == bytes(4)}


@pytest.mark.parametrize("protocol", ["flir-ptu", "pelco-d"])
def test_a_halt_waits_for_one_query_at_most_while_polls_run(start_sim, protocol):
    h = start_sim(protocol)
    unit = open_unit(h.head_config())
    unit.open()
    stop = threading.Event()
    polls = [0]

    def poll():
        while not stop.is_set():
            unit.motion()
            polls[0] += 1
    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    rng = random.Random(22)
    waited = []
    try:
        time.sleep(0.3)
        for _ in range(12):
            time.sleep(rng.uniform(0.01, 0.06))    # anywhere in a poll's round
            t0 = time.time()
            unit.halt()
            frames = [f for f in unit.frames.recent() if f.direction == "tx" and f.time >= t0]
            halt_at = next(i for i, f in enumerate(frames) if HALT_FRAMES[protocol](f.data))
            waited.append(halt_at)                  # queries sent after the call, before the halt
    finally:
        stop.set()
        poller.join(5)
        unit.close()
    assert polls[0] > 10
    # at most the query already on its way when halt() was called; before, up to the rest of the round
    assert max(waited) <= 1, waited
