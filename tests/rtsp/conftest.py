"""RTSP test helpers: a simulated FLIR head whose rendered camera is small (320 x 240), so encoding,
decoding and rendering cost little and frames come at the camera's full rate."""

from __future__ import annotations

import copy
import tomllib

from tests.service.conftest import RIG_FILES, Sim


def small_sim() -> Sim:
    from drivers.sim.rig import rig_from_mapping
    from drivers.sim.simulator import Simulator
    table = copy.deepcopy(tomllib.loads(RIG_FILES["flir-ptu"].read_text()))
    table["camera"].update(width=320, height=240, K=[[275.0, 0, 161.0], [0, 275.0, 119.5], [0, 0, 1]])
    rig = rig_from_mapping(table)
    sim = Simulator(rig)
    h, p = sim.start_tcp("127.0.0.1", 0)
    ch, cp = sim.start_camera("127.0.0.1", 0)
    return Sim(sim, f"socket://{h}:{p}", f"http://{ch}:{cp}/snapshot.png", rig)
