"""Verification of the active calibration on rendered simulator images (spec section 8).

The stations are rendered by the simulator's camera at the head's truth (drivers/sim), disturbed
with ``Simulator.disturb`` as a knock or wear would, and detected by calibration/board.py; the
verification sees only the commanded steps and the detections.
"""

import json
import math

import numpy as np
import pytest

from calibration.board import detect
from calibration.errors import CalibrationError, ConfigError
from calibration.result import jsonable, result_from_model
from calibration.solve import Station
from calibration.transforms import T_from_R_t, matrix_from_rotvec
from calibration.verify import DRIFT_KEYS, plan_verification, verify
from drivers.sim.simulator import Simulator
from tests.small_rigs import small_rig
from tests.truth import projected_truth

SPEC_KEYS = {"kind", "calibration", "stations", "pointing_error_px", "reprojection_rms_px", "drift", "verdict"}


@pytest.fixture(scope="module")
def rig():
    return small_rig()


@pytest.fixture(scope="module")
def limits(rig):
    return {"pan": rig.head.pan_limits, "tilt": rig.head.tilt_limits}


@pytest.fixture(scope="module")
def plan(rig):
    return plan_verification(rig.model(), rig.board, 5, pan_limits=rig.head.pan_limits,
                             tilt_limits=rig.head.tilt_limits)


def capture(sim, rig, plan, seed=1, **disturbance):
    """Stations as a verification run takes them: the head at the plan's steps, a detection per image."""
    sim.restore()
    if disturbance:
        sim.disturb(**disturbance)
    rng = np.random.default_rng(seed)
    return [Station(ps, ts, detect(sim.render(ps, ts, rng), rig.board)) for ps, ts in plan]


@pytest.fixture(scope="module")
def sim(rig):
    with Simulator(rig) as s:
        yield s


def test_plan_has_the_asked_stations_with_the_board_spread_over_the_image(rig, plan):
    truth = rig.model()
    assert len(plan) == 5 and len(set(plan)) == 5
    centre = np.array([[rig.board.size[0] / 2, rig.board.size[1] / 2, 0.0]])
    where = np.array([truth.project_steps(centre, ps, ts)[0] for ps, ts in plan])
    pp = truth.principal_point
    assert np.linalg.norm(where[0] - pp) < 2.0          # the first centres the board
    quadrants = {(bool(u > pp[0]), bool(v > pp[1])) for u, v in where[1:]}
    assert len(quadrants) == 4                          # the others push it towards each corner
    for ps, ts in plan:
        px = truth.project_steps(rig.board.corners_world(), ps, ts)
        inside = np.isfinite(px).all(axis=1) & (px >= 0).all(axis=1) & (px < [640, 480]).all(axis=1)
        assert inside.sum() >= 12
        assert rig.head.pan_limits[0] <= ps <= rig.head.pan_limits[1]
    nine = plan_verification(truth, rig.board, 9, pan_limits=rig.head.pan_limits, tilt_limits=rig.head.tilt_limits)
    assert len(set(nine)) == 9 and nine[:5] == plan
    for bad in (4, 10, 7.0, True):
        with pytest.raises(ConfigError, match="5 to 9 stations") as e:
            plan_verification(truth, rig.board, bad)
        assert e.value.key == "stations"


def test_an_unchanged_head_is_ok_and_its_pointing_error_is_the_calibrations_own(rig, sim, plan, limits):
    """The active calibration is slightly off (as every calibration is): T8 turned 0.04 deg, the principal
    point 0.3 px off, the pan scale 1e-4 off. On an unchanged head the verification says ok, and the
    pointing error it reports is what that calibration's error is against the truth projected
    independently (OpenCV, the rig's matrices), within the detection noise."""
    truth = rig.model()
    K = truth.K.copy()
    K[0, 2] += 0.3
    active = truth.copy(K=K, pan_scale=truth.pan_scale * (1 + 1e-4),
                        T_tilt_cam=truth.T_tilt_cam @ T_from_R_t(matrix_from_rotvec(np.radians([0.04, 0.0, 0.0]))))
    result = result_from_model(active, head="sim", rms_px=0.05, stations=25,
                               uncertainty={"pan_scale": 2e-8, "tilt_scale": 2e-8,
                                            "T_tilt_cam_rotation_cam": [1e-4, 1e-4, 1e-4]})
    stations = capture(sim, rig, plan)
    r = verify(result, stations, calibration_id="c-17", drift_px=1.0, range_steps=limits)
    assert SPEC_KEYS <= set(r) and r["kind"] == "verify" and r["calibration"] == "c-17"
    assert set(r["drift"]) == set(DRIFT_KEYS) == set(r["drift_std"])
    assert r["verdict"] == "ok", r["message"]
    assert r["stations"] == 5 and r["reasons"] == []
    json.dumps(jsonable(r), allow_nan=False)

    # independently: the active calibration's prediction against the truth, corner by corner
    independent = []
    for s, row in zip(stations, r["stations_detail"]):
        pred = active.project_steps(s.detection.object_points, s.pan_steps, s.tilt_steps)
        e = np.linalg.norm(pred - projected_truth(rig, s.detection.object_points, s.pan_steps, s.tilt_steps), axis=1)
        independent.append(e)
        assert row["pointing_median_px"] == pytest.approx(np.median(e), abs=0.06)
    independent = np.concatenate(independent)
    assert 0.25 < np.median(independent) < 0.9          # the calibration's own error is visible ...
    assert r["pointing_error_px"]["median"] == pytest.approx(np.median(independent), abs=0.04)
    assert r["pointing_error_px"]["max"] == pytest.approx(independent.max(), abs=0.2)
    # ... and well above the detector's noise, which a free pose per station leaves
    assert r["reprojection_rms_px"] < 0.12
    # the drift fit finds the 1e-4 scale error (the truth's scale against the active one)
    assert r["drift"]["pan_scale_rel"] == pytest.approx(1 / (1 + 1e-4) - 1,
                                                        abs=4 * r["drift_std"]["pan_scale_rel"] + 2e-5)


def test_the_truth_as_calibration_points_within_the_detection_noise(rig, sim, plan, limits):
    r = verify(rig.model(), capture(sim, rig, plan, seed=2), range_steps=limits)
    assert r["verdict"] == "ok" and r["pointing_error_px"]["median"] < 0.1
    for k in DRIFT_KEYS:
        assert abs(r["drift"][k]) < 5 * r["drift_std"][k]     # no drift beyond its own noise
    assert not r["drift_test"]["significant"]


@pytest.mark.parametrize("disturbance, check", [
    ({"pan_scale_rel": 0.003}, lambda d: d["pan_scale_rel"] == pytest.approx(0.003, abs=2e-4)),
    ({"camera_rotvec_deg": [0.0, 0.2, 0.0]}, lambda d: abs(d["pan_offset_deg"]) == pytest.approx(0.2, abs=0.02)),
    ({"camera_rotvec_deg": [0.2, 0.0, 0.0]}, lambda d: abs(d["tilt_offset_deg"]) == pytest.approx(0.2, abs=0.02)),
    ({"tilt_lost_steps": 10}, lambda d: d["tilt_offset_deg"] == pytest.approx(-math.degrees(10 * 8.976e-4), abs=0.01)),
], ids=["pan-scale-0.3%", "camera-turned-0.2deg-y", "camera-turned-0.2deg-x", "tilt-lost-10-steps"])
def test_a_disturbed_head_is_drifted(rig, sim, plan, limits, disturbance, check):
    r = verify(rig.model(), capture(sim, rig, plan, **disturbance), range_steps=limits, drift_px=1.0)
    assert sim.rig.model().T_tilt_cam is not rig.T_tilt_cam and rig.head.pan_scale == 8.976e-4   # the rig is untouched
    assert r["verdict"] == "drifted", r["message"]
    assert check(r["drift"]), r["drift"]
    assert r["reprojection_rms_px"] < 0.12       # the camera still sees the board sharply: the head moved


def test_a_scale_drift_that_is_small_at_the_board_is_caught_over_the_heads_range(rig, sim, plan, limits):
    """A 0.3 % pan scale error moves the board by half a pixel at the stations (below drift_px), but
    it is highly significant and points 4-5 px off at the ends of pan's range: drifted, and only for
    that reason. Judged over the stations' own span only, the same detections are ok."""
    stations = capture(sim, rig, plan, seed=3, pan_scale_rel=0.003)
    r = verify(rig.model(), stations, range_steps=limits)
    assert r["pointing_error_px"]["median"] < 1.0
    assert r["verdict"] == "drifted" and len(r["reasons"]) == 1 and "step maps drifted" in r["reasons"][0]
    assert r["drift_test"]["implied_px"] > 3.0 and r["drift_test"]["significant"]
    near = verify(rig.model(), stations)
    assert near["verdict"] == "ok" and near["drift_test"]["implied_px"] < 1.0
    assert near["drift_test"]["range_steps"]["pan"] == [min(p for p, _ in plan), max(p for p, _ in plan)]


def test_a_drift_within_the_calibrations_own_uncertainty_is_not_significant(rig, sim, plan, limits):
    """The same 0.3 % scale, against a calibration that says its pan scale is only known to 1 %: the
    chi-square includes that uncertainty, so the drift is not significant (and only the pointing
    error could call it drifted)."""
    stations = capture(sim, rig, plan, seed=3, pan_scale_rel=0.003)
    truth = rig.model()
    result = result_from_model(truth, rms_px=0.05, stations=25,
                               uncertainty={"pan_scale": 0.01 * truth.pan_scale, "tilt_scale": 0.01 * truth.tilt_scale,
                                            "T_tilt_cam_rotation_cam": [0.01, 0.01, 0.01]})
    r = verify(result, stations, range_steps=limits)
    assert not r["drift_test"]["significant"] and r["drift_test"]["includes_calibration_uncertainty"]
    assert r["verdict"] == "ok"


def test_no_verdict_without_the_board_in_view(rig, limits):
    empty = type("D", (), {"ids": np.zeros(0, int), "object_points": np.zeros((0, 3)), "pixels": np.zeros((0, 2))})()
    st = [Station(p, 0, empty) for p in (0, 100, 200, 300, 400)]
    with pytest.raises(CalibrationError, match="0 of 5 did"):
        verify(rig.model(), st, range_steps=limits)
    with pytest.raises(ConfigError, match="drift_px"):
        verify(rig.model(), st, drift_px=0)


def test_the_dead_band_is_read_from_one_station_seen_from_both_sides(sim, rig, plan):
    """The gears' output half a band under the count from below and over it from above: rendered there (float
    steps), detected, and read back through the calibration as the band, in steps and degrees."""
    from calibration.verify import dead_band
    sim.restore()
    rng = np.random.default_rng(3)
    p, t = plan[0]
    below = detect(sim.render(p - 0.9, t - 0.6, rng), rig.board)
    above = detect(sim.render(p + 1.1, t + 0.6, rng), rig.board)
    band = dead_band(rig.model(), below, above, p, t)
    assert band["pan_steps"] == pytest.approx(2.0, abs=0.05) and band["tilt_steps"] == pytest.approx(1.2, abs=0.05)
    assert band["pan_deg"] == pytest.approx(math.degrees(2.0 * abs(rig.head.pan_scale)), abs=0.003)
    assert max(band["std_steps"]) < 0.05 and band["station"] == [p, t]
    with pytest.raises(CalibrationError, match="approached from above it saw 0 corners"):
        dead_band(rig.model(), below, detect(np.zeros_like(sim.render(p, t)), rig.board), p, t)


def test_a_dead_band_grown_past_the_threshold_or_the_approach_is_said():
    from calibration.verify import backlash_finding
    band = {"pan_steps": 6.0, "tilt_steps": 1.0, "pan_deg": 0.31, "tilt_deg": 0.05, "std_steps": [0.02, 0.02],
            "std_deg": [0.001, 0.001]}
    first = backlash_finding(band, None, growth_deg=0.05, approach_steps=(8, 8))
    assert not first["grown"] and first["covered"] and first["reference"] is None
    later = backlash_finding(band, {"run": "r-4", "pan_deg": 0.10, "tilt_deg": 0.04}, growth_deg=0.05,
                             approach_steps=(5, 5))
    assert later["grown"] and later["grown_axes"] == ["pan"] and not later["covered"]
    assert "GROWN on pan from 0.100 deg (r-4)" in later["message"]
    assert "set heads.approach_steps = [7, 5]" in later["message"]
    same = backlash_finding(band, {"run": "r-4", "pan_deg": 0.29, "tilt_deg": 0.05}, growth_deg=0.05,
                            approach_steps=(8, 8))
    assert not same["grown"] and "within 0.05 deg of the previous figure" in same["message"]
