"""Target repositioning (paper section 4) on seeded random heads.

Everything is checked against ``HeadModel.project`` (the model's own numpy and
OpenCV-matching projection), not against the solver's internal chain.
"""

import math

import numpy as np
import pytest

from calibration import reposition as rp
from calibration import transforms as tf
from calibration.errors import PointingError
from calibration.model import HeadModel

SEED = 20261213


def random_head(rng, *, extended=True) -> HeadModel:
    f = rng.uniform(600, 2000)
    w, h = 1280, 960
    K = np.array([[f, 0, w / 2 + rng.normal(0, 10)], [0, f * rng.uniform(0.99, 1.01), h / 2 + rng.normal(0, 10)],
                  [0, 0, 1]])
    dist = np.array([rng.uniform(-0.2, 0.1), rng.uniform(-0.05, 0.05), rng.normal(0, 1e-3), rng.normal(0, 1e-3),
                     rng.uniform(-0.01, 0.01)])
    # camera looking along the tilt frame's y, down along -z, bolted on a little crooked and off-centre
    R8 = tf.Rx(-math.pi / 2) @ tf.matrix_from_rotvec(rng.normal(0, 0.05, 3))
    t8 = rng.normal(0, 0.03, 3)
    T6 = tf.T_from_rotvec_t(rng.normal(0, 1.0, 3), rng.normal(0, 1.0, 3))
    return HeadModel(K=K, dist=dist, image_size=(w, h), pan_scale=rng.uniform(1e-4, 1e-3),
                     tilt_scale=rng.uniform(1e-4, 1e-3), T_tilt_cam=tf.T_from_R_t(R8, t8), T_base_world=T6,
                     pan_offset=rng.normal(0, 0.01), tilt_offset=rng.normal(0, 0.01),
                     tilt_axis_offset=rng.normal(0, 0.01) if extended else 0.0,
                     tilt_axis_skew=rng.normal(0, 0.005) if extended else 0.0)


def world_from_base(model, P_base):
    return tf.apply(tf.invert(model.T_base_world), P_base)


def point_at(model, azimuth, elevation, distance):
    """A world point at this azimuth (radians, from where the camera looks at pan 0) and elevation."""
    # the camera at pan 0 looks along base +y (R8 = Rx(-90 deg) maps cam z to tilt y)
    d = np.array([-math.sin(azimuth) * math.cos(elevation), math.cos(azimuth) * math.cos(elevation),
                  math.sin(elevation)])
    return world_from_base(model, distance * d)


def steps_limits(model, pan_deg, tilt_deg):
    """Step limits that give these joint angle ranges (degrees)."""
    ps = [math.floor((math.radians(a) - model.pan_offset) / model.pan_scale) for a in pan_deg]
    ts = [math.floor((math.radians(a) - model.tilt_offset) / model.tilt_scale) for a in tilt_deg]
    return (tuple(sorted(ps)), tuple(sorted(ts)))


def quantisation_px(model, point_world, pan, tilt):
    """Half a step on each axis seen through the lens (linearised): the rounding bound."""
    _, J = rp.pixel_jacobian(model, point_world, pan, tilt)
    return 0.5 * (np.linalg.norm(J[:, 0]) * model.pan_scale + np.linalg.norm(J[:, 1]) * model.tilt_scale)


def random_targets(rng, model, n):
    az = rng.uniform(-2.5, 2.5, n)
    el = rng.uniform(-0.6, 0.5, n)
    dist = np.exp(rng.uniform(np.log(0.3), np.log(30.0), n))
    pts = np.stack([point_at(model, a, e, d) for a, e, d in zip(az, el, dist)])
    pix = rng.uniform([50, 50], [1230, 910], (n, 2))
    return pts, pix


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(SEED)
    for _ in range(20):
        model = random_head(rng)
        pan, tilt = rng.uniform(-1, 1), rng.uniform(-0.5, 0.5)
        # a point in front of the camera at that pose
        P_cam = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4), 1.0]) * rng.uniform(0.3, 10)
        P_world = tf.apply(tf.invert(model.T_cam_world(pan, tilt)), P_cam)
        px, J = rp.pixel_jacobian(model, P_world, pan, tilt)
        assert np.allclose(px, model.project(P_world[None], pan, tilt)[0], atol=1e-9)
        e = 1e-6
        Jn = np.stack([(model.project(P_world[None], pan + e, tilt)[0] - model.project(P_world[None], pan - e, tilt)[0]),
                       (model.project(P_world[None], pan, tilt + e)[0] - model.project(P_world[None], pan, tilt - e)[0])],
                      axis=1) / (2 * e)
        assert np.allclose(J, Jn, rtol=1e-6, atol=1e-4 * np.abs(J).max())


def test_solutions_land_on_the_target_within_the_step_quantisation():
    rng = np.random.default_rng(SEED + 1)
    checked = 0
    for _ in range(12):
        model = random_head(rng)
        pts, pix = random_targets(rng, model, 15)
        for P, px in zip(pts, pix):
            try:
                s = rp.solve(model, P, px)
            except PointingError:
                continue
            checked += 1
            # the continuous optimum is exact...
            pa, ta = model.angles_from_steps(*s.exact_steps)
            assert np.linalg.norm(model.project(P[None], pa, ta)[0] - px) < 1e-5
            # ...the rounded steps predict what the model says, within half a step through the lens
            seen = model.project_steps(P[None], s.pan_steps, s.tilt_steps)[0]
            assert np.allclose(seen, s.predicted_pixel, atol=1e-9)
            assert math.isclose(s.error_px, np.linalg.norm(seen - px), abs_tol=1e-9)
            assert s.error_px <= quantisation_px(model, P, s.pan, s.tilt) * 1.05 + 1e-9
            assert (s.pan, s.tilt) == pytest.approx(model.angles_from_steps(s.pan_steps, s.tilt_steps))
            assert model.points_cam(P[None], s.pan, s.tilt)[0, 2] > 0
    assert checked > 120


def test_the_principal_point_is_the_default_target():
    rng = np.random.default_rng(SEED + 2)
    model = random_head(rng)
    P = point_at(model, 0.3, 0.1, 4.0)
    a = rp.solve(model, P)
    b = rp.solve(model, P, model.principal_point)
    assert (a.pan_steps, a.tilt_steps) == (b.pan_steps, b.tilt_steps)
    assert np.allclose(a.target_pixel, model.principal_point)


def test_rounding_picks_the_best_neighbour():
    rng = np.random.default_rng(SEED + 3)
    for _ in range(40):
        model = random_head(rng)
        pts, pix = random_targets(rng, model, 1)
        try:
            s = rp.solve(model, pts[0], pix[0])
        except PointingError:
            continue
        fp, ft = math.floor(s.exact_steps[0]), math.floor(s.exact_steps[1])
        errs = {(p, t): np.linalg.norm(model.project_steps(pts[:1], p, t)[0] - pix[0])
                for p in (fp, fp + 1) for t in (ft, ft + 1)}
        assert (s.pan_steps, s.tilt_steps) in errs
        assert s.error_px == pytest.approx(min(errs.values()), abs=1e-9)
        # and never worse than plain rounding of each axis
        assert s.error_px <= errs[(round(s.exact_steps[0]), round(s.exact_steps[1]))] + 1e-12


def test_a_target_behind_needs_pan_plus_pi():
    rng = np.random.default_rng(SEED + 4)
    model = random_head(rng)
    P = point_at(model, math.radians(150), math.radians(5), 5.0)
    limits = steps_limits(model, (-170, 170), (-45, 30))
    s = rp.solve(model, P, limits=limits)
    assert s.branch == "upright"
    assert abs(math.degrees(s.pan) - 150) < 6
    assert s.error_px < quantisation_px(model, P, s.pan, s.tilt) * 1.05
    # the move over the top (the mirrored branch) is longer from (0, 0) even when the tilt allows it...
    wide = steps_limits(model, (-170, 170), (-179, 179))
    assert rp.solve(model, P, limits=wide).branch == "upright"
    # ...but it is the only way when the pan can't turn that far
    f = rp.solve(model, P, limits=steps_limits(model, (-140, 140), (-179, 179)))
    assert f.branch == "flipped"
    assert abs(math.degrees(f.pan) - (150 - 180)) < 6 and abs(math.degrees(f.tilt)) > 150
    assert f.error_px < quantisation_px(model, P, f.pan, f.tilt) * 1.05


def test_a_target_reachable_only_on_one_branch():
    rng = np.random.default_rng(SEED + 5)
    model = random_head(rng)
    P = point_at(model, math.radians(178), math.radians(10), 3.0)
    # the upright branch would need pan ~178 deg: beyond +-160
    s = rp.solve(model, P, limits=steps_limits(model, (-160, 160), (-179, 179)))
    assert s.branch == "flipped"
    with pytest.raises(PointingError, match="within the limits"):
        rp.solve(model, P, limits=steps_limits(model, (-160, 160), (-45, 30)))


def test_limits_that_exclude_the_nearest_branch():
    rng = np.random.default_rng(SEED + 6)
    model = random_head(rng)
    P = point_at(model, math.radians(100), math.radians(10), 6.0)
    hard = steps_limits(model, (-179, 179), (-179, 179))
    near = rp.solve(model, P, limits=hard)
    assert near.branch == "upright" and abs(math.degrees(near.pan) - 100) < 6
    soft = steps_limits(model, (-90, 90), (-179, 179))
    other = rp.solve(model, P, limits=hard, soft_limits=soft)
    assert other.branch == "flipped" and abs(math.degrees(other.pan) + 80) < 6
    assert soft[0][0] <= other.pan_steps <= soft[0][1]
    # from a current position near the flipped pose, that one is nearer even without soft limits
    cur = model.steps_from_angles(math.radians(-80), math.radians(170))
    assert rp.solve(model, P, limits=hard, current_steps=cur).branch == "flipped"
    # soft limits that exclude both: named as soft
    with pytest.raises(PointingError, match="soft limits"):
        rp.solve(model, P, limits=hard, soft_limits=steps_limits(model, (-30, 30), (-30, 30)))


def test_pan_wraps_by_two_pi_to_the_nearest_copy():
    rng = np.random.default_rng(SEED + 7)
    model = random_head(rng)
    P = point_at(model, math.radians(10), 0.0, 5.0)
    limits = steps_limits(model, (-400, 400), (-45, 30))
    here = rp.solve(model, P, limits=limits)
    far = rp.solve(model, P, limits=limits, current_steps=model.steps_from_angles(math.radians(300), 0.0))
    assert math.degrees(far.pan - here.pan) == pytest.approx(360, abs=0.2)
    assert np.linalg.norm(far.predicted_pixel - model.principal_point) < 1.0
    # without limits the wrap nearest the current position is taken
    free = rp.solve(model, P, current_steps=model.steps_from_angles(math.radians(300), 0.0))
    assert math.degrees(free.pan) == pytest.approx(math.degrees(far.pan), abs=0.2)


def test_unreachable_targets_name_the_reason():
    rng = np.random.default_rng(SEED + 8)
    model = random_head(rng, extended=False)
    P = point_at(model, math.radians(90), 0.0, 4.0)
    with pytest.raises(PointingError, match="no solution branch is within the limits"):
        rp.solve(model, P, limits=steps_limits(model, (-10, 10), (-10, 10)))
    with pytest.raises(PointingError, match="outside the 1280x960 image"):
        rp.solve(model, P, pixel=(1500, 10))
    # the optical centre itself
    centre = tf.invert(model.T_cam_world(*model.angles_from_steps(100, -50)))[:3, 3]
    with pytest.raises(PointingError, match="optical centre"):
        rp.solve(model, centre, current_steps=(100, -50))
    R8 = model.T_tilt_cam[:3, :3]
    # camera 10 cm in front of the rotation centre: the rotation centre is behind it at every pose
    ahead = model.copy(T_tilt_cam=tf.T_from_R_t(R8, R8 @ np.array([0, 0, 0.1])))
    with pytest.raises(PointingError, match="behind the camera at every reachable pose"):
        rp.solve(ahead, world_from_base(ahead, np.zeros(3)))
    # camera 10 cm to the side: the optical axis always passes 10 cm from the rotation centre
    aside = model.copy(T_tilt_cam=tf.T_from_R_t(R8, R8 @ np.array([0.1, 0, 0])))
    with pytest.raises(PointingError, match="no pose puts the point on pixel"):
        rp.solve(aside, world_from_base(aside, np.zeros(3)))
    with pytest.raises(PointingError, match="three numbers"):
        rp.solve(model, [1, 2])
    with pytest.raises(PointingError, match="inverted"):
        rp.solve(model, P, limits=((10, -10), (0, 1)))


def test_batch_equals_single():
    rng = np.random.default_rng(SEED + 9)
    model = random_head(rng)
    pts, pix = random_targets(rng, model, 200)
    pix[::17] = (2000, 5)                      # some outside the image
    limits = steps_limits(model, (-160, 160), (-45, 60))
    cur = (123, -45)
    batch = rp.solve_batch(model, pts, pix, current_steps=cur, limits=limits, errors="mask")
    assert 0 < batch.ok.sum() < len(batch)
    for i in range(len(pts)):
        try:
            s = rp.solve(model, pts[i], pix[i], current_steps=cur, limits=limits)
        except PointingError as e:
            assert not batch.ok[i]
            assert batch.reasons[i] == str(e)
            continue
        b = batch.solution(i)
        assert (b.pan_steps, b.tilt_steps, b.branch) == (s.pan_steps, s.tilt_steps, s.branch)
        assert np.allclose(b.predicted_pixel, s.predicted_pixel, atol=1e-7)
        assert b.error_px == pytest.approx(s.error_px, abs=1e-7)
        assert np.allclose(b.exact_steps, s.exact_steps, atol=1e-5)
    bad = int(np.nonzero(~batch.ok)[0][0])
    with pytest.raises(PointingError, match=f"target {bad}:"):
        rp.solve_batch(model, pts, pix, current_steps=cur, limits=limits)


def test_least_squares_fallback_gives_the_same_answer(monkeypatch):
    rng = np.random.default_rng(SEED + 10)
    model = random_head(rng)
    pts, pix = random_targets(rng, model, 30)
    direct = rp.solve_batch(model, pts, pix, errors="mask")
    calls = []
    real = rp._least_squares_fallback
    monkeypatch.setattr(rp, "MAX_GN_ITER", 0)
    monkeypatch.setattr(rp, "_least_squares_fallback", lambda *a: calls.append(1) or real(*a))
    fallback = rp.solve_batch(model, pts, pix, errors="mask")
    single = rp.solve(model, pts[0], pix[0]) if direct.ok[0] else None
    assert len(calls) >= 2 * direct.ok.sum()
    assert np.array_equal(direct.ok, fallback.ok)
    ok = direct.ok
    assert np.array_equal(direct.pan_steps[ok], fallback.pan_steps[ok])
    assert np.array_equal(direct.tilt_steps[ok], fallback.tilt_steps[ok])
    if single is not None:
        assert single.pan_steps == direct.pan_steps[0]


def test_center_target_on_the_board_and_at_a_depth():
    rng = np.random.default_rng(SEED + 11)
    model = random_head(rng)
    # a pose that looks at the board plane (z = 0 of the world) from the front
    model = model.copy(T_base_world=model.T_base_cam(0.0, 0.0) @ tf.T_from_rotvec_t([0.1, -0.05, 0.02],
                                                                                     [-0.5, -0.4, 2.5]))
    px = np.array([300.0, 700.0])
    a0, b0 = model.angles_from_steps(0, 0)
    P = rp.center_target(model, px, 0, 0, plane="board")
    assert abs(P[2]) < 1e-9
    assert np.allclose(model.project(P[None], a0, b0)[0], px, atol=1e-6)
    P2 = rp.center_target(model, px, 0, 0, plane=(np.array([0, 0, 2.0]), 0.0))
    assert np.allclose(P, P2)
    origin, d = rp.ray_world_at(model, px, 0, 0)
    D = rp.center_target(model, px, 0, 0, depth=7.0)
    assert np.linalg.norm(D - origin) == pytest.approx(7.0)
    assert np.allclose(model.project(D[None], a0, b0)[0], px, atol=1e-6)
    s = rp.solve(model, P)
    assert s.error_px <= quantisation_px(model, P, s.pan, s.tilt) * 1.05
    far = rp.center_target(model, px, 0, 0, depth=math.inf)
    assert np.allclose(model.project(far[None], a0, b0)[0], px, atol=1e-6)
    with pytest.raises(PointingError, match="exactly one"):
        rp.center_target(model, px, 0, 0)
    with pytest.raises(PointingError, match="behind the camera"):
        rp.center_target(model, px, 0, 0, plane=(np.array([0, 0, 1.0]), -10.0))
    with pytest.raises(PointingError, match="outside"):
        rp.center_target(model, (-5, 3), 0, 0, depth=1.0)


def test_pixels_where_the_distortion_folds_back_are_refused_and_uncovered_ones_flagged():
    from calibration.coverage import coverage, valid_radius_px
    rng = np.random.default_rng(SEED + 7)
    model = random_head(rng, extended=False).copy(dist=np.array([-0.5, 0.0, 0.0, 0.0, 0.0]))
    model.K[:2, :2] = np.diag([1000.0, 1000.0])
    # r_d(r) = r - 0.5 r^3 peaks at r = 0.816, r_d = 0.544: 544 px out, inside the 1280 x 960 image's corners
    assert valid_radius_px(model) == pytest.approx(544.3, abs=0.5)
    cov = coverage(model, np.array([[model.K[0, 2], model.K[1, 2]]]))
    assert not cov["distortion_monotonic_in_image"] and not cov["ok"] and "invalid" in cov["message"]
    P = world_from_base(model, np.array([0.3, 2.0, 0.2]))
    c = model.principal_point
    with pytest.raises(PointingError, match="stops increasing"):
        rp.solve(model, P, pixel=(5.0, 5.0))
    b = rp.solve_batch(model, np.array([P, P]), np.array([(5.0, 5.0), c + 100]), errors="mask")
    assert list(b.ok) == [False, True] and "stops increasing" in b.reasons[0]
    with pytest.raises(PointingError, match="stops increasing"):
        rp.ray_world_at(model, (5.0, 5.0), 0, 0)
    # detections that reached 200 px: a target 300 px out is solved but flagged, one 100 px out is not
    model.extra["coverage"] = {"max_radius_norm": 0.2}
    s_in, s_out = rp.solve(model, P, pixel=c + (100, 0)), rp.solve(model, P, pixel=c + (300, 0))
    assert not s_in.outside_coverage and s_out.outside_coverage and s_out.as_dict()["outside_coverage"]
    assert s_out.error_px < 1.0
    b = rp.solve_batch(model, np.array([P, P]), np.array([c + (100, 0), c + (300, 0)]))
    assert list(b.outside_coverage) == [False, True] and b.solution(1).outside_coverage
