"""Seeded round trips of the geometric model, and agreement with OpenCV."""

import cv2
import numpy as np
import pytest

from calibration import model as m
from calibration import transforms as tf

rng = np.random.default_rng(20261213)


def random_T(rng):
    return tf.T_from_rotvec_t(rng.normal(size=3), rng.normal(size=3))


def test_invert_round_trip():
    for _ in range(20):
        T = random_T(rng)
        assert np.allclose(tf.invert(T) @ T, np.eye(4), atol=1e-12)


def test_rotvec_round_trip():
    for _ in range(50):
        rv = rng.normal(size=3)
        rv *= min(1.0, 3.0 / np.linalg.norm(rv))
        assert np.allclose(tf.rotvec_from_matrix(tf.matrix_from_rotvec(rv)), rv, atol=1e-10)
        R = tf.matrix_from_rotvec(rv)
        assert np.allclose(cv2.Rodrigues(rv)[0], R, atol=1e-12)


def test_rodrigues_formula_matches_scipy():
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    for angle in (0.0, 0.3, -1.2, 3.0):
        assert np.allclose(tf.matrix_about_axis(axis, angle), tf.matrix_from_rotvec(axis * angle), atol=1e-12)
        assert np.isclose(tf.angle_of_rotation(tf.matrix_about_axis(axis, angle)), abs(angle), atol=1e-9)


def test_skew_is_cross_product():
    a, b = rng.normal(size=3), rng.normal(size=3)
    assert np.allclose(tf.skew(a) @ b, np.cross(a, b))


def test_steps_round_trip():
    steps = rng.integers(-3090, 3090, 100)
    ang = m.angle_from_steps(steps, 8.976e-4, 0.01)
    assert np.allclose(m.steps_from_angle(ang, 8.976e-4, 0.01), steps)


def test_T_base_tilt_is_paper_chain_when_axes_ideal():
    pan, tilt = 0.4, -0.2
    T = m.T_base_tilt(pan, tilt)
    assert np.allclose(T[:3, :3], tf.Rz(pan) @ tf.Rx(tilt))
    assert np.allclose(T[:3, 3], 0)


def test_extended_tilt_axis_keeps_the_axis_fixed():
    d, s = 0.01, 0.003
    T = m.T_pan_tilt(0.7, d, s)
    point_on_axis = np.array([0.0, d, 0.0]) + 0.2 * m.tilt_axis(s)
    assert np.allclose(tf.apply(T, point_on_axis), point_on_axis)
    assert np.allclose(m.T_pan_tilt(0.0, d, s), np.eye(4))


def test_project_matches_opencv():
    K = np.array([[1100.0, 0, 645], [0, 1090.0, 478], [0, 0, 1]])
    dist = np.array([-0.08, 0.03, 0.001, -0.0005, 0.002])
    P = rng.uniform([-1, -1, 2], [1, 1, 4], size=(50, 3))
    ours = m.project_cam(P, K, dist)
    cv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, dist)
    assert np.allclose(ours, cv.reshape(-1, 2), atol=1e-9)


def test_ray_from_pixel_round_trip():
    K = np.array([[1100.0, 0, 645], [0, 1100.0, 478], [0, 0, 1]])
    dist = np.array([-0.08, 0.03, 0.0, 0.0, 0.0])
    P = rng.uniform([-0.8, -0.6, 2], [0.8, 0.6, 4], size=(40, 3))
    px = m.project_cam(P, K, dist)
    rays = m.ray_cam_from_pixel(px, K, dist)
    assert np.allclose(rays, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-9)


def test_head_model_projection_closes_the_loop():
    from drivers.sim.rig import load_rig
    from tests.conftest import RIGS
    model = load_rig(RIGS / "ptu-d46.toml").model()
    model = model.copy(tilt_axis_offset=0.01, tilt_axis_skew=0.002)
    P = np.array([[0.7, 0.5, 0.0], [0.3, 0.2, 0.0]])
    pan, tilt = 0.05, -0.03
    px = model.project(P, pan, tilt)
    origin, dirs = model.ray_world(px, pan, tilt)
    # the world points lie on the rays through their pixels
    v = P - origin
    cross = np.cross(v, dirs)
    assert np.allclose(np.linalg.norm(cross, axis=1), 0, atol=1e-9)
    # T6 = T5 T4 T8 T1 (the paper's closed loop)
    T1 = model.T_cam_world(pan, tilt)
    assert np.allclose(model.T_base_tilt(pan, tilt) @ model.T_tilt_cam @ T1, model.T_base_world)


def test_mean_rotation_of_noisy_copies():
    # Its own generator: the module's depends on which tests ran before on this worker. The mean of 200
    # copies with 0.01 rad noise per axis is off by ~0.07 deg (0.04 deg per axis); 0.1 deg failed ~12% of seeds.
    local = np.random.default_rng(11)
    R = tf.matrix_from_rotvec([0.3, -0.2, 1.0])
    Rs = np.stack([R @ tf.matrix_from_rotvec(local.normal(scale=0.01, size=3)) for _ in range(200)])
    assert np.degrees(tf.rotation_error_rad(tf.mean_rotation(Rs), R)) < 0.2


def test_distortion_limit_is_where_the_radial_mapping_turns_back():
    # k2 = k3 = 0: d r_d / d r = 1 + 3 k1 r^2 = 0 at r = sqrt(-1 / (3 k1))
    assert m.distortion_limit([-0.1, 0, 0, 0, 0]) == pytest.approx(np.sqrt(1 / 0.3), rel=1e-9)
    assert m.distortion_limit([0, 0, 0, 0, 0]) == np.inf
    assert m.distortion_limit([0.05, 0.01, 0, 0, 0]) == np.inf        # pincushion: always increasing
    for d in ([-0.0791, 0.0007, 0, 0, 0], [-0.2, 0.05, 0, 0, -0.01]):
        r = m.distortion_limit(d)
        rr = np.linspace(0, r, 2001)
        assert np.all(np.diff(m.distorted_radius(rr, d)) > 0)
        assert m.distorted_radius(r * 1.05, d) < m.distorted_radius(r, d)


def test_head_model_projection_refuses_points_the_distortion_folds_back():
    """A point ~74 deg off axis lands inside the image through k1 < 0's polynomial (r_d(3.5) = 0.48 for the
    benchmark rig that made the pointing RMS 200 px): the lens doesn't show it there, so no pixel."""
    from drivers.sim.rig import load_rig
    from tests.conftest import RIGS
    model = load_rig(RIGS / "ptu-d46.toml").model()
    model = model.copy(dist=np.array([-0.0791, 0.0007, 0.0, 0.0, 0.0]))
    T = model.T_cam_world(0.0, 0.0)
    P_cam = np.array([[3.5 * 0.6, 3.5 * 0.8, 1.0], [0.3, 0.2, 1.0]])
    P_world = (P_cam - T[:3, 3]) @ T[:3, :3]        # inverse of P_cam = R P_world + t
    folded = m.project_cam(P_cam[0], model.K, model.dist)
    assert np.all((folded > 0) & (folded < model.image_size))   # the bare polynomial puts it in the image
    px = model.project(P_world, 0.0, 0.0)
    assert np.all(np.isnan(px[0])) and np.allclose(px[1], m.project_cam(P_cam[1], model.K, model.dist))
