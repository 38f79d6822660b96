"""calibration.pursuit: the steps a detection asks for, the filter of them, the pursuit command."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.pursuit import AxisFilter, pursuit_rate, required_steps, steps_at
from calibration.sight import center_target
from drivers.sim.rig import load_rig
from tests.conftest import RIGS


@pytest.fixture(scope="module")
def model():
    return load_rig(RIGS / "ptu-d46.toml").model()


@pytest.mark.parametrize("depth", [np.inf, 3.0])
def test_required_steps_put_what_was_seen_on_the_hold_pixel(model, depth):
    seen_at = (412.0, -130.0)                      # the head when the frame was exposed
    pixel = np.array([900.0, 300.0])
    hold = np.array([500.0, 600.0])
    X = center_target(model, pixel, *seen_at, depth=1e6 if np.isinf(depth) else depth)
    pan, tilt = required_steps(model, pixel, seen_at, hold, depth_m=depth)
    assert np.linalg.norm(model.project_steps(X[None], pan, tilt)[0] - hold) < 1e-3
    # the head's own motion is taken out: the same target seen from elsewhere asks for the same steps
    elsewhere = (300.0, -50.0)
    px2 = model.project_steps(X[None], *elsewhere)[0]
    assert np.allclose(required_steps(model, px2, elsewhere, hold, depth_m=depth), (pan, tilt), atol=0.01)


def test_steps_at_interpolates_the_polls_and_extrapolates_one_interval_at_most():
    t, p, q = [0.0, 0.05, 0.10], [0.0, 10.0, 20.0], [5.0, 5.0, 4.0]
    assert steps_at(t, p, q, 0.075) == pytest.approx((15.0, 4.5))
    assert steps_at(t, p, q, 0.12) == pytest.approx((24.0, 3.6))     # the last rate, 20 ms on
    assert steps_at(t, p, q, 1.0) == pytest.approx((30.0, 3.0))      # held after one interval
    assert steps_at(t, p, q, -1.0) == (0.0, 5.0)


@pytest.mark.parametrize("order", [2, 3])
def test_the_filter_finds_a_steady_rate_through_noise(order):
    rng = np.random.default_rng(5)
    f = AxisFilter(noise_sigma=50.0 if order == 2 else 500.0, meas_sigma=0.5, order=order)
    for i in range(100):
        t = i / 25
        f.update(t, 100.0 + 400.0 * t + rng.normal(0, 0.5))
    x, v = f.state_at(4.0 + 0.09)              # predicted over the latency
    assert v == pytest.approx(400.0, rel=0.02)
    assert x == pytest.approx(100.0 + 400.0 * 4.09, abs=3.0)


def test_a_constant_acceleration_filter_lags_a_turning_target_less():
    lag = {}
    for order, noise in ((2, 100.0), (3, 1000.0)):
        f = AxisFilter(noise_sigma=noise, meas_sigma=0.3, order=order)
        errs = []
        for i in range(100):
            t = i / 25
            f.update(t, 300.0 * np.sin(1.5 * t))
            if i > 25:
                errs.append(f.state_at(t + 0.09)[0] - 300.0 * np.sin(1.5 * (t + 0.09)))
        lag[order] = float(np.sqrt(np.mean(np.square(errs))))
    assert lag[3] < 0.5 * lag[2], lag


def test_an_old_detection_changes_nothing_and_an_empty_filter_says_so():
    f = AxisFilter(noise_sigma=10.0, meas_sigma=1.0)
    with pytest.raises(ValueError, match="no measurement"):
        f.state_at(0.0)
    f.update(1.0, 10.0)
    f.update(1.1, 11.0)
    before = f.state_at(1.2)
    f.update(0.5, 500.0)                        # arrived late: older than what the filter has
    assert f.state_at(1.2) == before
    with pytest.raises(ValueError, match="order"):
        AxisFilter(noise_sigma=1.0, meas_sigma=1.0, order=4).update(0.0, 0.0)


def test_pursuit_feeds_the_rate_forward_and_bounds_the_correction():
    assert pursuit_rate(100.0, 50.0, 100.0, gain=8, max_rate=3000, max_correction=200) == 50.0
    assert pursuit_rate(110.0, 50.0, 100.0, gain=8, max_rate=3000, max_correction=200) == 130.0
    assert pursuit_rate(1000.0, 50.0, 0.0, gain=8, max_rate=3000, max_correction=200) == 250.0
    assert pursuit_rate(1e6, 2900.0, 0.0, gain=8, max_rate=3000, max_correction=200) == 3000.0
    assert pursuit_rate(-1e6, -2900.0, 0.0, gain=8, max_rate=3000, max_correction=200) == -3000.0
