"""Drivers on a bad link: the rig's [faults] against every protocol, over real TCP.

- 1 % of the unit's bytes dropped and 1 % corrupted: every query answers the
  true position or fails with a PanTiltError (never a wrong answer, never
  another exception), and every absolute move ends at its target.
- The link closing every ~2 s: 100 moves complete through the reconnects.
"""

from __future__ import annotations

import random
import time

import pytest

from drivers.errors import LimitError, PanTiltError
from drivers.registry import open_unit
from drivers.unit import Limits

PROTOCOLS = ["flir-ptu", "pelco-d"]
# small, fast moves keep these tests short; the rig stays a valid rig
FAST = {"max_speed": 20000, "acceleration": 80000}


def _open(h):
    options = {}
    if h.protocol == "pelco-d":
        options = {"limits": Limits(pan=tuple(h.rig.head.pan_limits), tilt=tuple(h.rig.head.tilt_limits)),
                   "max_speed": h.rig.head.max_speed}
    unit = open_unit(h.head_config(timeout=0.15), **options)
    deadline = time.monotonic() + 10
    while True:
        try:
            unit.open()
            return unit
        except PanTiltError:
            # a mangled reply during the opening handshake is a clear failure; the caller may retry
            if time.monotonic() > deadline:
                raise
            unit.close()


def _retry(fn, deadline_s=10.0):
    """Call ``fn`` until it succeeds; only PanTiltErrors may come out of a driver on a bad link."""
    end = time.monotonic() + deadline_s
    failures = 0
    while True:
        try:
            return fn(), failures
        except LimitError:
            raise
        except PanTiltError:
            failures += 1
            if time.monotonic() > end:
                raise


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_lossy_link_answers_right_or_fails_clearly(protocol, start_sim):
    h = start_sim(protocol, "tcp", faults={"drop_rate": 0.01, "corrupt_rate": 0.01}, seed=3, **FAST)
    unit = _open(h)
    rng = random.Random(5)
    try:
        lim = unit.limits()
        answered = failed = 0
        wrong = []
        for _ in range(60):
            p, t = (round(x) for x in h.sim.head.steps())
            try:
                got = unit.position()
            except PanTiltError:
                failed += 1
                continue
            except Exception as e:     # anything else escaping the driver is a bug
                pytest.fail(f"{type(e).__name__} escaped the driver: {e}")
            answered += 1
            if got != (p, t):
                wrong.append((got, (p, t)))
        assert not wrong, f"wrong answers: {wrong[:5]}"
        assert answered >= 50, (answered, failed)          # retries hide most faults
        for _ in range(8):
            target = (rng.randint(lim.pan[0] // 4, lim.pan[1] // 4), rng.randint(lim.tilt[0] // 4, lim.tilt[1] // 4))
            try:
                _retry(lambda: unit.move_to(*target))
                final, _ = _retry(lambda: unit.wait(timeout=10))
            except Exception as e:
                if not isinstance(e, PanTiltError):
                    pytest.fail(f"{type(e).__name__} escaped the driver: {e}")
                raise
            assert h.sim.head.wait_idle(5)
            true = tuple(round(x) for x in h.sim.head.steps())
            assert true == target, f"asked {target}, the head is at {true}"
            assert final == target
        link = h.sim.links[-1]
        assert link.dropped + link.corrupted > 0            # the faults really happened
    finally:
        unit.close()


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_hundred_moves_through_reconnects(protocol, start_sim):
    h = start_sim(protocol, "tcp", faults={"disconnect_after_s": 2.0}, seed=4, **FAST)
    unit = _open(h)
    rng = random.Random(9)
    t0 = time.monotonic()
    try:
        failures = 0
        for i in range(100):
            target = (rng.randint(-100, 100), rng.randint(-100, 100))
            _, f1 = _retry(lambda: unit.move_to(*target))
            final, f2 = _retry(lambda: unit.wait(timeout=10, poll=0.01))
            failures += f1 + f2
            true = tuple(round(x) for x in h.sim.head.steps())
            assert final == target and true == target, (i, target, final, true)
        elapsed = time.monotonic() - t0
        reconnects = unit.health().reconnects
        assert h.sim.connections >= 3 and reconnects >= 2, (h.sim.connections, reconnects, elapsed)
        assert elapsed < 30
    finally:
        unit.close()
