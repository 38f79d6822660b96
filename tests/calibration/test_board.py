"""Board detection on rendered images: ids map to BoardSpec.corners_world(), partial views, no board."""

import copy
import math
import tomllib

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from calibration.board import BoardSpec, Detection, detect, draw_detection
from calibration.transforms import T_from_R_t, Rz
from drivers.sim.camera import BACKGROUND, Renderer
from drivers.sim.rig import rig_from_mapping
from tests.conftest import RIGS

BASE = tomllib.loads((RIGS / "ptu-d46.toml").read_text())


def make_rig(board: dict | None = None, turned: bool = False, noise=0.0, blur=0.0):
    """The example rig with another board; ``turned`` hangs the board upside down (180 degrees in its plane)."""
    data = copy.deepcopy(BASE)
    data["camera"]["noise"], data["camera"]["blur"] = noise, blur
    if board is not None:
        data["board"] = board
    rig = rig_from_mapping(data)
    if turned:
        w, h = rig.board.size
        T_world_turned = T_from_R_t(Rz(math.pi), [w, h, 0.0])
        rig.T_base_world = rig.T_base_world @ T_world_turned
    return rig


def centre_pose(rig):
    m = rig.model()
    c = np.array([[rig.board.size[0] / 2, rig.board.size[1] / 2, 0.0]])
    return least_squares(lambda a: (m.project(c, a[0], a[1]) - m.principal_point).ravel(), [0.0, 0.0]).x


def check_ids_map(rig, det: Detection, pan, tilt, tol=0.3):
    """ids index corners_world, object points are those corners, and the pixels are where they project."""
    n = len(rig.board.corners_world())
    assert det.ids.dtype.kind == "i" and det.ids.shape == (len(det),)
    assert det.object_points.shape == (len(det), 3) and det.pixels.shape == (len(det), 2)
    assert det.object_points.dtype == np.float64 and det.pixels.dtype == np.float64
    assert len(set(det.ids.tolist())) == len(det) and det.ids.min() >= 0 and det.ids.max() < n
    np.testing.assert_array_equal(det.object_points, rig.board.corners_world()[det.ids])
    e = np.linalg.norm(det.pixels - rig.model().project(det.object_points, pan, tilt), axis=1)
    assert np.median(e) < 0.1 and e.max() < tol, (np.median(e), e.max())


@pytest.fixture(scope="module")
def charuco():
    rig = make_rig()
    return rig, Renderer(rig), centre_pose(rig)


def test_charuco_full_view(charuco):
    rig, r, a0 = charuco
    det = detect(r.render(*a0), rig.board)
    assert len(det) == len(rig.board.corners_world())
    assert det.markers == rig.board.squares[0] * rig.board.squares[1] // 2
    check_ids_map(rig, det, *a0)


@pytest.mark.parametrize("delta", [(25, 0), (-24, 10), (0, 15), (3, -14)])
def test_charuco_partial_views_count(charuco, delta):
    rig, r, a0 = charuco
    pan, tilt = a0 + np.radians(delta)
    det = detect(r.render(pan, tilt), rig.board)
    assert 20 <= len(det) < len(rig.board.corners_world())
    check_ids_map(rig, det, pan, tilt)


def test_charuco_ids_follow_the_markers_not_the_image_order():
    rig = make_rig(turned=True)
    r = Renderer(rig)
    pan, tilt = centre_pose(rig)
    det = detect(r.render(pan, tilt), rig.board)
    assert len(det) > 100
    check_ids_map(rig, det, pan, tilt)
    # turned upside down, corner 0 is now at the bottom right of the image
    p0 = det.pixels[det.ids == 0][0]
    assert p0[0] > r.width / 2 and p0[1] > r.height / 2


def test_other_charuco_board_and_bgr_input():
    board = {"type": "charuco", "squares": [7, 5], "square_length": 0.2, "marker_length": 0.15,
             "dictionary": "DICT_4X4_50"}
    rig = make_rig(board, noise=2.0, blur=0.7)
    r = Renderer(rig)
    pan, tilt = centre_pose(rig)
    grey = r.render(pan, tilt, np.random.default_rng(3))
    det = detect(grey, rig.board)
    assert len(det) == 24
    check_ids_map(rig, det, pan, tilt)
    det_bgr = detect(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), rig.board)
    np.testing.assert_allclose(det_bgr.pixels, det.pixels, atol=1e-3)


@pytest.mark.parametrize("squares,turned", [((9, 6), False), ((9, 6), True), ((10, 7), True), ((8, 6), False)],
                         ids=["9x6", "9x6-turned", "10x7-turned", "8x6-symmetric"])
def test_chessboard_ids_map_to_corners_world(squares, turned):
    rig = make_rig({"type": "chessboard", "squares": list(squares), "square_length": 0.1}, turned=turned,
                   noise=2.0, blur=0.7)
    r = Renderer(rig)
    pan, tilt = centre_pose(rig)
    det = detect(r.render(pan, tilt, np.random.default_rng(0)), rig.board)
    nc, nr = rig.board.corner_grid
    assert len(det) == nc * nr
    np.testing.assert_array_equal(det.ids, np.arange(nc * nr))
    assert det.markers == 0
    check_ids_map(rig, det, pan, tilt)


def test_chessboard_partial_view_is_empty():
    rig = make_rig({"type": "chessboard", "squares": [9, 6], "square_length": 0.1})
    r = Renderer(rig)
    pan, tilt = centre_pose(rig) + np.radians([22, 0])
    img = r.render(pan, tilt)
    assert (img != BACKGROUND).mean() > 0.1   # part of the board is there
    det = detect(img, rig.board)
    assert len(det) == 0 and det.pixels.shape == (0, 2) and det.object_points.shape == (0, 3)


@pytest.mark.parametrize("kind", ["charuco", "chessboard"])
def test_no_board_gives_an_empty_detection(kind):
    spec = BoardSpec() if kind == "charuco" else BoardSpec(type="chessboard", squares=(9, 6))
    rng = np.random.default_rng(0)
    for img in (np.full((480, 640), 128, np.uint8), rng.integers(0, 256, (480, 640), dtype=np.uint8),
                np.zeros((8, 8), np.uint8)):
        det = detect(img, spec)
        assert len(det) == 0 and det.ids.shape == (0,)


def test_bad_image_is_a_clear_error():
    with pytest.raises(ValueError, match="grey"):
        detect(np.zeros((4, 4, 4, 4), np.uint8), BoardSpec())


def test_draw_detection(charuco):
    rig, r, a0 = charuco
    img = r.render(*a0)
    det = detect(img, rig.board)
    out = draw_detection(img, det)
    assert out.shape == img.shape + (3,) and out.dtype == np.uint8
    # corners are marked in colour where the grey image had none
    x, y = np.rint(det.pixels[0]).astype(int)
    patch = out[y - 4:y + 5, x - 4:x + 5].astype(int)
    assert np.abs(patch[..., 2] - patch[..., 1]).max() > 50
    empty = draw_detection(np.full((100, 200), 128, np.uint8), Detection.empty())
    assert empty.shape == (100, 200, 3)
