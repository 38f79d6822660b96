"""Right and up mean what the image shows (issues 23 and 25), checked on the rendered camera image.

ONVIF's generic spaces say positive x turns the view right and positive y turns it up. After such a
move the scene must have moved left (or down) in the camera's image: the board's corners, found by
the detector in snapshots of the simulator's rendered camera, tell, not our own sign table. Three heads:
the simulated FLIR PTU and Pelco-D (on MODEL.md's reference mounting, where a positive pan step turns
the view left), and a FLIR whose camera hangs upside down (both axes the other way round in the image),
which only its calibration can know about.
"""

from __future__ import annotations

import contextlib
import tomllib

import cv2
import numpy as np
import pytest

from calibration.board import detect
from tests.onvif.conftest import USERS, Device
from tests.service.conftest import RIG_FILES, Live, Sim, make_config

CAMERA_UPSIDE_DOWN = [0.0, 2.221441, 2.221441]   # the reference mounting turned 180 deg about the optical axis
SHIFT_PX = 25.0                                  # a move here shifts the board by 60..200 px


@contextlib.contextmanager
def simulated_device(tmp_path, protocol: str, camera_rotvec=None):
    """One simulated head (its rig's camera optionally remounted) with REST and ONVIF on loopback."""
    from drivers.sim.rig import rig_from_mapping
    from drivers.sim.simulator import Simulator
    from pantilt_service.app import create_app
    from pantilt_service.config import OnvifConfig, OnvifUserConfig
    from pantilt_service.onvif.server import OnvifServer
    table = tomllib.loads(RIG_FILES[protocol].read_text())
    if camera_rotvec is not None:
        table["T_tilt_cam"]["rotvec"] = camera_rotvec
    rig = rig_from_mapping(table)
    sim = Simulator(rig)
    live = srv = None
    try:
        h, p = sim.start_tcp("127.0.0.1", 0)
        ch, cp = sim.start_camera("127.0.0.1", 0)
        s = Sim(sim, f"socket://{h}:{p}", f"http://{ch}:{cp}/snapshot.png", rig)
        config = make_config([s])
        config.onvif = OnvifConfig(port=0, discovery=False, users=[OnvifUserConfig(*u) for u in USERS])
        live = Live(create_app(config, store_path=tmp_path / f"{protocol}.db"))
        head = config.heads[0].id
        live.wait_connected(head)
        srv = OnvifServer(live.app.state.control, config, rest_port=live.port, host="127.0.0.1", port=0).start()
        yield Device(s, live, srv, head)
    finally:
        for x in (srv, live):
            if x is not None:
                x.stop()
        sim.close()


@pytest.fixture(scope="module")
def heads(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("view")
    with simulated_device(tmp, "flir-ptu") as flir, simulated_device(tmp, "pelco-d") as pelco, \
            simulated_device(tmp, "flir-ptu", CAMERA_UPSIDE_DOWN) as hung:
        yield {"flir": flir, "pelco": pelco, "hung": hung}


def board_at(dev) -> dict[int, np.ndarray]:
    """Each board corner the detector finds in a fresh snapshot: id -> pixel."""
    r = dev.live.client.get(f"/heads/{dev.head}/snapshot")
    assert r.status_code == 200, r.text
    image = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    d = detect(image, dev.sim.rig.board)
    assert len(d) >= 12, f"the board is not in view ({len(d)} corners)"
    return dict(zip(d.ids.tolist(), d.pixels))


def moved(before: dict, after: dict) -> np.ndarray:
    """How far the corners seen in both images moved: (dx, dy) pixels, x right, y down."""
    common = sorted(set(before) & set(after))
    assert len(common) >= 8
    return np.mean([after[i] - before[i] for i in common], axis=0)


def ptz(dev, op: str, inner: str):
    status, root = dev.soap(f"<tptz:{op}><tptz:ProfileToken>{dev.head}</tptz:ProfileToken>{inner}</tptz:{op}>")
    assert status == 200, root
    dev.live.wait_idle(dev.head)


def continuous(x: float, y: float) -> str:
    return f'<tptz:Velocity><tt:PanTilt x="{x}" y="{y}"/></tptz:Velocity><tptz:Timeout>PT0.5S</tptz:Timeout>'


def relative(x: float, y: float) -> str:
    return f'<tptz:Translation><tt:PanTilt x="{x}" y="{y}"/></tptz:Translation>'


def absolute(x: float, y: float) -> str:
    return f'<tptz:Position><tt:PanTilt x="{x}" y="{y}"/></tptz:Position>'


def assert_turned(shift, right: int, up: int):
    """The view turned right (+1), left (-1) or not (0), and up / down / not: the scene moved the other way."""
    dx, dy = shift
    for d, want, what in ((dx, -right, "x"), (dy, up, "y")):   # view right: scene left; view up: scene down
        if want:
            assert d * want > SHIFT_PX, f"the board moved {d:+.0f} px in {what}; expected {'+' if want > 0 else '-'}"
        else:
            assert abs(d) < SHIFT_PX, f"the board moved {d:+.0f} px in {what}; expected no move"


def check_generic_spaces(dev):
    a = board_at(dev)
    ptz(dev, "ContinuousMove", continuous(0.3, 0.0))
    b = board_at(dev)
    assert_turned(moved(a, b), right=1, up=0)
    ptz(dev, "ContinuousMove", continuous(0.0, 0.3))
    c = board_at(dev)
    assert_turned(moved(b, c), right=0, up=1)
    ptz(dev, "RelativeMove", relative(-0.02, -0.03))
    d = board_at(dev)
    assert_turned(moved(c, d), right=-1, up=-1)


@pytest.mark.parametrize("name", ["flir", "pelco"])
def test_positive_generic_x_and_y_turn_the_view_right_and_up_on_an_uncalibrated_head(heads, name):
    dev = heads[name]
    ptz(dev, "AbsoluteMove", absolute(0.0, 0.0))
    # the reference mounting: a positive pan step turns the view left, a positive tilt step up
    assert dev.live.client.get(f"/heads/{dev.head}").json()["view_signs"] == {"pan": -1, "tilt": 1}
    check_generic_spaces(dev)


def test_a_camera_hung_upside_down_turns_right_and_up_once_calibrated(heads):
    dev = heads["hung"]
    state = dev.live.client.get(f"/heads/{dev.head}").json()
    assert state["view_signs"] == {"pan": -1, "tilt": 1}   # the nominal head can't know how the camera hangs
    dev.upload_truth()
    assert dev.live.client.get(f"/heads/{dev.head}").json()["view_signs"] == {"pan": 1, "tilt": -1}
    ptz(dev, "AbsoluteMove", absolute(0.0, 0.0))
    check_generic_spaces(dev)
    # absolute positions too: x = +0.02 is right of x = -0.02 (and GetStatus reads back the same sense)
    ptz(dev, "AbsoluteMove", absolute(-0.02, 0.0))
    e = board_at(dev)
    ptz(dev, "AbsoluteMove", absolute(0.02, 0.0))
    assert_turned(moved(e, board_at(dev)), right=1, up=0)
    status, root = dev.soap(f"<tptz:GetStatus><tptz:ProfileToken>{dev.head}</tptz:ProfileToken></tptz:GetStatus>")
    pt = root.find(".//{http://www.onvif.org/ver10/schema}Position/{http://www.onvif.org/ver10/schema}PanTilt")
    assert abs(float(pt.get("x")) - 0.02) < 1e-3 and abs(float(pt.get("y"))) < 1e-3
