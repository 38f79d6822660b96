"""Triangulation from several calibrated heads sharing the board's world frame.

Synthetic heads: the example FLIR rig and copies of it carried round the board (one world), each
with the parameter covariance its calibration would report (calibration.synthetic_heads). World
points off the board, each head aimed near it, pixels projected by the truth plus noise, and
triangulated through calibrations drawn from those covariances.
"""

import numpy as np
import pytest
from scipy.stats import chi2

from calibration import refine
from calibration import synthetic_heads as sh
from calibration import epipolar
from calibration import head_views as hv
from calibration import triangulation as tr
from calibration.errors import ConfigError, PointingError
from calibration.reposition import solve, solve_batch
from calibration.result import result_from_model
from calibration.transforms import rotvec_t_from_T
from drivers.sim.rig import load_rig
from tests.conftest import RIGS

Q68, Q95 = chi2.ppf(0.6827, 3), chi2.ppf(0.9545, 3)
BOARD_CENTRE = np.array([0.7, 0.5, 0.0])


@pytest.fixture(scope="module")
def world():
    rig = load_rig(RIGS / "ptu-d46.toml")
    a = rig.model()
    # b: another lens, carried 35 deg round the board; c: 30 deg the other way, 10 cm higher
    b = sh.moved_about(a.copy(K=np.array([[1250.0, 0, 630.0], [0, 1252.0, 490.0], [0, 0, 1]]),
                              dist=np.array([-0.15, 0.08, 4e-4, -3e-4, 0.0])), np.radians(35), BOARD_CENTRE)
    c = sh.moved_about(a, np.radians(-30), BOARD_CENTRE, shift_world=[0.0, -0.1, 0.0])
    models = {"a": a, "b": b, "c": c}
    covs = {k: sh.calibration_covariance(m, rig.board, seed=i) for i, (k, m) in enumerate(models.items())}
    return rig, models, covs


def scene(models, n, rng, sigma):
    """n world points between the heads and the board, each head aimed near it: (points, steps, pixels)."""
    P = np.column_stack([rng.uniform(0.0, 1.4, n), rng.uniform(0.0, 1.0, n), rng.uniform(-1.4, -0.2, n)])
    steps, pixels = [], []
    for m in models:
        target = m.principal_point + rng.uniform(-350, 350, (n, 2)) * [1.0, 0.7]
        sol = solve_batch(m, P, target, errors="raise")
        s = np.column_stack([sol.pan_steps, sol.tilt_steps]).astype(float)
        steps.append(s)
        pixels.append(tr.pixels_at_steps(m, P, s) + rng.normal(0.0, sigma, (n, 2)))
    return P, np.stack(steps, 1), np.stack(pixels, 1)


def coverage(world, names, *, sigma=0.3, draws=60, per_draw=25, seed=0, calibrated=True, propagate=True):
    """Mahalanobis distances^2 of the truths, and the chi-square statistics, over draws of the calibrations."""
    _, models, covs = world
    rng = np.random.default_rng(seed)
    m2, stats = [], []
    for _ in range(draws):
        views = []
        for k in names:
            est = sh.draw_calibration(models[k], covs[k], rng) if calibrated else models[k]
            views.append(hv.View(k, est, sigma, covs[k] if propagate else None))
        P, steps, pix = scene([models[k] for k in names], per_draw, rng, sigma)
        pts = tr.triangulate_points(views, pix, steps)
        m2.append(pts.mahalanobis2(P))
        stats.append(pts.chi2)
    return np.concatenate(m2), np.concatenate(stats)


# -- the pieces --------------------------------------------------------------------------------------

def test_projection_jacobian_matches_the_model_and_finite_differences():
    rng = np.random.default_rng(3)
    K = np.array([[1100.0, 0.5, 640.0], [0, 1090.0, 470.0], [0, 0, 1]])
    dist = np.array([-0.2, 0.1, 1e-3, -2e-3, -0.02])
    P = np.column_stack([rng.uniform(-0.5, 0.5, 20), rng.uniform(-0.4, 0.4, 20), rng.uniform(1, 3, 20)])
    uv, J = tr.project_and_jacobian(P, K, dist)
    from calibration.model import project_cam
    assert np.allclose(uv, project_cam(P, K, dist), atol=1e-9)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (project_cam(P + e, K, dist) - project_cam(P - e, K, dist)) / (2 * h)
        assert np.allclose(J[:, :, i], fd, rtol=1e-6, atol=1e-4)


def test_each_parameter_is_changed_exactly_as_refine_unpacks_it(world):
    _, models, _ = world
    m = models["b"].copy(tilt_axis_offset=0.01, tilt_axis_skew=0.003)
    names = refine.layout(fix_k3=False, extended=True)
    x = refine.pack(m, names)
    rot = {"T8": rotvec_t_from_T(m.T_tilt_cam)[0], "T6": rotvec_t_from_T(m.T_base_world)[0]}
    for i, name in enumerate(names):
        xi = x.copy()
        xi[i] += 1e-3
        ours, theirs = tr._with_parameter(m, name, xi[i], rot), refine.unpack(xi, names, m)
        for attr in ("K", "dist", "T_tilt_cam", "T_base_world", "pan_scale", "tilt_scale", "tilt_axis_offset",
                     "tilt_axis_skew"):
            assert np.allclose(getattr(ours, attr), getattr(theirs, attr), atol=1e-12), (name, attr)


def test_the_heads_share_one_world(world):
    _, models, _ = world
    centres = [sh.camera_centre_world(m) for m in models.values()]
    # all in front of the board (z < 0), a metre or more apart
    assert all(c[2] < -1.0 for c in centres)
    assert min(np.linalg.norm(centres[i] - centres[j]) for i in range(3) for j in range(i + 1, 3)) > 1.0
    # and each sees the board centre when pointed at it
    for m in models.values():
        s = solve(m, BOARD_CENTRE)
        assert s.error_px < 1.0


# -- the estimate --------------------------------------------------------------------------------------

@pytest.mark.parametrize("names", [("a", "b"), ("a", "b", "c")])
def test_exact_pixels_give_the_point_exactly(world, names):
    _, models, _ = world
    rng = np.random.default_rng(1)
    P, steps, pix = scene([models[k] for k in names], 40, rng, sigma=0.0)
    views = [hv.View(k, models[k], 0.3) for k in names]
    pts = tr.triangulate_points(views, pix, steps)
    assert np.abs(pts.world - P).max() < 1e-9
    assert np.abs(pts.residuals).max() < 1e-6 and pts.chi2.max() < 1e-9
    assert pts.dof == 2 * len(names) - 3 and (pts.iterations <= 6).all()


def test_the_optimum_minimises_the_reprojection_error_not_the_ray_distance(world):
    _, models, _ = world
    rng = np.random.default_rng(2)
    P, steps, pix = scene([models["a"], models["b"]], 200, rng, sigma=1.0)
    views = [hv.View("a", models["a"], 1.0), hv.View("b", models["b"], 1.0)]
    pts = tr.triangulate_points(views, pix, steps)

    def cost(X):
        return sum(np.sum((pix[:, h] - tr.pixels_at_steps(v.model, X, steps[:, h])) ** 2, axis=1)
                   for h, v in enumerate(views))
    c_opt, c_lin = cost(pts.world), cost(pts.linear)
    assert (c_opt <= c_lin + 1e-9).all() and np.mean(c_lin - c_opt) > 1e-3
    # a stationary point: nudging any coordinate by 0.1 mm only raises the cost
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-4
        assert (cost(pts.world + e) >= c_opt - 1e-9).all() and (cost(pts.world - e) >= c_opt - 1e-9).all()


@pytest.mark.parametrize("names", [("a", "b"), ("a", "b", "c")])
def test_the_truth_lies_within_the_reported_uncertainty_as_often_as_it_says(world, names):
    # pixel noise 0.3 px and every calibration drawn from its own covariance: 1500 points
    m2, stats = coverage(world, names)
    assert np.isfinite(m2).all()
    assert 0.64 < np.mean(m2 < Q68) < 0.72
    assert 0.935 < np.mean(m2 < Q95) < 0.965
    # the residual statistic is chi-square with 2H - 3 dof: its mean, and few beyond the 99.9 % limit
    dof = 2 * len(names) - 3
    assert np.mean(stats) == pytest.approx(dof, rel=0.12)
    assert np.mean(stats > chi2.ppf(0.999, dof)) < 0.005


def test_pixel_noise_alone_is_covered_too(world):
    m2, _ = coverage(world, ("a", "c"), sigma=1.0, draws=10, per_draw=150, calibrated=False, propagate=False)
    assert 0.64 < np.mean(m2 < Q68) < 0.72 and 0.935 < np.mean(m2 < Q95) < 0.965


def test_leaving_the_calibrations_out_of_the_covariance_overstates_the_confidence(world):
    # the same calibration errors, propagated or not: without them the truth falls outside far too often
    m2, _ = coverage(world, ("a", "b"), sigma=0.1, draws=30, per_draw=25, propagate=False)
    m2_full, _ = coverage(world, ("a", "b"), sigma=0.1, draws=30, per_draw=25, propagate=True)
    assert np.mean(m2 < Q95) < 0.8 < np.mean(m2_full < Q95)


def test_one_point_with_its_answer(world):
    _, models, covs = world
    rng = np.random.default_rng(5)
    P, steps, pix = scene([models["a"], models["b"], models["c"]], 1, rng, sigma=0.3)
    views = [hv.View(k, models[k], 0.3, covs[k]) for k in "abc"]
    t = tr.triangulate(views, pix[0], steps[0])
    d = t.as_dict()
    assert list(d)[:4] == ["world", "covariance", "residuals_px", "method"]
    assert np.linalg.norm(np.array(d["world"]) - P[0]) < 5 * np.sqrt(np.trace(t.covariance))
    assert len(d["residuals_px"]) == 3 and d["dof"] == 3 and d["heads"] == ["a", "b", "c"]
    assert d["calibration_uncertainty"] == ["covariance"] * 3
    C = np.array(d["covariance"])
    assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert np.allclose(C, np.array(d["covariance_pixels"]) + np.array(d["covariance_calibration"]))
    assert all(1.0 < r < 3.5 for r in d["ranges_m"])


# -- refusals ------------------------------------------------------------------------------------------

def _views(models, names, sigma=0.3):
    return [hv.View(k, models[k], sigma) for k in names]


def _aimed(models, names, X):
    """Steps centring X in each head, and X's exact pixels there."""
    steps = np.array([[solve(models[k], X).pan_steps, solve(models[k], X).tilt_steps] for k in names], float)
    pix = np.array([tr.pixels_at_steps(models[k], X[None], steps[i])[0] for i, k in enumerate(names)])
    return steps, pix


def test_nearly_parallel_rays_are_refused(world):
    _, models, _ = world
    # heads ~1.1 m apart, a point 80 m away: the rays cross at ~0.8 deg
    X = np.array([0.7, 0.5, -2.0]) + 80.0 * np.array([0.0, 0.0, 1.0])
    steps, pix = _aimed(models, "ab", X)
    with pytest.raises(PointingError, match=r"heads a and b are nearly parallel .* less than 1 deg"):
        tr.triangulate(_views(models, "ab"), pix, steps)
    # the same rays with a looser threshold give the point, with a long, thin ellipsoid
    t = tr.triangulate(_views(models, "ab"), pix, steps, min_angle_deg=0.5)
    assert np.linalg.norm(t.world - X) < 1e-6
    assert np.sqrt(np.linalg.eigvalsh(t.covariance)[-1]) > 20 * np.sqrt(np.linalg.eigvalsh(t.covariance)[0])


def test_rays_meeting_behind_a_camera_are_refused(world):
    _, models, _ = world
    a, b = models["a"], models["b"]
    ca = sh.camera_centre_world(a)
    behind = ca + np.array([0.3, 0.0, -0.8])        # behind head a (the board is at +z), in front of b
    ahead = ca - (behind - ca)                      # a's ray through `behind`, seen forwards
    sa = solve(a, ahead)
    sb = solve(b, behind)
    steps = np.array([[sa.pan_steps, sa.tilt_steps], [sb.pan_steps, sb.tilt_steps]], float)
    pix = np.array([tr.pixels_at_steps(a, ahead[None], steps[0])[0], tr.pixels_at_steps(b, behind[None], steps[1])[0]])
    assert np.isfinite(pix).all()
    with pytest.raises(PointingError, match=r"meet behind head a\b"):
        tr.triangulate(_views(models, "ab"), pix, steps)


def test_rays_that_miss_each_other_are_refused_and_a_shift_along_the_epipolar_line_is_not(world):
    _, models, _ = world
    X = np.array([0.5, 0.4, -0.8])
    steps, pix = _aimed(models, "ab", X)
    curve, _, _ = epipolar.epipolar_curve(models["a"], pix[0], steps[0], models["b"], steps[1], near=0.3, far=10.0)
    i = np.nanargmin(np.linalg.norm(curve - pix[1], axis=1))
    tangent = curve[i + 1] - curve[i - 1]
    tangent /= np.linalg.norm(tangent)
    normal = np.array([-tangent[1], tangent[0]])
    along = pix.copy()
    along[1] += 15.0 * tangent               # another depth: still one point
    t = tr.triangulate(_views(models, "ab"), along, steps)
    assert t.chi2 < 1.0 and np.linalg.norm(t.world - X) > 0.01
    off = pix.copy()
    off[1] += 3.0 * normal                   # 3 px off the epipolar curve, noise 0.3 px
    with pytest.raises(PointingError, match=r"heads a and b miss each other .*chi-square"):
        tr.triangulate(_views(models, "ab"), off, steps)
    # the same miss within a click's noise (5 px) passes
    assert tr.triangulate(_views(models, "ab", sigma=5.0), off, steps).chi2 < chi2.ppf(0.999, 1)
    # with three heads the refusal names them all, the worst first
    steps3, pix3 = _aimed(models, "abc", X)
    pix3[2] += [8.0, -6.0]
    with pytest.raises(PointingError, match=r"residuals c [0-9.]+ px"):
        tr.triangulate(_views(models, "abc"), pix3, steps3)


def test_bad_pixels_and_too_few_heads_are_refused(world):
    _, models, _ = world
    steps, pix = _aimed(models, "ab", np.array([0.5, 0.4, -0.8]))
    out = pix.copy()
    out[1] = [1500.0, 100.0]
    with pytest.raises(PointingError, match=r"pixel of head b is outside its image"):
        tr.triangulate(_views(models, "ab"), out, steps)
    with pytest.raises(ConfigError, match="two or more"):
        tr.triangulate(_views(models, "a"), pix[:1], steps[:1])
    with pytest.raises(ConfigError):
        tr.triangulate(_views(models, "ab"), pix[:1], steps)
    with pytest.raises(ConfigError, match="sigma_px"):
        tr.triangulate([hv.View("a", models["a"], 0.0), hv.View("b", models["b"], 0.3)], pix, steps)


# -- what the calibration result gives -----------------------------------------------------------------

def test_views_from_calibration_results(world):
    _, models, covs = world
    m = models["a"]
    full = result_from_model(m, rms_px=0.28, stations=25, covariance=sh.covariance_field(covs["a"]))
    v = hv.view_from_result("a", m, full)
    assert v.sigma_px == hv.PIXEL_NOISE_PX["detection"] and v.calibration.source == "covariance"
    assert hv.view_from_result("a", m, full, source="click").sigma_px == hv.PIXEL_NOISE_PX["click"]
    noisy = result_from_model(m, rms_px=4.0, stations=25)   # a calibration noisier than the pixel's source
    assert hv.view_from_result("a", m, noisy).sigma_px == pytest.approx(4.0 / np.sqrt(2))
    with pytest.raises(ConfigError, match="pixel_source"):
        hv.view_from_result("a", m, full, source="tap")
    assert v.calibration.names == covs["a"].names and np.allclose(v.calibration.matrix, covs["a"].matrix)
    std = dict(zip(covs["a"].names, covs["a"].std))
    sig = result_from_model(m, rms_px=0.0, stations=25, uncertainty={
        "fx": std["fx"], "fy": std["fy"], "cx": std["cx"], "cy": std["cy"], "pan_scale": std["pan_scale"],
        "tilt_scale": std["tilt_scale"], "T_tilt_cam_rotvec": [std[f"T8_r{i}"] for i in range(3)],
        "T_tilt_cam_t": [std[f"T8_t{i}"] for i in range(3)], "T_base_world_rotvec": [std[f"T6_r{i}"] for i in range(3)],
        "T_base_world_t": [std[f"T6_t{i}"] for i in range(3)], "correlation_t8_scale": 0.1})
    v = hv.view_from_result("a", m, sig)
    assert v.sigma_px == hv.PIXEL_NOISE_PX["detection"] and v.calibration.source == "sigmas"
    assert len(v.calibration.names) == 18
    assert np.allclose(np.diag(v.calibration.matrix), [std[n] ** 2 for n in v.calibration.names])
    assert hv.view_from_result("a", m, result_from_model(m, rms_px=0.2, stations=3)).calibration is None
    assert hv.view_from_result("a", m, full, sigma_px=2.0).sigma_px == 2.0
    with pytest.raises(ConfigError, match="sigma_px"):
        hv.view_from_result("a", m, full, sigma_px=-1.0)
    bad = dict(full, covariance={"parameters": ["fx", "bogus"], "matrix": [[1, 0], [0, 1]]})
    with pytest.raises(ConfigError, match="bogus"):
        hv.parameter_covariance(bad)
    with pytest.raises(ConfigError, match="2x2"):
        hv.parameter_covariance(dict(full, covariance={"parameters": ["fx", "fy"], "matrix": [[1.0]]}))


def test_sigmas_alone_overstate_the_uncertainty_of_correlated_parameters(world):
    _, models, covs = world
    rng = np.random.default_rng(9)
    P, steps, pix = scene([models["a"], models["b"]], 20, rng, sigma=0.1)
    diag = {k: hv.ParameterCovariance(covs[k].names, np.diag(np.diag(covs[k].matrix)), "sigmas") for k in "ab"}
    full = tr.triangulate_points([hv.View(k, models[k], 0.1, covs[k]) for k in "ab"], pix, steps)
    only = tr.triangulate_points([hv.View(k, models[k], 0.1, diag[k]) for k in "ab"], pix, steps)
    assert np.median(np.trace(only.covariance_calibration, axis1=1, axis2=2)
                     / np.trace(full.covariance_calibration, axis1=1, axis2=2)) > 1.5


def polyline_distance(line, p):
    a, b = line[:-1], line[1:]
    t = np.clip(np.einsum("ni,ni->n", p - a, b - a) / np.einsum("ni,ni->n", b - a, b - a), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * (b - a) - p, axis=1)))


# -- the other head's view of a ray --------------------------------------------------------------------

def test_the_epipolar_curve_passes_through_the_point_and_bends_with_the_distortion(world):
    _, models, _ = world
    a, b = models["a"], models["b"].copy(dist=np.array([-0.35, 0.15, 0.0, 0.0, 0.0]))
    X = np.array([0.5, 0.4, -0.8])
    sa, sb = solve(a, X, np.array([300.0, 250.0])), solve(b, X, np.array([900.0, 700.0]))
    steps_a, steps_b = (sa.pan_steps, sa.tilt_steps), (sb.pan_steps, sb.tilt_steps)
    pa = tr.pixels_at_steps(a, X[None], steps_a)[0]
    pb = tr.pixels_at_steps(b, X[None], steps_b)[0]
    curve, depths, pts = epipolar.epipolar_curve(a, pa, steps_a, b, steps_b, near=0.2, far=np.inf, samples=400)
    assert curve.shape == (400, 2) and depths[0] == pytest.approx(0.2) and np.isinf(depths[-1])
    assert np.all(np.diff(1.0 / depths) < 0)
    ok = np.isfinite(curve).all(axis=1)
    seg = curve[ok]
    assert polyline_distance(seg, pb) < 0.05
    # every sample is on a's ray
    ca = sh.camera_centre_world(a, *steps_a)
    ray = (X - ca) / np.linalg.norm(X - ca)
    off = np.cross(pts - ca, ray)
    assert np.abs(off).max() < 1e-6 * max(1.0, np.abs(pts).max())
    # through b's distortion the image of the line is curved: its middle leaves the chord by pixels
    inside = seg[(seg[:, 0] > 0) & (seg[:, 0] < 1280) & (seg[:, 1] > 0) & (seg[:, 1] < 960)]
    chord = inside[-1] - inside[0]
    n = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
    assert np.abs((inside - inside[0]) @ n).max() > 3.0
    # without distortion the same curve is straight
    b0 = b.copy(dist=np.zeros(5))
    flat, _, _ = epipolar.epipolar_curve(a, pa, steps_a, b0, steps_b, near=0.2, far=np.inf, samples=50)
    flat = flat[np.isfinite(flat).all(axis=1)]
    n0 = np.array([-(flat[-1] - flat[0])[1], (flat[-1] - flat[0])[0]]) / np.linalg.norm(flat[-1] - flat[0])
    assert np.abs((flat - flat[0]) @ n0).max() < 1e-6


def test_aim_along_ray_centres_the_working_range_in_the_other_head(world):
    _, models, _ = world
    a, b = models["a"], models["b"]
    X = np.array([0.5, 0.4, -0.8])
    sa = solve(a, X)
    steps_a = (sa.pan_steps, sa.tilt_steps)
    pa = tr.pixels_at_steps(a, X[None], steps_a)[0]
    near, far = 0.5, 3.0
    aim = epipolar.aim_along_ray(a, pa, steps_a, b, (0, 0), near=near, far=far)
    sb = solve(b, aim)
    ends = np.array([epipolar.epipolar_curve(a, pa, steps_a, b, (sb.pan_steps, sb.tilt_steps), near=near, far=far,
                                       samples=2)[0]])[0]
    pp = b.principal_point
    assert np.isfinite(ends).all()
    # the two ends sit about equally far either side of the image centre
    r = np.linalg.norm(ends - pp, axis=1)
    assert abs(r[0] - r[1]) < 0.1 * r.max()
    assert np.dot(ends[0] - pp, ends[1] - pp) < 0
    with pytest.raises(ConfigError):
        epipolar.aim_along_ray(a, pa, steps_a, b, (0, 0), near=2.0, far=1.0)
