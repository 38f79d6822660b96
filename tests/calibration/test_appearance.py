"""calibration.appearance on synthetic images: a textured patch on a textured background, the background moved
by a known rotation homography (the head turning) and the patch by that plus its own translation."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibration.appearance import (RegionFollower, apply_homography, homography_pix1_pix0, rotation_cam1_cam0)
from calibration.errors import ConfigError
from calibration.model import HeadModel

W, H = 640, 480
K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
SIDE = 64


def texture(seed: int, shape=(H, W), blur=2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), blur)
    t = (t - t.mean()) / t.std() * 45 + 128
    return np.clip(t, 0, 255).astype(np.uint8)


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


BACKGROUND, PATCH = texture(1), texture(2, (64, 64), blur=1.5)
CENTRE0 = np.array([300.0, 250.0])


def frames(H_head: np.ndarray, own_px, noise=2.0, seed=0, patch1=PATCH):
    """(frame0, frame1, true centre in frame1): the patch (SIDE x SIDE at CENTRE0 in frame 0; ``patch1`` in
    frame 1) moves by the head's homography and then by ``own_px``; the background by the head's homography."""
    rng = np.random.default_rng(seed)
    x0, y0 = (CENTRE0 - SIDE / 2 + 0.5).astype(int)

    def pasted(img, p):
        out = img.copy()
        out[y0:y0 + SIDE, x0:x0 + SIDE] = p
        return out
    mask0 = pasted(np.zeros((H, W), np.uint8), 255)
    frame0 = pasted(BACKGROUND, PATCH)
    A = np.array([[1, 0, own_px[0]], [0, 1, own_px[1]], [0, 0, 1]]) @ H_head
    bg1 = cv2.warpPerspective(BACKGROUND, H_head, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    fg1 = cv2.warpPerspective(pasted(BACKGROUND, patch1), A, (W, H), flags=cv2.INTER_LINEAR)
    m1 = cv2.warpPerspective(mask0, A, (W, H), flags=cv2.INTER_LINEAR).astype(np.float32) / 255
    frame1 = m1 * fg1 + (1 - m1) * bg1

    def noisy(f):
        return np.clip(f + rng.normal(0, noise, f.shape), 0, 255).astype(np.uint8)
    return noisy(frame0.astype(np.float32)), noisy(frame1), apply_homography(A, CENTRE0)


HEAD = homography_pix1_pix0(K, rot_y(-9.0) @ rot_x(1.5))   # ~95 px left, ~16 px down: a fast pan between frames
OWN = (9.0, -4.0)


def test_the_homography_of_a_rotating_camera_moves_far_points_as_the_head_model_projects_them():
    model = HeadModel(K=K, dist=np.zeros(5), image_size=(W, H), pan_scale=math.radians(0.05),
                      tilt_scale=math.radians(0.05), T_tilt_cam=np.eye(4), T_base_world=np.eye(4))
    s0, s1 = (100.0, -40.0), (220.0, 10.0)
    far = 1.0e6 * np.array([[0.1, 0.05, 1.0], [-0.2, 0.1, 1.0], [0.05, -0.15, 1.0]])
    pan0, tilt0 = model.angles_from_steps(*s0)
    # far points straight ahead of the camera at s0, in the world frame
    T_world_cam0 = np.linalg.inv(model.T_cam_world(pan0, tilt0))
    world = far @ T_world_cam0[:3, :3].T + T_world_cam0[:3, 3]
    px0, px1 = model.project_steps(world, *s0), model.project_steps(world, *s1)
    Hm = homography_pix1_pix0(K, rotation_cam1_cam0(model, s0, s1))
    assert np.abs(px1 - px0).max() > 20                      # the head did turn
    assert np.allclose(apply_homography(Hm, px0), px1, atol=1e-3)


def test_a_patch_moved_by_the_heads_rotation_and_its_own_motion_is_found_with_the_motion_removed():
    f0, f1, truth = frames(HEAD, OWN)
    follower = RegionFollower(f0, CENTRE0, SIDE)
    found = follower.step(f1, HEAD)
    assert not found.lost, found.reason
    assert np.linalg.norm(found.centre - truth) < 0.5, (found.centre, truth)
    # the prediction is the head's part only: the patch's own motion is what was found beyond it
    assert np.allclose(found.predicted, apply_homography(HEAD, CENTRE0))
    assert found.confidence > 0.6 and found.agreeing >= found.features / 2 and found.ncc > 0.8
    assert np.allclose(follower.centre, found.centre)


def test_without_the_heads_motion_removed_the_same_jump_is_not_followed():
    f0, f1, truth = frames(HEAD, OWN)
    found = RegionFollower(f0, CENTRE0, SIDE).step(f1, None)
    # 85 px in all: the features' search does not agree on it, and it is more than a region's side away
    assert found.agreeing < found.features / 2
    assert found.lost or np.linalg.norm(found.centre - truth) > 3, found


def test_a_patch_replaced_by_something_else_is_lost_and_the_prediction_said():
    f0, f1, _ = frames(HEAD, OWN, patch1=texture(3, (SIDE, SIDE)))
    found = RegionFollower(f0, CENTRE0, SIDE).step(f1, HEAD)
    assert found.lost and found.confidence == 0 and "features agree" in found.reason
    assert np.allclose(found.centre, apply_homography(HEAD, CENTRE0))


def test_a_lost_region_is_found_again_from_the_last_good_frame():
    f0, f1, truth = frames(HEAD, OWN)
    follower = RegionFollower(f0, CENTRE0, SIDE)
    blank = np.full_like(f1, 128)
    assert follower.step(blank, HEAD).lost
    assert np.allclose(follower.centre, CENTRE0)              # the reference is still frame 0
    found = follower.step(f1, HEAD)                          # frame 1, predicted from frame 0 as before
    assert not found.lost and np.linalg.norm(found.centre - truth) < 0.5


def test_a_still_region_does_not_drift_over_many_noisy_frames_and_follows_a_slow_change_of_look():
    f0, _, _ = frames(np.eye(3), (0, 0))
    follower = RegionFollower(f0, CENTRE0, SIDE)
    rng = np.random.default_rng(5)
    for k in range(15):
        # the light brightens slowly (40 % over the run): the template must follow it, the centre must not move
        lit = f0.astype(np.float32) * (1 + 0.027 * k) + rng.normal(0, 3.0, f0.shape)
        found = follower.step(np.clip(lit, 0, 255).astype(np.uint8), np.eye(3))
        assert not found.lost, (k, found.reason)
    assert np.linalg.norm(found.centre - CENTRE0) < 0.3, found.centre
    assert found.ncc > 0.9


@pytest.mark.parametrize("centre, size, key", [((700.0, 100.0), 64, "pixel"), ((-1.0, 100.0), 64, "pixel"),
                                                ((300.0, 250.0), 4, "size_px"), ((300.0, 250.0), 600, "size_px")])
def test_a_region_outside_the_image_or_of_no_size_is_refused_naming_the_field(centre, size, key):
    with pytest.raises(ConfigError) as e:
        RegionFollower(BACKGROUND, centre, size)
    assert e.value.key == key and key in str(e.value)


def test_a_blank_region_is_refused():
    img = BACKGROUND.copy()
    img[200:300, 250:350] = 90
    with pytest.raises(ConfigError, match="blank") as e:
        RegionFollower(img, CENTRE0, SIDE)
    assert e.value.key == "pixel"


def test_a_region_moving_steadily_is_searched_for_where_its_own_rate_takes_it():
    """40 px a frame with the head still; after a blank frame the region is 80 px from where it was last found,
    beyond the search about a still prediction, and found where its rate carried it."""
    step = np.array([40.0, 0.0])

    def frame(k, seed):
        return frames(np.eye(3), k * step, seed=seed)[1], CENTRE0 + k * step

    f0, _, _ = frames(np.eye(3), (0, 0))
    for with_times in (True, False):
        follower = RegionFollower(f0, CENTRE0, SIDE, 0.0 if with_times else None)
        for k in (1, 2):
            img, truth = frame(k, k)
            found = follower.step(img, np.eye(3), 0.25 * k if with_times else None)
            assert not found.lost and np.linalg.norm(found.centre - truth) < 0.5, (with_times, k, found)
        assert follower.step(np.full_like(f0, 128), np.eye(3), 0.75 if with_times else None).lost
        img, truth = frame(4, 4)
        found = follower.step(img, np.eye(3), 1.0 if with_times else None)
        if with_times:
            assert not found.lost and np.linalg.norm(found.centre - truth) < 0.5, found
            assert np.allclose(follower.rate_px_s, step / 0.25, atol=2.0)
        else:
            assert found.lost or np.linalg.norm(found.centre - truth) > 3, found
