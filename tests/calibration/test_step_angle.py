"""Step-to-angle per axis (paper 3.2) on synthetic pan-only and tilt-only stations."""

import numpy as np
import pytest

from calibration import pose, step_angle
from calibration.errors import CalibrationError
from calibration.synthetic import simulate_stations
from calibration.transforms import Rz, apply, invert
from drivers.sim.rig import load_rig
from tests.conftest import RIGS

NOISE = 0.2


@pytest.fixture(scope="module")
def truth():
    return load_rig(RIGS / "ptu-d46.toml")


def poses(model, stations):
    return np.array([pose.estimate_pose(s.detection, model.K, model.dist).T_cam_world for s in stations])


def axis_stations(rig, model, axis, values, other=0, seed=0):
    steps = [(v, other) if axis == "pan" else (other, v) for v in values]
    st = simulate_stations(model, rig.board, steps, noise_px=NOISE, rng=np.random.default_rng(seed))
    assert len(st) == len(steps)
    return st


def test_pan_and_tilt_scales_signs_and_axes(truth):
    m = truth.model()
    R_world_base = invert(m.T_base_world)[:3, :3]
    # Reference in the middle of the list: signs must come out right on both sides.
    pan_steps = [-600, -400, -200, 0, 200, 400, 600]
    st = axis_stations(truth, m, "pan", pan_steps)
    fit = step_angle.fit_axis([s.pan_steps for s in st], poses(m, st), ref=3, name="pan")
    # A board pose's orientation is only good to ~0.015 deg at 0.2 px (it trades against its
    # translation), so over +-30 deg the line fit gives ~3e-4 relative; 2e-3 is > 5 sigma.
    assert fit.scale == pytest.approx(m.pan_scale, rel=2e-3)
    assert abs(fit.scale - m.pan_scale) < 5 * fit.scale_std
    assert np.all(np.sign(fit.angles[[0, 1, 2]]) < 0) and np.all(fit.angles[[4, 5, 6]] > 0)
    assert fit.angles[3] == 0.0 and fit.offset == 0.0
    assert np.rad2deg(np.abs(fit.residuals)).max() < 0.1
    # The pan axis is the base's z axis, in world coordinates, through the base origin (d = 0).
    assert np.degrees(np.arccos(fit.axis_world @ (R_world_base @ [0, 0, 1]))) < 0.3
    origin_world = apply(invert(m.T_base_world), np.zeros(3))
    off = fit.point_world - origin_world
    assert np.linalg.norm(off - fit.axis_world * (off @ fit.axis_world)) < 0.02

    pan_ref = 300
    st = axis_stations(truth, m, "tilt", [0, -450, -300, -150, 150, 300, 450], other=pan_ref, seed=1)
    fit = step_angle.fit_axis([s.tilt_steps for s in st], poses(m, st), ref=0, name="tilt")
    assert fit.scale == pytest.approx(m.tilt_scale, rel=3e-3)
    assert abs(fit.scale - m.tilt_scale) < 5 * fit.scale_std
    tilt_axis_world = R_world_base @ Rz(pan_ref * m.pan_scale) @ [1, 0, 0]
    assert np.degrees(np.arccos(fit.axis_world @ tilt_axis_world)) < 0.3


def test_least_squares_beats_paper_average_on_signed_angles(truth):
    """Eq. 9's mean of theta_i / steps_i weights the small moves' noisy ratios heavily."""
    m = truth.model()
    errs_ls, errs_mean = [], []
    for seed in range(6):
        st = axis_stations(truth, m, "pan", [0, 20, 40, 200, 400, 600, -300], seed=10 + seed)
        fit = step_angle.fit_axis([s.pan_steps for s in st], poses(m, st), name="pan")
        ds = fit.steps[1:] - fit.steps[0]
        errs_ls.append(abs(fit.scale / m.pan_scale - 1))
        errs_mean.append(abs(np.mean(fit.angles[1:] / ds) / m.pan_scale - 1))
    assert np.mean(errs_ls) < np.mean(errs_mean)


def test_extended_axes_tilt_axis_is_offset(truth):
    """With d = 10 mm the tilt axis misses the pan axis; the fitted line shows it."""
    m = truth.model().copy(tilt_axis_offset=0.01, tilt_axis_skew=0.004)
    st = axis_stations(truth, m, "tilt", [0, -450, -300, -150, 150, 300, 450], seed=2)
    fit = step_angle.fit_axis([s.tilt_steps for s in st], poses(m, st), name="tilt")
    assert fit.scale == pytest.approx(m.tilt_scale, rel=3e-3)
    T_world_base = invert(m.T_base_world)
    u_world = T_world_base[:3, :3] @ [np.cos(0.004), 0, np.sin(0.004)]
    assert np.degrees(np.arccos(fit.axis_world @ u_world)) < 0.3
    p_world = apply(T_world_base, [0, 0.01, 0])
    off = fit.point_world - p_world
    # About 1-2 mm of axis position from 0.2 px at 2 m; 5 mm still separates d = 10 mm from 0.
    assert np.linalg.norm(off - u_world * (off @ u_world)) < 0.005


def test_degenerate_axis_data_fails_with_what_to_change(truth):
    m = truth.model()
    st = axis_stations(truth, m, "pan", [0, 10, 20, 30])
    with pytest.raises(CalibrationError, match="widen the pan range"):
        step_angle.fit_axis([s.pan_steps for s in st], poses(m, st), name="pan")
    st = axis_stations(truth, m, "tilt", [0, 300])
    with pytest.raises(CalibrationError, match="at least 3 stations.*tilt-only"):
        step_angle.fit_axis([s.tilt_steps for s in st], poses(m, st), name="tilt")
