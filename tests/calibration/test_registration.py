"""Registration: T_base_world alone re-estimated for a moved head, from synthetic stations.

The truth is the example rig's model with its base moved (turned and shifted in the world); the
stations are the board's corners projected through that truth with pixel noise
(calibration/synthetic.py). The registration sees the old calibration (the rig before the move)
and the stations only.
"""

import json

import numpy as np
import pytest

from calibration.errors import CalibrationError, ConfigError
from calibration.registration import (T6_NAMES, check_station_count, plan_registration, register,
                                      registered_result)
from calibration.result import jsonable, model_from_result, result_from_model, validate_result
from calibration.synthetic import simulate_stations
from calibration.transforms import T_from_R_t, invert, matrix_from_rotvec, rotvec_t_from_T
from tests.small_rigs import small_rig


@pytest.fixture(scope="module")
def rig():
    return small_rig()


def moved(model, rotvec_deg=(1.5, -2.0, 4.0), shift_m=(0.12, -0.05, 0.08)):
    """The model with its base turned and shifted in the world (T6 <- T6 @ inv(motion of the base))."""
    motion = T_from_R_t(matrix_from_rotvec(np.radians(rotvec_deg)), np.array(shift_m))
    return model.copy(T_base_world=model.T_base_world @ invert(motion))


def stations_for(truth, board, old, n=4, noise=0.2, seed=3, limits=None):
    """Stations a run would take: the first at (0, 0), the rest planned from its provisional T6."""
    rng = np.random.default_rng(seed)
    first = simulate_stations(truth, board, [(0, 0)], noise_px=noise, rng=rng, min_corners=0)
    provisional = register(old, first, min_stations=1).model
    steps = plan_registration(provisional, board, n - 1, **(limits or {}))
    return first + simulate_stations(truth, board, steps, noise_px=noise, rng=rng, min_corners=0)


def pose_error(Ta, Tb):
    ra, ta = rotvec_t_from_T(Ta @ invert(Tb))
    return np.degrees(np.linalg.norm(ra)), np.linalg.norm(invert(Ta)[:3, 3] - invert(Tb)[:3, 3])


def test_recovers_the_moved_base_within_its_noise_and_keeps_everything_else(rig):
    old = rig.model()
    truth = moved(old)
    limits = {"pan_limits": rig.head.pan_limits, "tilt_limits": rig.head.tilt_limits}
    st = stations_for(truth, rig.board, old, n=4, limits=limits)
    assert len(st) == 4
    reg = register(old, st)
    # the old T6 is far off: the start must come from the stations, not from it
    assert reg.moved_deg > 3 and reg.moved_m > 0.1
    # within noise: each of the six numbers within 4 of its own sigma
    r_hat, t_hat = rotvec_t_from_T(reg.T_base_world)
    r_true, t_true = rotvec_t_from_T(truth.T_base_world)
    z = (np.concatenate([r_hat - r_true, t_hat - t_true])) / np.sqrt(np.diag(reg.covariance))
    assert np.all(np.abs(z) < 4), z
    deg, m = pose_error(reg.T_base_world, truth.T_base_world)
    assert deg < 0.05 and m < 0.005, (deg, m)
    assert 0.15 < reg.rms_px < 0.45   # sqrt(2) * 0.2 px of noise
    # nothing else of the model changed
    for k in ("K", "dist", "T_tilt_cam"):
        assert np.array_equal(getattr(reg.model, k), getattr(old, k))
    for k in ("pan_scale", "tilt_scale", "pan_offset", "tilt_offset", "tilt_axis_offset", "tilt_axis_skew"):
        assert getattr(reg.model, k) == getattr(old, k)


def test_the_reported_covariance_matches_the_scatter_over_seeds(rig):
    old = rig.model()
    truth = moved(old, (0.5, 1.0, -2.0), (0.05, 0.02, -0.03))
    st0 = stations_for(truth, rig.board, old, n=3, seed=0)
    steps = [(s.pan_steps, s.tilt_steps) for s in st0]
    z2 = []
    for seed in range(40):
        st = simulate_stations(truth, rig.board, steps, noise_px=0.3, rng=np.random.default_rng(100 + seed))
        reg = register(old, st)
        r, t = rotvec_t_from_T(reg.T_base_world)
        rt, tt = rotvec_t_from_T(truth.T_base_world)
        e = np.concatenate([r - rt, t - tt])
        z2.append(float(e @ np.linalg.solve(reg.covariance, e)))
    # chi-square with 6 dof: mean 6; 40 draws give a standard error of about 0.55
    assert 4.3 < np.mean(z2) < 8.0, np.mean(z2)


def test_refuses_too_few_stations_or_corners_naming_why(rig):
    old = rig.model()
    truth = moved(old)
    st = simulate_stations(truth, rig.board, [(0, 0)], noise_px=0.2, rng=np.random.default_rng(1))
    with pytest.raises(CalibrationError, match="at least 2 stations.*got 1 of 1"):
        register(old, st)
    # a station looking away from the board: no corners
    away = simulate_stations(truth, rig.board, [(0, 0), (rig.head.pan_limits[1], 0)], noise_px=0.2,
                             rng=np.random.default_rng(1))
    with pytest.raises(CalibrationError, match="station 1: 0 board corners seen, fewer than 8"):
        register(old, away)
    with pytest.raises(CalibrationError, match="no stations given"):
        register(old, [])
    with pytest.raises(ConfigError, match="3 to 6 stations"):
        check_station_count(2)
    with pytest.raises(ConfigError, match="3 to 6 stations"):
        check_station_count(True)
    assert check_station_count(None) == 4 and check_station_count(6) == 6


def test_the_registered_result_is_the_old_one_with_the_new_base_and_its_carried_uncertainty(rig):
    old = rig.model()
    truth = moved(old)
    n_names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "pan_scale", "tilt_scale",
               "T8_r0", "T8_r1", "T8_r2", "T8_t0", "T8_t1", "T8_t2") + T6_NAMES
    sig = np.array([0.5, 0.5, 0.4, 0.4, 1e-3, 2e-3, 1e-4, 1e-4, 1e-7, 1e-7, 2e-4, 2e-4, 2e-4, 5e-4, 5e-4, 5e-4,
                    3e-4, 3e-4, 3e-4, 1e-3, 1e-3, 1e-3])
    result = jsonable(result_from_model(old, head="ptu1", rms_px=0.12, stations=40,
                                        covariance={"parameters": list(n_names), "matrix": np.diag(sig ** 2).tolist()},
                                        uncertainty={"pan_scale": 1e-7, "T_base_world_t": [1e-3] * 3,
                                                     "T_base_world_rotvec": [3e-4] * 3}))
    reg = register(old, stations_for(truth, rig.board, old))
    new = json.loads(json.dumps(registered_result(result, reg, registered_from="c-7")))
    validate_result(new)
    assert new["registered_from"] == "c-7"
    m = model_from_result(new)
    assert np.allclose(m.T_base_world, reg.T_base_world)
    for k in ("K", "dist", "pan", "tilt", "T_tilt_cam", "image_size", "rms_px", "stations", "head"):
        assert new[k] == result[k], k
    assert new["registration"]["corners"] == reg.corners and new["registration"]["stations"] == [0, 1, 2, 3]
    cov = np.array(new["covariance"]["matrix"])
    i6 = [n_names.index(n) for n in T6_NAMES]
    c66 = cov[np.ix_(i6, i6)]
    # the lens's and chain's errors carried in: larger than the registration's own, symmetric, positive
    assert np.all(np.diag(c66) > np.diag(reg.covariance))
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    # the other parameters' block is the calibration's own
    io = [i for i in range(len(n_names)) if i not in i6]
    assert np.allclose(cov[np.ix_(io, io)], np.diag(sig[io] ** 2))
    assert new["uncertainty"]["T_base_world_t"] == pytest.approx(np.sqrt(np.diag(c66)[3:]).tolist())
    assert new["uncertainty"]["pan_scale"] == 1e-7
    # without a covariance the result is still made, with the registration's own
    bare = registered_result({k: v for k, v in result.items() if k not in ("covariance", "uncertainty")}, reg)
    assert "covariance" not in bare and "registered_from" not in bare
