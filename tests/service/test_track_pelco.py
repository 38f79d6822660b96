"""A Pelco-D head follows a marker too (issue 21): speeds in the protocol's own levels, positions from its
replies; the error measured as in test_track.py, by OpenCV's detector in the service's snapshots."""

from __future__ import annotations

import copy
import math
import time
import tomllib

import numpy as np
import pytest

from drivers.sim.rig import rig_from_mapping
from drivers.sim.simulator import Simulator
from pantilt_service.app import create_app
from pantilt_service.config import Config, HeadConfig, ServerConfig
from tests.conftest import RIGS
from tests.service.conftest import Live, truth_result
from tests.service.test_track import Rig, image_error, wait_track


@pytest.fixture(scope="module")
def pelco(tmp_path_factory):
    data = copy.deepcopy(tomllib.loads((RIGS / "pelco-d.toml").read_text()))
    data["camera"].update(width=640, height=480, K=[[550.0, 0.0, 322.0], [0.0, 550.0, 239.0], [0.0, 0.0, 1.0]])
    rig = rig_from_mapping(data)
    sim = Simulator(rig)
    h, p = sim.start_tcp()
    ch, cp = sim.start_camera()
    head = HeadConfig(id="pelco1", protocol="pelco-d", port=f"socket://{h}:{p}", baudrate=rig.head.baudrate,
                      camera=f"http://{ch}:{cp}/snapshot.png", board=rig.board, timeout=0.5)
    live = Live(create_app(Config(server=ServerConfig(), heads=[head], tokens=[]),
                           store_path=tmp_path_factory.mktemp("pelco") / "pantilt.db"))
    live.wait_connected("pelco1")
    assert live.client.put("/heads/pelco1/calibration", json=truth_result(sim, "pelco1")).status_code == 200
    yield live, Rig(sim, rig)
    live.stop()
    sim.close()


def test_a_pelco_d_head_holds_a_crossing_marker_near_the_hold_pixel(pelco):
    live, rig = pelco
    c = live.client
    t_move = time.monotonic() + 1.0
    target = rig.crossing(10.0, -10.0, 20.0)
    crossing_s = np.linalg.norm(np.subtract(*target["path"])) / target["speed_m_s"] - 0.3
    rig.sim.set_targets([target])
    assert c.post("/heads/pelco1/track", json={"target": {"marker": 7}}).status_code == 202
    s = wait_track(c, "pelco1", ("tracking",))
    assert s["state"] == "tracking" and s["model"] == "calibration"
    hold = np.array(s["hold_pixel"])
    errors, pan0 = [], rig.sim.head.steps()[0]
    while time.monotonic() < t_move + crossing_s:
        if time.monotonic() > t_move + 1.2:
            errors.append(image_error(c, "pelco1", hold))
        time.sleep(0.05)
    c.delete("/heads/pelco1/track")
    turned = math.degrees(abs(rig.sim.head.steps()[0] - pan0) * rig.rig.head.pan_scale)
    assert turned > 12.0, turned
    assert errors and None not in errors, "the marker left the image"
    w = rig.rig.camera.width
    rms = math.sqrt(np.mean(np.square(errors)))
    assert rms < 0.05 * w and max(errors) < 0.10 * w, [round(e, 1) for e in errors]
