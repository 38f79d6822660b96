"""The board-free check: step scale and lost steps from the rotation between views of a textured scene.

Images are the simulator's renders of its textured surroundings (rig ``[scene] texture = true``, at
the default 50 m), with the head turned away from the board; the truth is disturbed with
``Simulator.disturb``. The check sees only the images, the commanded steps and the calibration.
"""

import numpy as np
import pytest

from calibration.errors import CalibrationError, ConfigError
from calibration.rotation_check import (RelativeRotation, View, check_steps, commanded_rotation, kabsch,
                                        measured_angles, relative_rotation, rotation_change, rotation_check)
from calibration.transforms import rotation_error_rad
from drivers.sim.simulator import Simulator
from tests.small_rigs import small_rig

AWAY = (1800, 0)   # pan ~93 deg: the board is out of view, the scene fills it


@pytest.fixture(scope="module")
def rig():
    return small_rig(scene={"texture": True, "seed": 5})


@pytest.fixture(scope="module")
def sim(rig):
    with Simulator(rig) as s:
        yield s


@pytest.fixture(scope="module")
def steps(rig):
    return check_steps(rig.model(), AWAY, fraction=0.3, pan_limits=rig.head.pan_limits,
                       tilt_limits=rig.head.tilt_limits)


@pytest.fixture(scope="module")
def limits(rig):
    return {"pan": rig.head.pan_limits, "tilt": rig.head.tilt_limits}


def views(sim, steps, seed, **disturbance):
    sim.restore()
    if disturbance:
        sim.disturb(**disturbance)
    rng = np.random.default_rng(seed)
    return [View(sim.render(p, t, rng), p, t) for p, t in steps]


def test_check_steps_move_each_axis_both_ways(rig, steps):
    assert steps[0] == AWAY and len(steps) == 5
    (p0, t0), (pm, _), (pp, _), (_, tm), (_, tp) = steps
    assert pm < p0 < pp and tm < t0 < tp
    assert steps[1][1] == steps[2][1] == t0 and steps[3][0] == steps[4][0] == p0
    # 30 % of the field of view: about 18 deg of pan, 14 of tilt, so the views overlap by 70 %
    assert abs(np.degrees((pp - p0) * rig.head.pan_scale) - 18.1) < 0.5


def test_an_unchanged_head_turns_as_its_steps_say(rig, sim, steps, limits):
    v = views(sim, steps, seed=1)
    r = rotation_check(rig.model(), [(v[0], v[k]) for k in range(1, 5)], range_steps=limits)
    assert r["kind"] == "rotation_check" and len(r["pairs"]) == 4
    for p in r["pairs"]:
        assert p["inliers"] > 80 and p["rotation_error_deg"] < 0.05 and p["unexplained_px"] < 1.0
    d, s = r["drift"], r["drift_std"]
    # ~150 SIFT features a pair in a 640x480 image: the scales to ~1.5e-4 (1 sigma), and the scene's 50 m
    # distance biases them by a few 1e-4 more (the camera's centre moves a few cm as it turns)
    assert abs(d["pan_scale_rel"]) < 6e-4 and abs(d["tilt_scale_rel"]) < 6e-4
    assert abs(d["pan_lost_steps"]) < 0.2 and abs(d["tilt_lost_steps"]) < 0.2
    assert 0 < s["pan_scale_rel"] < 3e-4 and 0 < s["pan_lost_steps"] < 0.1
    assert r["verdict"] == "ok", r["message"]


@pytest.mark.parametrize("axis", ["pan", "tilt"])
def test_a_step_scale_error_is_measured_without_a_board(rig, sim, steps, limits, axis):
    v = views(sim, steps, seed=2, **{f"{axis}_scale_rel": 0.003})
    r = rotation_check(rig.model(), [(v[0], v[k]) for k in range(1, 5)], range_steps=limits)
    other = "tilt" if axis == "pan" else "pan"
    assert r["drift"][f"{axis}_scale_rel"] == pytest.approx(0.003, abs=6e-4)
    assert abs(r["drift"][f"{other}_scale_rel"]) < 6e-4
    assert abs(r["drift"][f"{axis}_lost_steps"]) < 0.2       # a scale error is not mistaken for lost steps
    assert r["verdict"] == "drifted" and r["significant"][f"{axis}_scale_rel"]


def test_lost_steps_against_reference_views(rig, sim, steps, limits):
    """Reference views taken while the calibration held; then the pan axis loses 3 steps (0.15 deg).
    Views now, paired with the reference centre view, measure the 3 steps, and the scale still holds."""
    ref = views(sim, steps, seed=3)
    now = views(sim, steps, seed=4, pan_lost_steps=3)
    r = rotation_check(rig.model(), [(ref[0], now[k]) for k in range(5)], range_steps=limits)
    assert r["drift"]["pan_lost_steps"] == pytest.approx(3.0, abs=0.2)
    assert abs(r["drift"]["tilt_lost_steps"]) < 0.2
    assert abs(r["drift"]["pan_scale_rel"]) < 6e-4
    assert r["verdict"] == "drifted"
    # with one motion only the two can't be told apart: the lost steps are unknown, not guessed
    one = rotation_check(rig.model(), [(now[0], now[2])], range_steps=limits)
    assert one["drift"]["pan_lost_steps"] is None and one["drift"]["pan_scale_rel"] is not None
    assert one["drift"]["tilt_scale_rel"] is None and one["drift"]["tilt_lost_steps"] is not None


def test_a_calibrations_own_scale_error_is_not_a_change_since_the_baseline(rig, sim, steps, limits):
    """The active calibration's pan scale is 0.2 % off (its own error, there from the start). Against the
    calibration alone the check sees it (it is real: the head points off far from the board), and says so
    unless the calibration's uncertainty covers it; against a baseline taken right after the
    calibration nothing has changed, until the simulator's pan scale changes by 0.3 %."""
    truth = rig.model()
    active = truth.copy(pan_scale=truth.pan_scale * 1.002)
    base = views(sim, steps, seed=7)
    ref = base[0]
    baseline = rotation_check(active, [(ref, v) for v in base[1:]], range_steps=limits)
    assert baseline["drift"]["pan_scale_rel"] == pytest.approx(1 / 1.002 - 1, abs=6e-4)
    assert baseline["verdict"] == "drifted"
    loose = rotation_check(active, [(ref, v) for v in base[1:]], range_steps=limits,
                           uncertainty={"pan_scale": 0.01 * active.pan_scale, "fx": 1.0})
    assert not loose["significant"]["pan_scale_rel"] and loose["verdict"] == "ok"

    same = rotation_change(active, ref, views(sim, steps, seed=8), baseline, range_steps=limits)
    assert same["kind"] == "rotation_change" and same["verdict"] == "ok", same["message"]
    assert abs(same["change"]["pan_scale_rel"]) < 6e-4 and abs(same["change"]["pan_lost_steps"]) < 0.2
    moved = rotation_change(active, ref, views(sim, steps, seed=9, pan_scale_rel=0.003), baseline, range_steps=limits)
    assert moved["change"]["pan_scale_rel"] == pytest.approx(0.003, abs=6e-4)
    assert moved["verdict"] == "drifted" and moved["significant"]["pan_scale_rel"]
    # the scale change also moves the reference pose's true angle (0.3 % of its 1800 steps): seen as lost steps
    assert moved["change"]["pan_lost_steps"] == pytest.approx(-0.003 * AWAY[0], abs=0.3)


def test_rotation_from_the_homography_matches_the_truth(rig, sim):
    truth = rig.model()
    a, b = (1800, 0), (1990, 120)
    rng = np.random.default_rng(6)
    sim.restore()
    rot = relative_rotation(sim.render(*a, rng), sim.render(*b, rng), truth.K, truth.dist)
    assert np.degrees(rotation_error_rad(rot.R_b_a, commanded_rotation(truth, a, b))) < 0.05
    assert rot.rms_px < 1.0 and rot.inliers > 80


def test_measured_angles_recover_the_true_motion_from_exact_rays(rig):
    """On exact rays (no images) the joint-angle fit gives the true motion to 1e-9 rad, whatever the model's
    commanded steps said."""
    model = rig.model()
    rng = np.random.default_rng(0)
    rays_a = rng.normal([0, 0, 1], [0.3, 0.3, 0.0], (200, 3))
    rays_a /= np.linalg.norm(rays_a, axis=1, keepdims=True)
    a, b = (1500, -100), (1700, 150)
    truth = model.copy(pan_scale=model.pan_scale * 1.01)
    R_true = commanded_rotation(truth, a, b)
    rot = RelativeRotation(R_true, rays_a, rays_a @ R_true.T, 200, 200, 0.0)
    angles, cov, unexplained = measured_angles(model, a, rot, b)
    # pan: only the motion is seen (about the fixed pan axis), measured from the model's angle at a
    pan_a = model.angles_from_steps(*a)[0]
    assert angles[0] - pan_a == pytest.approx(truth.pan_scale * b[0] - truth.pan_scale * a[0], abs=1e-9)
    assert angles[1] == pytest.approx(truth.angles_from_steps(*b)[1], abs=1e-9)
    assert unexplained < 1e-6
    assert np.allclose(kabsch(rays_a, rays_a @ R_true.T), R_true, atol=1e-12)


def test_views_without_texture_are_refused():
    grey = np.full((240, 320), 128, np.uint8)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    with pytest.raises(CalibrationError, match="features match"):
        relative_rotation(grey, grey, K, np.zeros(5))
    with pytest.raises(ConfigError, match="feature method"):
        relative_rotation(grey, grey, K, np.zeros(5), method="surf")
    with pytest.raises(CalibrationError, match="at least one pair"):
        rotation_check(None, [])
