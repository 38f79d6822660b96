"""Continuous pan on a slip-ring FLIR PTU (issue 22): ``PCE``, positions that wrap, the short way round.

Against the simulated unit over a real TCP socket, with ``continuous_pan = true`` in the
head's options as a configuration gives it; the truth is the simulator's unwrapped count.
"""

from __future__ import annotations

import time

import pytest

from drivers.errors import LimitError
from drivers.registry import open_unit

TURN = 7000          # half steps in a turn of the D46 (1296000 / 185.1428)


def test_pan_wraps_and_a_move_takes_the_short_way_round(start_sim):
    h = start_sim("flir-ptu", "tcp")
    config = h.head_config()
    config["options"] = {"continuous_pan": True}
    unit = open_unit(config, open=True)
    head = h.sim.head
    try:
        assert unit.limits().pan == (-TURN // 2, TURN // 2 - 1)      # a whole turn, past the factory ±3090
        assert unit.limits().tilt == (-907, 604)                       # tilt keeps its limits
        unit.move_to(3400, 0)
        unit.wait(10)
        assert head.steps()[0] == pytest.approx(3400)

        # -3400 is 200 steps on, not 6800 back
        t0 = time.monotonic()
        unit.move_to(pan=-3400)
        lowest = head.steps()[0]
        while unit.is_moving():
            lowest = min(lowest, head.steps()[0])
        assert time.monotonic() - t0 < 1.0
        assert head.steps()[0] == pytest.approx(3600) and lowest >= 3400 - 1e-6
        assert unit.position()[0] == -3400                            # the count wraps

        # an offset turns by itself, across the wrap and by more than half a turn
        unit.move_by(pan=5000)
        unit.wait(20)
        assert head.steps()[0] == pytest.approx(8600)
        assert unit.position()[0] == 8600 - TURN                     # 1600: once round and on
        with pytest.raises(LimitError):
            unit.move_to(pan=TURN // 2)                               # not a count the unit reports
    finally:
        unit.close()


def test_without_continuous_mode_the_factory_range_holds(start_sim):
    h = start_sim("flir-ptu", "tcp")
    config = h.head_config()
    config["options"] = {"continuous_pan": False}
    unit = open_unit(config, open=True)
    try:
        assert unit.limits().pan == (-3090, 3090)
        with pytest.raises(LimitError):
            unit.move_to(pan=3400)
    finally:
        unit.close()
