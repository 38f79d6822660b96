"""Rendering fidelity of the simulated camera: detected corners against the model's projection.

With noise = blur = 0 the corners OpenCV finds must sit where the rig's true
model projects the board's corners (median < 0.1 px), at several head
positions including partial views of the board.
"""

import copy
import math
import time
import tomllib

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from calibration.board import detect
from calibration.transforms import T_from_R_t, Rx
from drivers.sim import camera as cam
from drivers.sim.camera import Renderer
from drivers.sim.motion import SimHead
from drivers.sim.rig import load_rig, rig_from_mapping
from tests.conftest import RIGS

BASE = tomllib.loads((RIGS / "ptu-d46.toml").read_text())

# (d_pan, d_tilt) degrees from the pose that centres the board, and whether the view is partial
POSES = [((0, 0), False), ((5, 3), False), ((25, 0), True), ((-24, 10), True), ((0, 15), True), ((3, -14), True)]


def make_rig(**changes):
    data = copy.deepcopy(BASE)
    for path, value in changes.items():
        table, key = path.split("__")
        data[table][key] = value
    return rig_from_mapping(data)


def centre_pose(rig):
    """Joint angles (radians) that put the board's centre on the principal point."""
    m = rig.model()
    c = np.array([[rig.board.size[0] / 2, rig.board.size[1] / 2, 0.0]])
    return least_squares(lambda a: (m.project(c, a[0], a[1]) - m.principal_point).ravel(), [0.0, 0.0]).x


def errors(rig, img, pan, tilt):
    d = detect(img, rig.board)
    proj = rig.model().project(d.object_points, pan, tilt)
    return d, np.linalg.norm(d.pixels - proj, axis=1)


@pytest.fixture(scope="module")
def clean():
    rig = make_rig(camera__noise=0.0, camera__blur=0.0)
    return rig, Renderer(rig), centre_pose(rig)


@pytest.mark.parametrize("delta,partial", POSES, ids=[f"{p[0][0]}_{p[0][1]}" for p in POSES])
def test_clean_render_matches_model_projection(clean, delta, partial):
    rig, r, a0 = clean
    pan, tilt = a0 + np.radians(delta)
    t0 = time.perf_counter()
    img = r.render(pan, tilt)
    dt = time.perf_counter() - t0
    print(f"render {r.width}x{r.height} in {dt * 1000:.0f} ms")
    assert img.shape == (rig.camera.height, rig.camera.width) and img.dtype == np.uint8
    d, e = errors(rig, img, pan, tilt)
    n_all = len(rig.board.corners_world())
    if partial:
        assert 20 <= len(d) < n_all, f"expected a partial view, got {len(d)} of {n_all} corners"
    else:
        assert len(d) == n_all
    print(f"pose {delta}: {len(d)} corners, median {np.median(e):.4f} px, p95 {np.percentile(e, 95):.4f} px")
    assert np.median(e) < 0.1
    assert np.percentile(e, 95) < 0.15
    assert e.max() < 0.4


def test_partial_views_see_only_corners_inside_the_image(clean):
    rig, r, a0 = clean
    pan, tilt = a0 + np.radians([25, 0])
    d = detect(r.render(pan, tilt), rig.board)
    proj = rig.model().project(rig.board.corners_world(), pan, tilt)
    inside = (proj[:, 0] > 0) & (proj[:, 0] < r.width - 1) & (proj[:, 1] > 0) & (proj[:, 1] < r.height - 1)
    assert inside.sum() < len(proj)
    assert set(d.ids.tolist()) <= set(np.flatnonzero(inside).tolist())


def test_noisy_blurred_render_still_detects_accurately():
    rig = load_rig(RIGS / "ptu-d46.toml")
    assert rig.camera.noise > 0 and rig.camera.blur > 0
    r = Renderer(rig)
    a0 = centre_pose(rig)
    rng = np.random.default_rng(7)
    for delta in [(0, 0), (-24, 10), (3, -14)]:
        pan, tilt = a0 + np.radians(delta)
        d, e = errors(rig, r.render(pan, tilt, rng), pan, tilt)
        assert len(d) >= 40
        print(f"noisy pose {delta}: {len(d)} corners, median {np.median(e):.4f} px, p95 {np.percentile(e, 95):.4f}")
        assert np.median(e) < 0.3


def test_noise_is_seeded_and_has_the_rig_std():
    rig = make_rig(camera__noise=3.0, camera__blur=0.0)
    r = Renderer(rig)
    a = r.render(0.0, 0.0, np.random.default_rng(1))
    b = r.render(0.0, 0.0, np.random.default_rng(1))
    c = r.render(0.0, 0.0, np.random.default_rng(2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    diff = a.astype(float) - r.render_clean(0.0, 0.0)
    assert abs(diff.std() - 3.0) < 0.2


def test_strong_distortion_and_chessboard():
    rig = rig_from_mapping({**copy.deepcopy(BASE), "camera": {**BASE["camera"], "noise": 0.0, "blur": 0.0,
                                                               "dist": [-0.25, 0.09, 0.0012, -0.0015, -0.01]},
                            "board": {"type": "chessboard", "squares": [9, 6], "square_length": 0.1}})
    r = Renderer(rig)
    a0 = centre_pose(rig)
    for delta in [(0, 0), (-9, 4)]:
        pan, tilt = a0 + np.radians(delta)
        img = r.render(pan, tilt)
        # OpenCV's own chessboard finder, independent of our detect()
        found, corners = cv2.findChessboardCornersSB(img, rig.board.corner_grid, flags=cv2.CALIB_CB_ACCURACY)
        assert found
        px = corners.reshape(-1, 2)
        proj = rig.model().project(rig.board.corners_world(), pan, tilt)
        if np.linalg.norm(px[0] - proj[0]) > np.linalg.norm(px[-1] - proj[0]):
            px = px[::-1]
        e = np.linalg.norm(px - proj, axis=1)
        print(f"chessboard, strong distortion, pose {delta}: median {np.median(e):.4f} p95 {np.percentile(e, 95):.4f}")
        assert np.median(e) < 0.05 and np.percentile(e, 95) < 0.1


def test_margin_background_and_no_board(clean):
    rig, r, a0 = clean
    pan, tilt = a0
    img = r.render(pan, tilt)
    m = rig.model()
    sq = rig.board.square_length
    w, h = rig.board.size
    # inside the white margin (a quarter square outside the squared area) and well outside the board
    margin_px, outside_px = m.project(np.array([[-0.25 * sq, h / 2, 0], [-2.0 * sq, h / 2, 0]]), pan, tilt)
    assert abs(int(img[int(round(margin_px[1])), int(round(margin_px[0]))]) - cam.WHITE) <= 2
    assert abs(int(img[int(round(outside_px[1])), int(round(outside_px[0]))]) - cam.BACKGROUND) <= 2
    # looking away: nothing but background, and nothing detected
    away = r.render(pan + math.radians(120), tilt)
    assert np.all(away == cam.BACKGROUND)
    assert len(detect(away, rig.board)) == 0


def test_horizon_in_view_renders_background_beyond_it(clean):
    rig, r, _ = clean
    # camera 1 m in front of the board's plane... but looking almost along it: the horizon crosses the image
    T_cam_world = T_from_R_t(Rx(math.radians(-80.0)), [-0.7, -0.5, 1.0])
    img = r._render_T(T_cam_world)
    assert np.isfinite(img).all()
    # rays above the horizon never meet the plane: pure background there
    xy = r._xy[1:-1, 1:-1]
    M = np.linalg.inv(T_cam_world[:3][:, [0, 1, 3]])
    w = M[2, 0] * xy[..., 0] + M[2, 1] * xy[..., 1] + M[2, 2]
    assert (w <= 0).any() and (w > 0).any()
    assert np.all(img[w <= -1e-3] == cam.BACKGROUND)


class FakeClock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def test_settle_jitter_and_motion_blur():
    rig = make_rig(camera__noise=0.0, camera__blur=0.0, head__settle_s=0.2)
    r = Renderer(rig)
    clock = FakeClock()
    head = SimHead(rig.head, clock=clock)
    a0 = centre_pose(rig)
    steps = np.array(rig.model().steps_from_angles(*a0))
    head.pan.set_position(steps[0] - 500)
    head.tilt.set_position(steps[1])
    head.pan.move_to(steps[0])
    t_end = clock.t + head.pan.duration(500)
    exact = r.render(*head.angles(t_end + 1.0))

    # moving: smeared along the motion, so the image is softer than the still one
    clock.t = t_end - 0.5 * head.pan.duration(500)
    assert head.moving()
    moving = r.render_head(head)
    still_there = r.render(*head.angles())
    grad = lambda im: np.abs(np.diff(im.astype(float), axis=1)).mean()
    assert grad(moving) < 0.8 * grad(still_there)

    # just stopped: rings (a different image, corners off by a fraction of a pixel to a few pixels)
    clock.t = t_end + 0.01
    assert not head.moving() and 0.0 < head.idle_for() < 0.02
    ringing = r.render_head(head)
    assert not np.array_equal(ringing, exact)
    d, e = errors(rig, ringing, *head.angles())
    assert len(d) > 50 and 0.05 < np.median(e) < 3.0

    # settled: exactly the still render
    clock.t = t_end + 0.25
    assert np.array_equal(r.render_head(head), exact)


def test_render_time_is_printed():
    rig = load_rig(RIGS / "ptu-d46.toml")
    r = Renderer(rig)
    a0 = centre_pose(rig)
    r.render(*a0)
    times = []
    for k in range(3):
        t0 = time.perf_counter()
        r.render(a0[0] + 0.01 * k, a0[1], np.random.default_rng(k))
        times.append(time.perf_counter() - t0)
    print(f"render {r.width}x{r.height} with blur and noise: best {min(times) * 1000:.0f} ms")
    assert min(times) < 2.0   # generous: the machine is shared; the target is well under 0.5 s
