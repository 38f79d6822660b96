"""The motion guard's pure functions (pantilt_service.core.guard): limits, stopping distances, the soft-limit rule."""

from __future__ import annotations

import math

import pytest

from drivers.errors import LimitError
from drivers.unit import Limits, Resolution
from pantilt_service.config import SoftLimits
from pantilt_service.core import guard

UNIT = Limits((-3000, 3000), (-900, 600))
RES = Resolution(math.radians(0.05), math.radians(0.05))   # 0.05 deg per step


def test_narrow_limits_intersects_every_spelling_of_soft_limits():
    want = Limits((-1000, 3000), (-900, 200))
    for soft in (SoftLimits(pan_steps=(-1000, 5000), tilt_steps=(-2000, 200)),
                 Limits((-1000, 5000), (-2000, 200)), ((-1000, 5000), (-2000, 200))):
        assert guard.narrow_limits(UNIT, soft) == want
    assert guard.narrow_limits(UNIT, None) == UNIT
    assert guard.narrow_limits(UNIT, SoftLimits(pan_steps=None, tilt_steps=(0, 100))) == Limits((-3000, 3000), (0, 100))


def test_a_calibration_run_keeps_to_the_intersection_not_to_wider_soft_limits():
    """calibration_run used to *replace* the unit's limits by the soft ones: wider soft limits widened them."""
    from pantilt_service.core.runs.calibration_procedure import effective_limits
    wide_pan = SoftLimits(pan_steps=(-5000, 5000), tilt_steps=(-100, 100))
    assert effective_limits(UNIT, wide_pan) == Limits((-3000, 3000), (-100, 100))


def test_check_target_names_the_axis_and_the_limits():
    guard.check_target(UNIT, 3000, None)
    guard.check_target(None, 10 ** 9, 10 ** 9)       # nothing known yet: nothing to refuse
    with pytest.raises(LimitError, match=r"tilt target 601 steps is outside the tilt limits \[-900, 600\]") as e:
        guard.check_target(UNIT, 0, 601)
    assert (e.value.axis, e.value.requested, tuple(e.value.limits)) == ("tilt", 601, (-900, 600))


def test_stop_distance_is_lag_plus_braking():
    res = math.radians(0.05)
    decel_steps = guard.STOP_DECEL_RAD_S2 / res          # 2000 steps/s^2 at 100 deg/s^2
    d = guard.stop_distance(400.0, 0.2, res)
    assert d == pytest.approx(400 * 0.2 + 400 ** 2 / (2 * decel_steps))
    assert guard.stop_distance(-400.0, 0.2, res) == d                 # a magnitude
    assert guard.stop_distance(400.0, 0.2, None) == pytest.approx(2 * 400 * 0.2)   # no resolution: a second lag
    assert guard.stop_distance(0.0, 0.2, res) == 0.0


def test_limit_ahead_only_in_the_direction_of_travel():
    lag = 0.2
    need = guard.stop_distance(400 * guard.SPEED_MARGIN, lag, RES.pan)
    assert guard.limit_ahead(UNIT, RES, "pan", 400, 3000 - need - 1, lag) is None
    assert guard.limit_ahead(UNIT, RES, "pan", 400, 3000 - need + 1, lag) == (3000, pytest.approx(need))
    assert guard.limit_ahead(UNIT, RES, "pan", -400, 3000 - need + 1, lag) is None      # turning away
    assert guard.limit_ahead(UNIT, RES, "tilt", -400, -900 + need - 1, lag) == (-900, pytest.approx(need))
    assert guard.limit_ahead(UNIT, RES, "pan", 0, 3000, lag) is None
    # the speed seen between polls counts when it is higher than the one asked for
    fast = guard.stop_distance(2000, lag, RES.pan)
    assert guard.limit_ahead(UNIT, RES, "pan", 400, 3000 - fast + 1, lag, seen_speed=2000) is not None


def test_a_full_turn_has_no_limit_to_run_into():
    turn = Limits((0, 7199), (-900, 600))            # 7200 x 0.05 deg = 360 deg
    assert guard.limit_ahead(turn, RES, "pan", 1000, 7199, 0.2) is None
    assert guard.limit_ahead(turn, RES, "tilt", 1000, 599, 0.2) is not None


def test_check_velocity_refuses_a_move_into_the_limit_it_is_at():
    guard.check_velocity(UNIT, RES, -400, 0, 3000, 0, 0.2)          # away from it: fine
    with pytest.raises(LimitError, match="points into the upper pan limit 3000") as e:
        guard.check_velocity(UNIT, RES, 400, 0, 2990, 0, 0.2)
    assert e.value.axis == "pan"


def test_axes_to_stop_says_which_axis():
    assert guard.axes_to_stop(UNIT, RES, (400, 400), (0, 595), (0, 0), 0.2) == (False, True)
    assert guard.axes_to_stop(UNIT, RES, (400, -400), (2999, -899), (0, 0), 0.2) == (True, True)
    assert guard.axes_to_stop(UNIT, RES, (0, 0), (3000, 600), (0, 0), 0.2) == (False, False)


# -- finishing a position move from below (backlash, issue 22) ------------------------------------

def test_a_move_that_would_arrive_from_above_turns_back_below_its_target_first():
    plan = guard.approach_waypoint((500, 100), (200, 300), (6, 4), UNIT)
    assert plan.via == (194, 300)          # pan comes down past 200, tilt already rises by 200
    assert plan.short == (0, 0) and plan.rising == (True, True) and plan.note is None


def test_a_move_rising_by_the_whole_approach_goes_straight_and_a_shorter_rise_does_not():
    assert guard.approach_waypoint((100, 100), (106, 104), (6, 4), UNIT).via is None
    assert guard.approach_waypoint((100, 100), (105, 104), (6, 4), UNIT).via == (99, 104)
    # an axis known to rest having come up needs no turn-back for any rise, nor for staying
    assert guard.approach_waypoint((100, 100), (101, 100), (6, 4), UNIT, rising=(True, True)).via is None
    # staying where it is, direction unknown: the gears may sit either way
    assert guard.approach_waypoint((100, 100), (100, 100), (6, 4), UNIT).via == (94, 96)


def test_an_unknown_position_turns_back_on_every_axis_and_an_omitted_axis_stays():
    assert guard.approach_waypoint(None, (0, None), (6, 4), UNIT).via == (-6, None)
    assert guard.approach_waypoint((0, 0), (-50, 10), (0, 4), UNIT).via is None   # 0: that axis straight
    assert guard.approach_waypoint((0, 0), (-50, 10), None, UNIT).via is None


def test_near_the_lower_limit_the_approach_is_cut_there_and_says_so():
    plan = guard.approach_waypoint((0, 0), (-2997, -898), (6, 4), UNIT)
    assert plan.via == (-3000, -900)                 # never below the lower limits
    assert plan.short == (3, 2) and plan.rising == (False, False)
    assert "pan target is within 6 steps of its lower limit" in plan.note
    assert "tilt" in plan.note and plan.as_dict()["short_steps"] == [3, 2]
    at_limit = guard.approach_waypoint((0, 0), (-3000, 0), (6, 0), UNIT)
    assert at_limit.via is None and at_limit.short == (6, 0) and "backlash may remain" in at_limit.as_dict()["note"]


def test_the_seen_speed_is_taken_over_a_baseline_so_one_late_stamp_cant_double_it():
    """Reads every 50 ms of an axis at 1000 steps/s; the read before the newest was stamped 25 ms late (its
    thread waited for a CPU after the reply). Over the last two reads that is 2x the speed, and 4x the
    braking distance the guard stops for: a velocity move on a loaded host stopped a third of the way."""
    history = [(0.05 * k, 50 * k, 0) for k in range(6)]
    late = list(history)
    t, p, q = late[-2]
    late[-2] = (t + 0.025, p, q)
    two_reads = (late[-1][1] - late[-2][1]) / (late[-1][0] - late[-2][0])
    assert two_reads == pytest.approx(2000.0)          # what the guard braked for before
    assert guard.seen_speed(history, 0.1) == pytest.approx((1000.0, 0.0))
    assert guard.seen_speed(late, 0.1) == pytest.approx((1000.0, 0.0))
    assert guard.seen_speed(history[:1], 0.1) == (0.0, 0.0)
    assert guard.seen_speed([(0.0, 0, 0), (0.0005, 9, 9)], 0.1) == (0.0, 0.0)   # no time between: no speed
