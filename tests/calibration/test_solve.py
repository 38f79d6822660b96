"""The whole pipeline, calibrate(): synthetic detections, degenerate plans, and rendered images end to end."""

import dataclasses
import json

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.result import model_from_result, validate_result
from calibration.board import Detection
from calibration.plan import plan_steps
from calibration.solve import Station, calibrate
from calibration.synthetic import simulate_stations
from calibration.transforms import rotation_error_rad
from drivers.sim.rig import load_rig
from tests.conftest import RIGS

NOISE = 0.2
EXTRAS = ["stations_detail", "step_fit", "decoupled", "uncertainty", "tilt_axis_offset", "tilt_axis_skew",
          "axis_model", "model_check", "residuals"]


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIGS / "ptu-d46.toml")


def plan(model, pan=40, tilt=30, n=25):
    return plan_steps(np.radians([-pan, pan]), np.radians([-tilt, tilt]), n, model.pan_scale, model.tilt_scale)


def synth(rig, model, steps, seed=0, noise=NOISE):
    return simulate_stations(model, rig.board, steps, noise_px=noise, rng=np.random.default_rng(seed))


def check_against_truth(res, truth, rot_deg, t_m, scale_rel, t6_deg, t6_m):
    T8, T6 = np.array(res["T_tilt_cam"]), np.array(res["T_base_world"])
    assert np.degrees(rotation_error_rad(T8[:3, :3], truth.T_tilt_cam[:3, :3])) < rot_deg
    assert np.linalg.norm(T8[:3, 3] - truth.T_tilt_cam[:3, 3]) < t_m
    assert abs(res["pan"]["scale"] / truth.pan_scale - 1) < scale_rel
    assert abs(res["tilt"]["scale"] / truth.tilt_scale - 1) < scale_rel
    assert np.degrees(rotation_error_rad(T6[:3, :3], truth.T_base_world[:3, :3])) < t6_deg
    assert np.linalg.norm(T6[:3, 3] - truth.T_base_world[:3, 3]) < t6_m


def test_calibrate_recovers_the_rig_and_writes_the_spec_result(rig):
    truth = rig.model()
    steps = plan(truth)
    st = synth(rig, truth, steps)
    seen = []
    res = calibrate(st, truth.image_size, rig.board, head="ptu1", progress=lambda f, msg: seen.append((f, msg)),
                    nominal={"pan_scale": 8.976e-4, "tilt_scale": 8.976e-4})
    validate_result(res)
    json.dumps(res, allow_nan=False)
    assert res["format"] == "pantilt-calibration/1" and res["head"] == "ptu1" and res["method"] == "joint"
    assert all(k in res for k in EXTRAS)
    assert res["stations"] == len(st) and len(res["stations_detail"]) == len(st)
    # 0.2 px on ~2000 corners: the joint fit's sigmas are ~0.02 deg, ~1.5 mm, ~5e-4 (see test_refine);
    # bounds at ~3-4 sigma.
    check_against_truth(res, truth, rot_deg=0.08, t_m=0.006, scale_rel=2e-3, t6_deg=0.08, t6_m=0.01)
    assert res["model_check"]["ok"], res["model_check"]
    assert res["model_check"]["expected_px"] == pytest.approx(np.sqrt(2) * NOISE, rel=0.1)
    assert res["rms_px"] < res["decoupled"]["rms_px"]
    assert res["axis_model"] == "paper" and res["warnings"] == []
    assert 0 <= res["uncertainty"]["correlation_t8_scale"] <= 1
    # the whole covariance rides along, in refine's names, its diagonal the sigmas above
    cov = res["covariance"]
    assert cov["parameters"] == res["refine"]["parameters"]
    C = np.array(cov["matrix"])
    assert C.shape == (len(cov["parameters"]),) * 2 and np.allclose(C, C.T)
    i = cov["parameters"].index("T6_t1")
    assert np.sqrt(C[i, i]) == pytest.approx(res["uncertainty"]["T_base_world_t"][1])
    fr = [f for f, _ in seen]
    assert fr == sorted(fr) and fr[-1] == 1.0
    # The step fits used the pan-only and tilt-only stations around the reference.
    assert len(res["step_fit"]["pan"]["steps"]) >= 6 and len(res["step_fit"]["tilt"]["steps"]) >= 6
    # The result as a model predicts a new station's corners to about the noise.
    m = model_from_result(res)
    corners = rig.board.corners_world()
    diff = m.project_steps(corners, 300, -200) - truth.project_steps(corners, 300, -200)
    assert np.sqrt(np.mean(np.sum(diff ** 2, axis=1))) < 0.15


def test_stations_without_the_board_are_skipped_and_order_does_not_matter(rig):
    truth = rig.model()
    st = synth(rig, truth, plan(truth), seed=1)
    blind = Station(2500, 0, Detection(ids=np.zeros(0, int), object_points=np.zeros((0, 3)), pixels=np.zeros((0, 2))))
    few = Station(2400, 100, Detection(ids=np.arange(3), object_points=np.zeros((3, 3)), pixels=np.zeros((3, 2))))
    res = calibrate(st + [blind, few], truth.image_size, rig.board)
    assert res["stations"] == len(st)
    assert [d["used"] for d in res["stations_detail"][-2:]] == [False, False]
    assert res["stations_detail"][-2]["corners"] == 0
    order = np.random.default_rng(2).permutation(len(st))
    shuffled = calibrate([st[i] for i in order], truth.image_size, rig.board)
    assert shuffled["pan"]["scale"] == pytest.approx(res["pan"]["scale"], rel=1e-6)
    assert np.allclose(shuffled["T_tilt_cam"], res["T_tilt_cam"], atol=1e-6)


def test_given_intrinsics_are_kept(rig):
    truth = rig.model()
    res = calibrate(synth(rig, truth, plan(truth), seed=2), truth.image_size, rig.board, K=truth.K, dist=truth.dist)
    assert np.allclose(res["K"], truth.K) and np.allclose(res["dist"], truth.dist)
    assert res["intrinsics"]["source"] == "given" and res["intrinsics"]["refined"] is False
    assert "fx" not in res["refine"]["parameters"]
    check_against_truth(res, truth, rot_deg=0.05, t_m=0.005, scale_rel=1e-3, t6_deg=0.05, t6_m=0.01)


def test_degenerate_plans_fail_saying_what_is_missing(rig):
    truth = rig.model()
    pan_only = [(p, 0) for p in np.linspace(-700, 700, 12).astype(int)]
    with pytest.raises(CalibrationError, match="tilt.*tilt-only stations"):
        calibrate(synth(rig, truth, pan_only), truth.image_size, rig.board)
    tiny = plan(truth, pan=1.0, tilt=1.0)
    with pytest.raises(CalibrationError, match="widen the pan range"):
        calibrate(synth(rig, truth, tiny), truth.image_size, rig.board)
    # Both axes always move together: no stations share the reference's pan or tilt.
    diagonal = [(k * 60, k * 40 - 200) for k in range(-6, 7)]
    with pytest.raises(CalibrationError, match="-only stations"):
        calibrate(synth(rig, truth, diagonal), truth.image_size, rig.board)
    # The board is seen at too few stations (the head looks away).
    away = [(p, 0) for p in (-3000, -2900, -2800, 2800, 2900, 3000)] + [(0, 0), (50, 0), (0, 50)]
    with pytest.raises(CalibrationError, match="only 3 of 9 stations see.*board"):
        calibrate(synth(rig, truth, away), truth.image_size, rig.board)


@pytest.mark.slow
@pytest.mark.parametrize("offset, skew", [(0.0, 0.0), (0.010, 0.004)])
def test_end_to_end_rendered_images(rig, offset, skew):
    """Render 20 stations, detect the ChArUco board, calibrate, compare with the rig's truth."""
    from calibration.board import detect
    from drivers.sim.camera import Renderer

    rig = dataclasses.replace(rig, head=dataclasses.replace(rig.head, tilt_axis_offset=offset, tilt_axis_skew=skew))
    truth = rig.model()
    renderer = Renderer(rig)
    rng = np.random.default_rng(42)
    stations = []
    for ps, ts in plan(truth, n=20):
        image = renderer.render(*truth.angles_from_steps(ps, ts), rng=rng)
        stations.append(Station(ps, ts, detect(image, rig.board)))
    assert sum(len(s.detection) >= 8 for s in stations) >= 18
    res = calibrate(stations, truth.image_size, rig.board, head="sim")
    # Rendered corners come out with ~0.03-0.05 px noise, so the fit's sigmas are ~0.005 deg,
    # ~0.3 mm and ~1e-4; the bounds are 4-5x those (and the fit must agree with its own sigmas).
    check_against_truth(res, truth, rot_deg=0.02, t_m=0.0015, scale_rel=5e-4, t6_deg=0.02, t6_m=0.003)
    u = res["uncertainty"]
    T8 = np.array(res["T_tilt_cam"])
    assert np.all(np.abs(T8[:3, 3] - truth.T_tilt_cam[:3, 3]) < 5 * np.array(u["T_tilt_cam_t"]) + 2e-4)
    assert res["model_check"]["ok"] and res["rms_px"] < 0.1
    assert res["axis_model"] == ("extended" if offset else "paper")
    if offset:
        assert abs(res["tilt_axis_offset"] - offset) < max(5 * u["tilt_axis_offset"], 0.001)
        assert abs(res["tilt_axis_skew"] - skew) < max(5 * u["tilt_axis_skew"], 2e-4)


def test_plan_layout():
    steps = plan_steps(np.radians([-40, 40]), np.radians([-30, 30]), 25, 8.976e-4, 8.976e-4)
    assert len(steps) == 25 and steps[0] == (0, 0)
    pan_only = [s for s in steps[1:] if s[1] == 0]
    tilt_only = [s for s in steps[1:] if s[0] == 0]
    assert len(pan_only) == 6 and len(tilt_only) == 6
    assert min(p for p, _ in steps) == round(np.radians(-40) / 8.976e-4)
    assert max(t for _, t in steps) == round(np.radians(30) / 8.976e-4)
    assert len(set(steps)) == len(steps)
    with pytest.raises(CalibrationError, match="at least 9 stations"):
        plan_steps(np.radians([-40, 40]), np.radians([-30, 30]), 8, 8.976e-4, 8.976e-4)


def test_a_station_where_the_head_was_not_is_left_out(rig):
    """One station's steps are 30 off (1.5 deg, ~30 px): it is rejected and the rest calibrate cleanly."""
    truth = rig.model()
    st = synth(rig, truth, plan(truth), seed=4)
    bad = 15
    st[bad] = Station(st[bad].pan_steps + 30, st[bad].tilt_steps, st[bad].detection)
    res = calibrate(st, truth.image_size, rig.board)
    d = res["stations_detail"][bad]
    assert d["rejected"] and not d["used"] and d["rms_px"] > 5
    assert sum(x["rejected"] for x in res["stations_detail"]) == 1 and res["stations"] == len(st) - 1
    assert any(f"station {bad} " in w and "left out" in w for w in res["warnings"])
    assert res["model_check"]["ok"]
    check_against_truth(res, truth, rot_deg=0.08, t_m=0.006, scale_rel=2e-3, t6_deg=0.08, t6_m=0.01)


def test_joint_fits_tangential_distortion_that_the_views_alone_drop(rig):
    # p1, p2 of a few 1e-4 (0.3-0.5 px at the image edge): calibrateCamera's significance test can't
    # tell them from 0 and drops them, but with p1, p2 at 0 the principal point shifts and T8's
    # rotation follows it (~0.08 deg here, several sigma); the joint fit frees them again.
    truth = rig.model().copy(dist=np.r_[rig.model().dist[:2], 3e-4, -4e-4, 0.0])
    st = synth(rig, truth, plan(truth), seed=0)
    res = calibrate(st, truth.image_size, rig.board)
    forced = calibrate(st, truth.image_size, rig.board, fix_tangential=True)
    assert res["intrinsics"]["fix_tangential_views"] is True and res["intrinsics"]["fix_tangential"] is False
    assert {"p1", "p2"} <= set(res["refine"]["parameters"]) and "p1" not in forced["refine"]["parameters"]

    def rot_err(r):
        return np.degrees(rotation_error_rad(np.array(r["T_tilt_cam"])[:3, :3], truth.T_tilt_cam[:3, :3]))

    assert rot_err(res) < 0.05 and rot_err(res) < 0.6 * rot_err(forced)
    assert np.allclose(res["dist"][2:4], [3e-4, -4e-4], atol=2.5e-4)


def test_coverage_is_recorded_and_a_narrow_plan_warns_that_the_corners_are_extrapolated(rig):
    """The result says how far out the detections reached; a plan that never puts the board in the image
    corners (here +-10 x 7 deg) gets a coverage warning in the model check and the warnings."""
    truth = rig.model()
    wide = calibrate(synth(rig, truth, plan(truth)), truth.image_size, rig.board)
    cov = wide["coverage"]
    assert cov["ok"] and wide["model_check"]["coverage_ok"] and cov["distortion_monotonic_in_image"]
    assert 0.9 <= cov["radius_fraction"] <= 1.0 and cov["corners_missing"] == []
    assert np.array(cov["grid"]).shape == (6, 8)
    json.dumps(wide, allow_nan=False)
    narrow = calibrate(synth(rig, truth, plan(truth, pan=10, tilt=7), seed=3), truth.image_size, rig.board)
    cov = narrow["coverage"]
    assert not cov["ok"] and not narrow["model_check"]["coverage_ok"]
    assert cov["radius_fraction"] < 0.9 and cov["corners_missing"]
    assert cov["message"] in narrow["warnings"] and "extrapolated" in cov["message"]
    assert narrow["model_check"]["coverage_message"] == cov["message"]
    # the coverage rides into the model, so pointing can flag targets beyond it
    assert model_from_result(narrow).extra["coverage"]["max_radius_norm"] == cov["max_radius_norm"]
