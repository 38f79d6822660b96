"""RelativeMove in TranslationSpaceFov (Frigate's autotracking): bring an image point to the centre.

Where the point really lands is measured with the simulator rig's TRUE model at the head's true
final steps (as tests/service/test_cli_point.py checks pointing): a board corner is chosen in the
current view, its FOV coordinates sent, and after the move the same corner is projected again.
"""

from __future__ import annotations

import time

import numpy as np
from lxml import etree

from tests.onvif.conftest import NS, fault_codes

FOV = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/TranslationSpaceFov"


def board_corners(rig) -> np.ndarray:
    nx, ny = rig.board.squares
    s = rig.board.square_length
    return np.array([(i * s, j * s, 0.0) for i in range(1, nx) for j in range(1, ny)])


def pick_corner(dev, min_off=(120.0, 90.0)):
    """A board corner in view, off the centre by at least ``min_off`` px on each axis; (world, pixel)."""
    rig = dev.sim.rig
    truth = rig.model()
    P = board_corners(rig)
    uv = np.asarray(truth.project_steps(P, *dev.true_steps()), float).reshape(-1, 2)
    c = np.array([truth.K[0, 2], truth.K[1, 2]])
    W, H = rig.camera.width, rig.camera.height
    ok = ((uv[:, 0] > 60) & (uv[:, 0] < W - 60) & (uv[:, 1] > 60) & (uv[:, 1] < H - 60)
          & (np.abs(uv[:, 0] - c[0]) > min_off[0]) & (np.abs(uv[:, 1] - c[1]) > min_off[1]))
    assert ok.any(), "no board corner in view"
    i = int(np.flatnonzero(ok)[np.argmax(np.linalg.norm(uv[ok] - c, axis=1))])
    return P[i], uv[i]


def fov_move(dev, u: float, v: float):
    W, H = dev.sim.rig.camera.width, dev.sim.rig.camera.height
    x, y = float(2 * u / W - 1), float(1 - 2 * v / H)
    status, root = dev.soap(f'<tptz:RelativeMove><tptz:ProfileToken>{dev.head}</tptz:ProfileToken><tptz:Translation>'
                            f'<tt:PanTilt x="{x!r}" y="{y!r}" space="{FOV}"/></tptz:Translation></tptz:RelativeMove>')
    assert status == 200, etree.tostring(root)
    return root.find("s:Header/pt:Pointing", NS)


def settle(dev):
    dev.live.wait_idle(dev.head)
    time.sleep(0.1)


def landed(dev, world) -> float:
    """How far from the principal point ``world`` is now, through the rig's truth at the true steps."""
    truth = dev.sim.rig.model()
    uv = np.asarray(truth.project_steps(world[None], *dev.true_steps()), float).reshape(2)
    return float(np.hypot(uv[0] - truth.K[0, 2], uv[1] - truth.K[1, 2]))


def test_a_fov_move_on_a_board_corner_brings_it_to_the_principal_point_with_the_calibration(onvif_factory):
    dev = onvif_factory(camera=False)
    cid = dev.upload_truth()
    status, root = dev.soap("<trt:GetProfiles/>", path="media_service")
    res = root.find("s:Body/{http://www.onvif.org/ver10/media/wsdl}GetProfilesResponse/"
                    "{http://www.onvif.org/ver10/media/wsdl}Profiles/tt:VideoEncoderConfiguration/tt:Resolution", NS)
    assert (int(res.findtext("tt:Width", namespaces=NS)), int(res.findtext("tt:Height", namespaces=NS))) == \
        (dev.sim.rig.camera.width, dev.sim.rig.camera.height)       # the calibration's image size
    for start in ((0, 0), (400, -150)):
        dev.live.client.post(f"/heads/{dev.head}/move", json={"pan_steps": start[0], "tilt_steps": start[1]})
        settle(dev)
        world, uv = pick_corner(dev)
        before = landed(dev, world)
        assert before > 150
        h = fov_move(dev, *uv)
        assert h is not None and h.get("calibrated") == "true", "the response says the move used the calibration"
        settle(dev)
        assert landed(dev, world) <= 1.5, (cid, start, uv, landed(dev, world))


def test_without_a_calibration_a_fov_move_goes_the_right_way_and_says_it_was_uncalibrated(onvif_factory):
    dev = onvif_factory(camera=False, fov_deg=(60.0, 46.0))
    dev.live.client.post(f"/heads/{dev.head}/move", json={"pan_steps": 300, "tilt_steps": -100})
    settle(dev)
    world, uv = pick_corner(dev)
    before = landed(dev, world)
    h = fov_move(dev, *uv)
    assert h is not None and h.get("calibrated") == "false" and h.get("nominalFovDeg") == "60.00 46.00"
    assert "no active calibration" in h.text
    settle(dev)
    after = landed(dev, world)
    # a nominal lens on the reference mounting: most of the way there, not exact (docs/onvif.md has the figures)
    assert after < 0.25 * before, (before, after)


def test_fov_outside_the_image_is_refused_and_nothing_moves(onvif_factory):
    dev = onvif_factory(camera=False)
    before = dev.true_steps()
    status, root = dev.soap(f'<tptz:RelativeMove><tptz:ProfileToken>{dev.head}</tptz:ProfileToken><tptz:Translation>'
                            f'<tt:PanTilt x="1.5" y="0" space="{FOV}"/></tptz:Translation></tptz:RelativeMove>')
    assert status == 400
    assert fault_codes(root) == ["Sender", "InvalidArgVal", "InvalidTranslation"]
    time.sleep(0.2)
    assert dev.true_steps() == before
