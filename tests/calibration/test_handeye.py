"""T8 by the paper's Tsai-Lenz (eq. 13-22), against OpenCV and the truth; T6 from all stations."""

import cv2
import numpy as np
import pytest

from calibration import handeye, pose
from calibration.errors import CalibrationError
from calibration.plan import plan_steps
from calibration.synthetic import simulate_stations
from calibration.transforms import T_from_R_t, rotation_error_rad
from drivers.sim.rig import load_rig
from tests.conftest import RIGS

NOISE = 0.2
#: OpenCV 5.1's Tsai silently drops every pair that turns by less than about 0.3 rad (found
#: by matching its output exactly; it logs "Not enough informative motions" when none are left).
OPENCV_TSAI_MIN_PAIR_RAD = 0.3


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIGS / "ptu-d46.toml")


def station_data(rig, model, pan_deg, tilt_deg, n=25, seed=0):
    steps = plan_steps(np.radians([-pan_deg, pan_deg]), np.radians([-tilt_deg, tilt_deg]), n,
                       model.pan_scale, model.tilt_scale)
    st = simulate_stations(model, rig.board, steps, noise_px=NOISE, rng=np.random.default_rng(seed), min_corners=8)
    T1 = np.array([pose.estimate_pose(s.detection, model.K, model.dist).T_cam_world for s in st])
    pan, tilt = model.angles_from_steps([s.pan_steps for s in st], [s.tilt_steps for s in st])
    return T1, model.T_base_tilt(pan, tilt), pan, tilt


def opencv_tsai(T9, T1):
    # OpenCV's names: gripper = tilt frame, base = base, target = world, cam = cam.
    R, t = cv2.calibrateHandEye(list(T9[:, :3, :3]), list(T9[:, :3, 3].reshape(-1, 3, 1)),
                                list(T1[:, :3, :3]), list(T1[:, :3, 3].reshape(-1, 3, 1)),
                                method=cv2.CALIB_HAND_EYE_TSAI)
    return T_from_R_t(R, t.ravel())   # cam2gripper = T_tilt_cam


def test_exact_data_is_solved_exactly(rig):
    m = rig.model()
    pan = np.radians([0, 20, -15, 0, 0, 10, -25])
    tilt = np.radians([0, 0, 0, 12, -10, 8, -6])
    T9 = m.T_base_tilt(pan, tilt)
    T1 = m.T_cam_world(pan, tilt)
    he = handeye.hand_eye(T1, T9)
    assert np.allclose(he.T_tilt_cam, m.T_tilt_cam, atol=1e-9)
    assert np.allclose(opencv_tsai(T9, T1), m.T_tilt_cam, atol=1e-9)
    T6, each, spread = handeye.T_base_world_from_stations(T9, he.T_tilt_cam, T1)
    assert np.allclose(T6, m.T_base_world, atol=1e-9) and spread.max() < 1e-9


def test_paper_method_is_opencv_tsai_on_the_same_pairs(rig):
    m = rig.model()
    T1, T9, _, _ = station_data(rig, m, 35, 22)
    X_cv = opencv_tsai(T9, T1)
    he = handeye.hand_eye(T1, T9, min_pair_angle=OPENCV_TSAI_MIN_PAIR_RAD)
    # Same pairs, same equations: equal to rounding.
    assert np.degrees(rotation_error_rad(he.T_tilt_cam[:3, :3], X_cv[:3, :3])) < 1e-8
    assert np.allclose(he.T_tilt_cam[:3, 3], X_cv[:3, 3], atol=1e-9)
    # Our default keeps every pair that turns by 0.5 deg or more: close to OpenCV's answer too.
    he_all = handeye.hand_eye(T1, T9)
    assert len(he_all.pairs) > len(he.pairs)
    assert np.degrees(rotation_error_rad(he_all.T_tilt_cam[:3, :3], X_cv[:3, :3])) < 0.1
    assert np.linalg.norm(he_all.T_tilt_cam[:3, 3] - X_cv[:3, 3]) < 0.003


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_T8_and_T6_against_truth(rig, seed):
    m = rig.model()
    T1, T9, _, _ = station_data(rig, m, 35, 22, seed=seed)
    he = handeye.hand_eye(T1, T9)
    # Per-station pose errors are ~0.1 deg / ~1 cm (they trade); over ~300 pairs T8 lands at a few
    # 0.01 deg and ~1-2 mm (measured over seeds); the bounds are ~3x that.
    assert np.degrees(rotation_error_rad(he.T_tilt_cam[:3, :3], m.T_tilt_cam[:3, :3])) < 0.2
    assert np.linalg.norm(he.T_tilt_cam[:3, 3] - m.T_tilt_cam[:3, 3]) < 0.006
    assert he.axis_spread > 0.3
    T6, each, spread = handeye.T_base_world_from_stations(T9, he.T_tilt_cam, T1)
    assert np.degrees(rotation_error_rad(T6[:3, :3], m.T_base_world[:3, :3])) < 0.2
    assert np.linalg.norm(T6[:3, 3] - m.T_base_world[:3, 3]) < 0.02
    assert each.shape == (len(T1), 4, 4) and spread.shape == (len(T1), 2)


def test_degenerate_motion_fails_saying_what_is_missing(rig):
    m = rig.model()
    pan = np.radians([0, 10, 20, -10, -20])
    # Pan only.
    with pytest.raises(CalibrationError, match="tilt spans only 0.00 deg.*widen the tilt range"):
        handeye.check_motion(pan, np.zeros(5))
    T9 = m.T_base_tilt(pan, np.zeros(5))
    with pytest.raises(CalibrationError, match="two different axes.*both pan and tilt"):
        handeye.hand_eye(m.T_cam_world(pan, np.zeros(5)), T9)
    # Too small a range.
    with pytest.raises(CalibrationError, match="pan spans only 1.00 deg"):
        handeye.check_motion(np.radians([0, 0.5, 1.0, 0.2]), np.radians([0, 5, -5, 3]))
    # Too few stations.
    with pytest.raises(CalibrationError, match="at least 3 stations"):
        handeye.check_motion(np.radians([0, 10]), np.radians([0, 10]))
    with pytest.raises(CalibrationError, match="at least 2 station pairs"):
        handeye.hand_eye(m.T_cam_world(np.zeros(3), np.zeros(3)), m.T_base_tilt(np.zeros(3), np.zeros(3)))
