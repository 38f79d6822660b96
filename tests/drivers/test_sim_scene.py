"""The simulated camera's textured surroundings (rig ``[scene]``): keys, geometry, and the board over it."""

import cv2
import numpy as np
import pytest

from calibration.board import detect
from calibration.errors import ConfigError
from drivers.sim import scene
from drivers.sim.camera import BACKGROUND, Renderer
from drivers.sim.rig import rig_from_mapping
from tests.small_rigs import small_rig, small_rig_table


def test_scene_keys_are_read_and_nonsense_is_refused_by_name():
    assert small_rig().scene.texture is False
    r = small_rig(scene={"texture": True, "seed": 3, "distance": 80.0})
    assert (r.scene.texture, r.scene.seed, r.scene.distance) == (True, 3, 80.0)
    assert small_rig(scene={"texture": True, "distance": float("inf")}).scene.distance == float("inf")
    for table, key in (({"texture": 1}, "scene.texture"), ({"colour": "red"}, "scene.colour"),
                       ({"distance": 0.5}, "scene.distance"), ({"distance": float("nan")}, "scene.distance"),
                       ({"seed": -1}, "scene.seed"), ({"seed": 1.5}, "scene.seed")):
        with pytest.raises(ConfigError) as e:
            small_rig(scene=table)
        assert e.value.key == key and key in str(e.value)
    with pytest.raises(ConfigError) as e:
        rig_from_mapping({**small_rig_table(), "scene": 3})
    assert e.value.key == "scene"


def test_without_a_texture_the_render_is_the_board_on_the_grey_wall():
    """``[scene] texture = false`` (or no [scene]) renders exactly what a rig without scenes did."""
    plain = Renderer(small_rig(noise=0.0, blur=0.0))
    off = Renderer(small_rig(noise=0.0, blur=0.0, scene={"texture": False, "seed": 9}))
    assert off.scene is None
    for pan, tilt in ((0.0, 0.0), (0.3, -0.1), (1.6, 0.0)):
        assert np.array_equal(plain.render(pan, tilt), off.render(pan, tilt))
    assert np.all(plain.render(1.6, 0.0) == BACKGROUND)


def test_texture_is_seeded_seamless_and_detailed():
    a = scene.environment_texture(1, 1024)
    assert a.shape == (512, 1024) and a.dtype == np.uint8 and not a.flags.writeable
    assert scene.environment_texture(1, 1024) is a                      # cached
    b = scene.environment_texture(2, 1024)
    assert np.mean(np.abs(a.astype(int) - b)) > 20                       # another seed, another scene
    assert a.std() > 30 and scene.DARK <= a.min() and a.max() <= scene.LIGHT
    # across the seam at azimuth +-pi the columns continue like any neighbouring pair
    seam = np.abs(a[:, 0].astype(int) - a[:, -1]).mean()
    inner = np.mean([np.abs(a[:, k].astype(int) - a[:, k + 1]).mean() for k in range(100, 1000, 50)])
    assert seam < 2 * inner + 1
    assert scene.texture_width(1100) == 6912 and scene.texture_width(50) == scene.MIN_WIDTH


def test_the_board_over_the_scene_is_detected_where_the_model_projects_it():
    rig = small_rig(noise=0.0, blur=0.0, scene={"texture": True, "seed": 4})
    r = Renderer(rig)
    img = r.render(0.0, 0.0)
    d = detect(img, rig.board)
    assert len(d) == len(rig.board.corners_world())
    e = np.linalg.norm(d.pixels - rig.model().project(d.object_points, 0.0, 0.0), axis=1)
    assert np.median(e) < 0.1 and e.max() < 0.4
    # the scene fills the rest of the view (not the wall's one grey)
    px = rig.model().project(np.array([[0.0, 0.0, 0.0]]), 0.0, 0.0)[0]
    left = img[:, : max(int(px[0]) - 20, 10)]
    assert left.std() > 20


def test_two_views_at_infinity_differ_by_the_homography_of_the_rotation():
    """Scene at infinity, no distortion: the view after a pan, warped by K R K^-1, is the view before
    (where they overlap), to within the renders' resampling."""
    rig = small_rig(noise=0.0, blur=0.0, dist=[0.0, 0.0, 0.0, 0.0, 0.0],
                    scene={"texture": True, "seed": 7, "distance": float("inf")})
    r = Renderer(rig)
    m = rig.model()
    a, b = (1.6, 0.05), (1.7, 0.12)
    img_a, img_b = r.render(*a), r.render(*b)
    R_b_a = m.T_base_cam(*b)[:3, :3].T @ m.T_base_cam(*a)[:3, :3]
    H = m.K @ R_b_a @ np.linalg.inv(m.K)          # pixel in a -> pixel in b
    h, w = img_a.shape
    v, u = np.mgrid[0:h, 0:w]
    q = np.stack([u.ravel(), v.ravel(), np.ones(u.size)]).astype(float)
    pb = H @ q
    pb = pb[:2] / pb[2]
    inside = (pb[0] > 2) & (pb[0] < w - 3) & (pb[1] > 2) & (pb[1] < h - 3)
    warped = cv2.remap(img_b.astype(np.float32), pb[0].reshape(h, w).astype(np.float32),
                       pb[1].reshape(h, w).astype(np.float32), cv2.INTER_LINEAR)
    diff = np.abs(warped.ravel()[inside] - img_a.ravel()[inside])
    assert inside.mean() > 0.5
    assert np.median(diff) < 0.5 and np.mean(diff) < 0.5
    # a wrong rotation (0.1 deg more pan) does not fit
    R_off = m.T_base_cam(b[0] + np.radians(0.1), b[1])[:3, :3].T @ m.T_base_cam(*a)[:3, :3]
    pb2 = (m.K @ R_off @ np.linalg.inv(m.K)) @ q
    pb2 = pb2[:2] / pb2[2]
    warped2 = cv2.remap(img_b.astype(np.float32), pb2[0].reshape(h, w).astype(np.float32),
                        pb2[1].reshape(h, w).astype(np.float32), cv2.INTER_LINEAR)
    assert np.mean(np.abs(warped2.ravel()[inside] - img_a.ravel()[inside])) > 3 * np.mean(diff)
