"""A Pelco-D head follows a marker too (issue 21): speeds in the protocol's own levels, positions from its
replies (``pelco1``), or, on a unit that never answers (``pelco2``, ``replies = false``), from the service's
own estimate of where its commands took it; the error measured as in test_track.py, by OpenCV's detector
in the service's snapshots."""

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
from tests.harness import wait_for
from tests.service.conftest import Live, truth_result
from tests.service.test_track import Rig
from tests.service.track_checks import image_error, wait_track


@pytest.fixture(scope="module")
def pelco(tmp_path_factory):
    sims, heads, rigs = [], [], {}
    for hid, replies in (("pelco1", True), ("pelco2", False)):
        data = copy.deepcopy(tomllib.loads((RIGS / "pelco-d.toml").read_text()))
        data["camera"].update(width=640, height=480, K=[[550.0, 0.0, 322.0], [0.0, 550.0, 239.0], [0.0, 0.0, 1.0]])
        data["head"].setdefault("options", {})["replies"] = replies
        rig = rig_from_mapping(data)
        sim = Simulator(rig)
        h, p = sim.start_tcp()
        ch, cp = sim.start_camera()
        sims.append(sim)
        rigs[hid] = Rig(sim, rig)
        heads.append(HeadConfig(id=hid, protocol="pelco-d", port=f"socket://{h}:{p}", baudrate=rig.head.baudrate,
                                camera=f"http://{ch}:{cp}/snapshot.png", board=rig.board, timeout=0.5,
                                options={"replies": replies, "max_speed": rig.head.max_speed,
                                         "acceleration": rig.head.acceleration}))
    live = Live(create_app(Config(server=ServerConfig(), heads=heads, tokens=[]),
                           store_path=tmp_path_factory.mktemp("pelco") / "pantilt.db"))
    live.wait_connected("pelco1")
    wait_for(lambda: live.service.worker("pelco2").state().connected, 10, what="pelco2 connected")
    for hid in rigs:   # a silent unit's position is known once an absolute move has gone out: home both first
        assert live.client.post(f"/heads/{hid}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
    for hid in rigs:
        assert live.client.put(f"/heads/{hid}/calibration", json=truth_result(rigs[hid].sim, hid)).status_code == 200
    yield live, rigs
    live.stop()
    for sim in sims:
        sim.close()


@pytest.mark.parametrize("head", ["pelco1", "pelco2"])
def test_a_pelco_d_head_holds_a_crossing_marker_near_the_hold_pixel(pelco, head):
    live, rigs = pelco
    rig, c = rigs[head], live.client
    live.wait_idle(head)    # homed by the fixture
    t_move = time.monotonic() + 1.0
    target = rig.crossing(10.0, -10.0, 20.0)
    crossing_s = np.linalg.norm(np.subtract(*target["path"])) / target["speed_m_s"] - 0.3
    rig.sim.set_targets([target])
    assert c.post(f"/heads/{head}/track", json={"target": {"marker": 7}}).status_code == 202
    s = wait_track(c, head, ("tracking",))
    assert s["state"] == "tracking" and s["model"] == "calibration"
    assert live.service.worker(head).state().position_source == ("unit" if head == "pelco1" else "estimated")
    hold = np.array(s["hold_pixel"])
    errors, pan0 = [], rig.sim.head.steps()[0]
    while time.monotonic() < t_move + crossing_s:
        if time.monotonic() > t_move + 1.2:
            errors.append(image_error(c, head, hold))
        time.sleep(0.05)
    c.delete(f"/heads/{head}/track")
    rig.sim.set_targets([])
    turned = math.degrees(abs(rig.sim.head.steps()[0] - pan0) * rig.rig.head.pan_scale)
    assert turned > 12.0, turned
    assert errors and None not in errors, "the marker left the image"
    w = rig.rig.camera.width
    rms = math.sqrt(np.mean(np.square(errors)))
    assert rms < 0.05 * w and max(errors) < 0.10 * w, [round(e, 1) for e in errors]
