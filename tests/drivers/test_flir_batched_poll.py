"""A FLIR poll's queries go out in one write, and every reply lands on its own query (issue 22).

The D46 reads commands from its input as they come and answers them in order, so a round (``PO TO PP
TP``) is one write and one stream of replies. The risk is replies out of step: a halt that comes in
the middle of a round goes out at once, and the replies the unit still owes for the round come in
ahead of the halt's own ``*``. The driver counts them and skips them; it never flushes them (which
could cut one in half and leave its tail to pass for the next reply). Every value here is distinct
(positions, targets, speeds), so a reply read for the wrong query shows.
"""

from __future__ import annotations

import random
import threading
import time

import pytest

from drivers.flir_ptu.unit import FlirPtuUnit
from drivers.transport import Transport

from .conftest import build_rig

PAN, TILT = 1234, -567
SPEEDS = {"pan": 1500, "tilt": 1700}


@pytest.fixture(scope="module")
def sim():
    from drivers.sim.simulator import Simulator
    sim = Simulator(build_rig("flir-ptu"), seed=0)
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def ptu(sim):
    sim.head.pan.set_position(PAN)
    sim.head.tilt.set_position(TILT)
    host, port = sim.start_tcp("127.0.0.1", 0)
    unit = FlirPtuUnit(Transport(f"socket://{host}:{port}", baudrate=sim.rig.head.baudrate, timeout=0.5))
    unit.open()
    unit.set_speed(**SPEEDS)
    yield unit
    unit.close()


def _sent_since(unit, t0: float) -> list[bytes]:
    return [f.data for f in unit.frames.recent() if f.direction == "tx" and f.time >= t0]


def test_a_round_is_one_write_and_its_replies_land_in_order(ptu):
    t0 = time.time()
    assert ptu.motion() == (False, (PAN, TILT))
    assert _sent_since(ptu, t0) == [b"PO TO PP TP "]
    t0 = time.time()
    assert ptu.position() == (PAN, TILT)
    assert ptu.targets() == (PAN, TILT)
    assert _sent_since(ptu, t0) == [b"PP TP ", b"PO TO "]


def test_halts_and_other_queries_in_the_middle_of_rounds_never_take_a_reply_out_of_step(ptu):
    before = ptu.health()
    stop = threading.Event()
    wrong: list = []
    counts = {"polls": 0, "speeds": 0}

    def poll():
        while not stop.is_set():
            got = ptu.motion()
            counts["polls"] += 1
            if got != (False, (PAN, TILT)):
                wrong.append(("motion", got))

    def ask_speeds():
        while not stop.is_set():
            got = ptu.speeds()
            counts["speeds"] += 1
            if got != SPEEDS:
                wrong.append(("speeds", got))

    threads = [threading.Thread(target=poll, daemon=True), threading.Thread(target=ask_speeds, daemon=True)]
    for t in threads:
        t.start()
    rng = random.Random(22)
    try:
        halts, give_up = 0, time.monotonic() + 20
        while (halts < 15 or counts["polls"] < 12 or counts["speeds"] < 12) and time.monotonic() < give_up:
            time.sleep(rng.uniform(0.005, 0.04))          # anywhere in a round
            ptu.halt()
            halts += 1
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    after = ptu.health()
    assert counts["polls"] >= 12 and counts["speeds"] >= 12
    assert wrong == []
    assert ptu.position() == (PAN, TILT)
    # nothing was taken for noise, timed out or read again
    for key in ("noise_bytes", "retries", "resyncs", "batch_fallbacks"):
        assert after.extra[key] == before.extra[key], key
    assert after.timeouts == before.timeouts and after.errors == before.errors
    # though halts came into a round and the replies it still owed were skipped, by count
    assert after.extra["owed_skipped"] > before.extra["owed_skipped"]


def test_a_round_that_loses_a_reply_is_read_again_query_by_query(ptu, sim):
    # (last in the module: the lost reply makes the line suspect, so reads are confirmed for a while)
    link = sim.links[-1]
    real = link.write
    replies = []

    def lose_the_second(data):
        if data.startswith(b"*") and len(replies) < 2:
            replies.append(data)
            if len(replies) == 2:
                return                                    # TO's reply never reaches the host
        real(data)
    before = ptu.health().extra
    link.write = lose_the_second
    try:
        assert ptu.motion() == (False, (PAN, TILT))
    finally:
        link.write = real
    after = ptu.health().extra
    assert after["batch_fallbacks"] == before["batch_fallbacks"] + 1 and after["batching"]
    assert after["confirming"]                            # read one by one, each confirmed
    assert ptu.position() == (PAN, TILT) and ptu.targets() == (PAN, TILT)
