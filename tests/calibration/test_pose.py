"""Intrinsics and per-station poses from synthetic detections of the example rig."""

import numpy as np
import pytest

from calibration import pose
from calibration.errors import CalibrationError
from calibration.board import Detection
from calibration.plan import plan_steps
from calibration.synthetic import simulate_stations
from calibration.transforms import invert, rotation_error_rad
from drivers.sim.rig import load_rig
from tests.conftest import RIGS

NOISE = 0.2


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIGS / "ptu-d46.toml")


@pytest.fixture(scope="module")
def data(rig):
    truth = rig.model()
    steps = plan_steps(np.radians([-35, 35]), np.radians([-22, 22]), 25, truth.pan_scale, truth.tilt_scale)
    st = simulate_stations(truth, rig.board, steps, noise_px=NOISE, rng=np.random.default_rng(1), min_corners=6)
    return truth, st


def test_intrinsics_recovered(data):
    truth, st = data
    K, dist, rms = pose.calibrate_intrinsics([s.detection for s in st], truth.image_size)
    # OpenCV's RMS is per point (both coordinates): about sqrt(2) * noise.
    assert rms == pytest.approx(np.sqrt(2) * NOISE, rel=0.15)
    # ~2500 corners at 0.2 px over a wide field: focal to ~0.2 %, principal point to ~2 px,
    # distortion to a few 1e-3 (loose bounds, several sigma of what the fit reports).
    assert abs(K[0, 0] / truth.K[0, 0] - 1) < 3e-3 and abs(K[1, 1] / truth.K[1, 1] - 1) < 3e-3
    assert np.allclose(K[:2, 2], truth.K[:2, 2], atol=3.0)
    assert np.allclose(dist[:2], truth.dist[:2], atol=0.01)
    assert dist.shape == (5,) and dist[4] == 0.0


def test_pose_per_station_matches_truth(data):
    truth, st = data
    for s in st:
        p = pose.estimate_pose(s.detection, truth.K, truth.dist)
        T_true = truth.T_cam_world(*truth.angles_from_steps(s.pan_steps, s.tilt_steps))
        # A (partial) board at 2 m and 0.2 px: orientation and position trade, ~0.1 deg and ~1 cm (x3).
        c = invert(p.T_cam_world)[:3, 3]
        c_true = invert(T_true)[:3, 3]
        assert np.linalg.norm(c - c_true) < 0.03, (s.pan_steps, s.tilt_steps, p.n)
        assert np.degrees(rotation_error_rad(p.T_cam_world[:3, :3], T_true[:3, :3])) < 0.4
        assert p.rms_px < 3 * NOISE
        assert p.alt_rms_px >= p.rms_px


def test_face_on_small_board_is_flagged_ambiguous(rig):
    """A few corners seen nearly face-on: both IPPE solutions fit, and pose says so."""
    truth = rig.model()
    K = truth.K
    obj = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0], [0.05, 0.05, 0], [0.1, 0.05, 0]], float)
    # Board 20 m away, almost perpendicular: the two planar solutions are a mirror pair.
    R = np.eye(3)
    t = np.array([0.0, 0.0, 20.0])
    P = obj @ R.T + t
    px = (P[:, :2] / P[:, 2:]) * K[0, 0] + K[:2, 2] + np.random.default_rng(3).normal(scale=0.2, size=(6, 2))
    p = pose.estimate_pose(Detection(ids=np.arange(6), object_points=obj, pixels=px), K, np.zeros(5))
    assert p.ambiguous


def test_too_few_corners_is_an_error(rig):
    truth = rig.model()
    det = Detection(ids=np.arange(3), object_points=np.zeros((3, 3)), pixels=np.zeros((3, 2)))
    with pytest.raises(CalibrationError, match="at least"):
        pose.estimate_pose(det, truth.K, truth.dist)
    with pytest.raises(CalibrationError, match="intrinsics need 3"):
        pose.calibrate_intrinsics([det] * 5, truth.image_size)


def test_tangential_distortion_kept_only_when_measurable(rig, data):
    truth, st = data
    K, dist, rms, info = pose.calibrate_intrinsics([s.detection for s in st], truth.image_size, return_info=True)
    assert info["fix_tangential"] and info["fix_k3"] and np.all(dist[2:] == 0.0)
    assert info["std"]["cx"] > 0
    decentred = truth.copy(dist=np.array([-0.08, 0.03, 2e-3, -1.5e-3, 0.0]))
    steps = [(s.pan_steps, s.tilt_steps) for s in st]
    st2 = simulate_stations(decentred, rig.board, steps, noise_px=NOISE, rng=np.random.default_rng(4), min_corners=6)
    K, dist, rms, info = pose.calibrate_intrinsics([s.detection for s in st2], truth.image_size, return_info=True)
    assert not info["fix_tangential"]
    assert np.allclose(dist[2:4], [2e-3, -1.5e-3], atol=4 * max(info["std"]["p1"], info["std"]["p2"]) + 1e-4)
