"""Joint refinement: parameter vector, residuals, accuracy against the truth, extended axes."""

import cv2
import numpy as np
import pytest

from calibration import pose, refine
from calibration.model import T_base_tilt
from calibration.plan import plan_steps
from calibration.solve import calibrate
from calibration.synthetic import simulate_stations
from calibration.transforms import T_from_R_t, rotation_error_rad
from drivers.sim.rig import load_rig
from tests.conftest import RIGS

NOISE = 0.2


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIGS / "ptu-d46.toml")


def stations_for(rig, model, seed, pan=40, tilt=30, n=25, noise=NOISE):
    steps = plan_steps(np.radians([-pan, pan]), np.radians([-tilt, tilt]), n, model.pan_scale, model.tilt_scale)
    return simulate_stations(model, rig.board, steps, noise_px=noise, rng=np.random.default_rng(seed), min_corners=8)


def t8_errors(T8, truth):
    T8 = np.asarray(T8, float)
    return (np.degrees(rotation_error_rad(T8[:3, :3], truth.T_tilt_cam[:3, :3])),
            np.linalg.norm(T8[:3, 3] - truth.T_tilt_cam[:3, 3]))


def test_pack_unpack_round_trip(rig):
    m = rig.model().copy(tilt_axis_offset=0.01, tilt_axis_skew=0.002, dist=np.array([-0.1, 0.03, 1e-4, -2e-4, 0.01]))
    names = refine.layout(fix_k3=False, extended=True)
    assert len(names) == 4 + 5 + 14 + 2 and len(set(names)) == len(names)
    back = refine.unpack(refine.pack(m, names), names, m.copy(K=np.eye(3) * 3, pan_scale=1.0))
    assert np.allclose(back.K, m.K) and np.allclose(back.dist, m.dist)
    assert np.allclose(back.T_tilt_cam, m.T_tilt_cam) and np.allclose(back.T_base_world, m.T_base_world)
    assert (back.pan_scale, back.tilt_axis_offset, back.tilt_axis_skew) == (m.pan_scale, 0.01, 0.002)
    # Fixed parameters come from the template.
    few = refine.layout(intrinsics=False, extended=False)
    assert "fx" not in few and "d" not in few
    t = m.copy(tilt_axis_offset=0.0)
    assert refine.unpack(refine.pack(m, few), few, t).tilt_axis_offset == 0.0


def test_residuals_at_the_truth_are_the_noise(rig):
    m = rig.model()
    st = stations_for(rig, m, 0)
    names = refine.layout()
    data = refine.RefineData.from_stations(st, names, m)
    r = refine.residuals(refine.pack(m.copy(tilt_axis_offset=0.0), names), data)
    assert r.shape == (2 * sum(len(s.detection.pixels) for s in st),)
    assert np.std(r) == pytest.approx(NOISE, rel=0.05)
    # And the model's own projection agrees with the vectorised one.
    s = st[5]
    assert np.allclose(refine.predict(m, data)[data.station == 5], m.project_steps(s.detection.object_points,
                                                                                    s.pan_steps, s.tilt_steps))


def test_joint_beats_decoupled_and_opencv_against_truth(rig):
    """Same stations and poses for all three; errors averaged over seeds."""
    m = rig.model()
    rows = {"joint": [], "paper": [], "opencv": []}
    for seed in range(3):
        st = stations_for(rig, m, 10 + seed)
        res = calibrate(st, m.image_size, rig.board)
        dec = res["decoupled"]
        rows["joint"].append(t8_errors(res["T_tilt_cam"], m))
        rows["paper"].append(t8_errors(dec["T_tilt_cam"], m))
        T1 = np.array([pose.estimate_pose(s.detection, np.array(dec["K"]), np.array(dec["dist"])).T_cam_world
                       for s in st])
        T9 = T_base_tilt(dec["pan"]["scale"] * np.array([s.pan_steps for s in st], float),
                         dec["tilt"]["scale"] * np.array([s.tilt_steps for s in st], float))
        R, t = cv2.calibrateHandEye(list(T9[:, :3, :3]), list(T9[:, :3, 3].reshape(-1, 3, 1)),
                                    list(T1[:, :3, :3]), list(T1[:, :3, 3].reshape(-1, 3, 1)),
                                    method=cv2.CALIB_HAND_EYE_PARK)
        rows["opencv"].append(t8_errors(T_from_R_t(R, t.ravel()), m))
        # The joint estimate is consistent with its own uncertainty (4 sigma per component).
        u = res["uncertainty"]
        assert np.all(np.abs(np.array(res["T_tilt_cam"])[:3, 3] - m.T_tilt_cam[:3, 3]) < 4 * np.array(u["T_tilt_cam_t"]))
        assert abs(res["pan"]["scale"] - m.pan_scale) < 4 * u["pan_scale"]
        assert abs(res["tilt"]["scale"] - m.tilt_scale) < 4 * u["tilt_scale"]
    mean = {k: np.mean(v, axis=0) for k, v in rows.items()}
    for other in ("paper", "opencv"):
        assert mean["joint"][0] < mean[other][0], mean
        assert mean["joint"][1] < mean[other][1], mean
    # Absolute: with ~2000 corners at 0.2 px, T8 to a few 0.01 deg and ~2 mm (x2 margin over measured).
    assert mean["joint"][0] < 0.06 and mean["joint"][1] < 0.004


def test_extended_model_recovers_a_10mm_offset_and_calibrates_as_well_as_ideal(rig):
    ideal = rig.model()
    offset = ideal.copy(tilt_axis_offset=0.010, tilt_axis_skew=0.003)
    res_i = calibrate(stations_for(rig, ideal, 3), ideal.image_size, rig.board)
    res_o = calibrate(stations_for(rig, offset, 3), offset.image_size, rig.board)
    assert res_i["axis_model"] == "paper" and res_i["tilt_axis_offset"] == 0.0
    assert res_o["axis_model"] == "extended"
    sd = res_o["uncertainty"]["tilt_axis_offset"]
    assert 0.0005 < sd < 0.003          # ~1.5 mm from this plan
    assert abs(res_o["tilt_axis_offset"] - 0.010) < 4 * sd
    assert abs(res_o["tilt_axis_skew"] - 0.003) < 4 * res_o["uncertainty"]["tilt_axis_skew"] + 1e-5
    rot_i, t_i = t8_errors(res_i["T_tilt_cam"], ideal)
    rot_o, t_o = t8_errors(res_o["T_tilt_cam"], offset)
    assert res_o["model_check"]["ok"] and res_o["rms_px"] < 1.05 * res_i["rms_px"]
    # "As well as": the same error scale (a few 0.01 deg, a few mm with d's own uncertainty added).
    assert rot_o < 0.08 and t_o < 0.008, (rot_o, t_o, rot_i, t_i)
    # The paper's model on that head: biased by about the offset, and the model check says so.
    res_p = calibrate(stations_for(rig, offset, 3), offset.image_size, rig.board, axis_model="paper")
    assert t8_errors(res_p["T_tilt_cam"], offset)[1] > 0.01
    assert not res_p["model_check"]["ok"] and "does not follow the model" in res_p["model_check"]["message"]


def test_robust_to_a_few_bad_corners(rig):
    m = rig.model()
    st = stations_for(rig, m, 7)
    rng = np.random.default_rng(8)
    for s in st[::4]:
        k = rng.choice(len(s.detection.pixels), 2, replace=False)
        s.detection.pixels[k] += rng.choice([-1, 1], (2, 2)) * 15.0     # wrong corner matches
    res = calibrate(st, m.image_size, rig.board)
    rot, t = t8_errors(res["T_tilt_cam"], m)
    assert rot < 0.1 and t < 0.006
    assert abs(res["pan"]["scale"] / m.pan_scale - 1) < 3e-3
    assert res["refine"]["outliers"] >= 10


def test_refinement_needs_more_corners_than_unknowns(rig):
    from calibration.errors import CalibrationError
    m = rig.model()
    st = stations_for(rig, m, 0)[:2]
    for s in st:
        s.detection.pixels = s.detection.pixels[:6]
        s.detection.object_points = s.detection.object_points[:6]
    data = refine.RefineData.from_stations(st, refine.layout(), m)
    with pytest.raises(CalibrationError, match="more corners than unknowns"):
        refine.refine(m, data)


def test_right_jacobian_matches_finite_differences():
    from calibration.transforms import matrix_from_rotvec, rotvec_from_matrix
    for r in (np.array([-1.55, 0.03, 0.02]), np.array([0.3, -0.2, 2.5]), np.zeros(3)):
        R0, h = matrix_from_rotvec(r), 1e-7
        fd = np.stack([rotvec_from_matrix(R0.T @ matrix_from_rotvec(r + h * e)) / h for e in np.eye(3)], axis=1)
        assert np.allclose(refine.right_jacobian(r), fd, atol=1e-6)


def test_t8_rotation_sigma_about_camera_axes_is_what_the_error_scatters_by(rig):
    """The reported 1-sigma of T8's rotation about the camera's x, y, z against the scatter over seeds,
    and the principal point's near-degeneracy with the x, y turns (intrinsics from the views)."""
    m = rig.model().copy(dist=np.r_[rig.model().dist[:2], 3e-4, -4e-4, 0.0])
    errs, sig, corr = [], [], []
    for seed in range(4):
        res = calibrate(stations_for(rig, m, 40 + seed), m.image_size, rig.board)
        R_err = m.T_tilt_cam[:3, :3].T @ np.array(res["T_tilt_cam"])[:3, :3]
        errs.append(np.array([R_err[2, 1] - R_err[1, 2], R_err[0, 2] - R_err[2, 0], R_err[1, 0] - R_err[0, 1]]) / 2)
        sig.append(res["uncertainty"]["T_tilt_cam_rotation_cam"])
        corr.append(res["uncertainty"]["correlation_pp_t8_rotation"])
    errs, sig = np.array(errs), np.mean(sig, axis=0)
    # About the optical axis ~20x better determined than about x, y (a principal point shift can't mimic it).
    assert sig[2] < 0.1 * min(sig[0], sig[1])
    # The sigmas describe the scatter: RMS error / sigma within a factor 2.5 either way (4 seeds).
    ratio = np.sqrt(np.mean(errs[:, :2] ** 2, axis=0)) / sig[:2]
    assert np.all((ratio > 0.4) & (ratio < 2.5)), ratio
    assert min(corr) > 0.9


def test_t8_rotation_sigma_given_intrinsics_is_the_fit_with_them_fixed(rig):
    """The conditional 1-sigma ("had the intrinsics been known") equals the sigma of the same data refitted with
    those intrinsics given; with p1, p2 alone known most of the x, y uncertainty goes (their near-degeneracy
    with the principal point and the turn)."""
    m = rig.model().copy(dist=np.r_[rig.model().dist[:2], 3e-4, -4e-4, 0.0])
    st = stations_for(rig, m, 7)
    res = calibrate(st, m.image_size, rig.board)
    u = res["uncertainty"]
    sig = np.array(u["T_tilt_cam_rotation_cam"])
    given = {k: np.array(v) for k, v in u["T_tilt_cam_rotation_cam_given"].items()}
    fixed = calibrate(st, m.image_size, rig.board, K=res["K"], dist=res["dist"], fix_tangential=False, fix_k3=True)
    assert fixed["intrinsics"]["refined"] is False
    assert np.allclose(given["intrinsics"], fixed["uncertainty"]["T_tilt_cam_rotation_cam"], rtol=0.05)
    assert np.all(given["intrinsics"] <= given["tangential"] + 1e-12) and np.all(given["tangential"] <= sig + 1e-12)
    assert np.linalg.norm(given["tangential"][:2]) < 0.6 * np.linalg.norm(sig[:2])
    # Intrinsics given: nothing to condition on.
    assert "T_tilt_cam_rotation_cam_given" not in fixed["uncertainty"]
