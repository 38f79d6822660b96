"""Backlash in the simulator (issue 22, spec section 1 ``head.backlash``): a dead band when an axis reverses.

The same step count lands on two angles depending on the way it was approached; approached
from one side it lands on one. Driven through the FLIR driver over a real TCP socket, checked
on the simulator's true angles and in the camera's rendered images.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from calibration.board import detect
from calibration.errors import CalibrationError, ConfigError
from drivers.flir_ptu.unit import FlirPtuUnit
from drivers.transport import Transport

PLAY = (4.0, 2.0)      # steps: 0.2 and 0.1 degree on the D46


def go(unit, pan, tilt):
    unit.move_to(pan, tilt)
    return unit.wait(10)


def test_the_same_count_lands_on_two_angles_and_one_side_gives_one(start_sim):
    h = start_sim("flir-ptu", "tcp", backlash=list(PLAY))
    unit = FlirPtuUnit(Transport(h.url, baudrate=h.rig.head.baudrate, timeout=1.0))
    unit.open()
    head, scale = h.sim.head, h.rig.head.pan_scale
    try:
        go(unit, 100, 50)                      # from below on both axes
        from_below = head.angles()
        image_below = h.sim.renderer.render(*from_below)
        go(unit, 300, 250)
        go(unit, 100, 50)                      # from above
        from_above = head.angles()
        assert unit.position() == (100, 50)    # the unit counts the same steps
        assert from_above[0] - from_below[0] == pytest.approx(PLAY[0] * scale, rel=1e-6)
        assert from_above[1] - from_below[1] == pytest.approx(PLAY[1] * h.rig.head.tilt_scale, rel=1e-6)

        go(unit, -100, -150)
        go(unit, 100, 50)                      # from below again: the first angle again
        assert head.angles() == pytest.approx(from_below, abs=1e-12)

        # the camera sees it: the board's corners shift by the band seen through the lens (~4 px pan)
        below, above = detect(image_below, h.rig.board), detect(h.sim.renderer.render(*from_above), h.rig.board)
        common = np.intersect1d(below.ids, above.ids)
        shift = np.median(np.linalg.norm(above.pixels[np.searchsorted(above.ids, common)]
                                         - below.pixels[np.searchsorted(below.ids, common)], axis=1))
        expected = np.hypot(PLAY[0] * scale, PLAY[1] * h.rig.head.tilt_scale) * h.rig.camera.K[0, 0]
        assert shift == pytest.approx(expected, rel=0.15), (shift, expected)

        # a move retargeted the other way on the fly (it brakes, then reverses within one segment)
        unit.move_to(2000, 50)
        while head.steps()[0] < 400:
            time.sleep(0.002)
        go(unit, 0, 50)
        assert head.angles()[0] == pytest.approx((0 + PLAY[0] / 2) * scale, abs=1e-9)
        unit.move_to(-2000, 50)
        while head.steps()[0] > -400:
            time.sleep(0.002)
        go(unit, 0, 50)
        assert head.angles()[0] == pytest.approx((0 - PLAY[0] / 2) * scale, abs=1e-9)
    finally:
        unit.close()


def test_backlash_in_the_rig_is_checked():
    from drivers.sim.rig import rig_from_mapping
    from tests.drivers.conftest import rig_table
    for bad in ([1.0], [-1.0, 0.0], ["2", 0], True):
        table = rig_table("flir-ptu")
        table["head"]["backlash"] = bad
        with pytest.raises(ConfigError) as e:
            rig_from_mapping(table)
        assert e.value.key == "head.backlash"


class _SideCamera:
    """Records, at each capture, which side of its band each axis's output sits (-1 below, +1 above)."""

    def __init__(self, sim):
        self.sim, self.sides = sim, []

    def snapshot(self):
        head = self.sim.head
        self.sides.append(tuple(int(np.sign(round(ax.output() - ax.position(), 6))) for ax in (head.pan, head.tilt)))
        return np.zeros((960, 1280), np.uint8)


def test_the_calibration_run_comes_to_every_station_from_below(start_sim):
    from calibration.board import Detection
    from pantilt_service.core.runs.calibration_procedure import Plan, run_calibration
    h = start_sim("flir-ptu", "tcp", backlash=list(PLAY))
    unit = FlirPtuUnit(Transport(h.url, baudrate=h.rig.head.baudrate, timeout=1.0))
    unit.open()
    # stations that reverse both axes; the detector sees nothing, so the run ends after capturing them all
    plan = Plan([(0, 0), (-300, 0), (300, 0), (0, -200), (0, 200), (200, -200), (-200, 100)])
    try:
        for approach, expected in ((None, "mixed"), ((5, 5), "below")):
            camera = _SideCamera(h.sim)
            with pytest.raises(CalibrationError, match="never seen"):
                run_calibration(unit, camera, h.rig.board, plan, head_id="p", settle_s=0, approach_steps=approach,
                                detect=lambda image, board: Detection.empty())
            assert len(camera.sides) == len(plan.stations)
            if expected == "below":
                assert all(side == (-1, -1) for side in camera.sides), camera.sides
            else:                # straight: some stations are reached from above (the rule is what changes it)
                assert any(+1 in side for side in camera.sides), camera.sides
    finally:
        unit.close()
