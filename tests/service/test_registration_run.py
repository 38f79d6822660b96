"""Registration runs on the real app: two simulated heads (FLIR and Pelco-D, one world) whose bases are
moved after their truth was uploaded as the active calibration; POST /registrations re-ties both.

The heads: drivers/sim/rigs/ptu-d46.toml and pelco-d-side.toml, over TCP, with their rendered cameras.
The base is moved by changing the simulator's truth (its rig's T_base_world), as carrying the head
would; the run sees only its commanded steps and the images.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from calibration.result import model_from_result, result_from_model
from calibration.transforms import T_from_R_t, invert, matrix_from_rotvec, rotation_error_rad
from drivers.sim.rig import load_rig
from tests.conftest import RIGS
from tests.harness import Sim, make_config

TOKENS = {"adm-tok": "admin", "view-tok": "viewer"}
ADMIN = {"Authorization": "Bearer adm-tok"}
VIEWER = {"Authorization": "Bearer view-tok"}
MOVES = {"a": ((0.0, 0.0, 2.0), (0.06, -0.03, 0.04)), "b": ((0.5, -0.5, -1.5), (-0.04, 0.02, 0.05))}


def _np(x):
    return x.tolist() if isinstance(x, np.ndarray) else x.item()


def move_base(sim, rotvec_deg, shift_m):
    """Carry the simulated head: its base turns and shifts in the world (the truth the camera renders)."""
    motion = T_from_R_t(matrix_from_rotvec(np.radians(rotvec_deg)), np.array(shift_m, float))
    sim.place_base(sim.rig.T_base_world @ invert(motion))
    return sim.rig.model()


@pytest.fixture
def two(serve_factory):
    from drivers.sim.simulator import Simulator
    sims = []
    for name in ("ptu-d46.toml", "pelco-d-side.toml"):
        sim = Simulator(load_rig(RIGS / name))
        h, p = sim.start_tcp("127.0.0.1", 0)
        ch, cp = sim.start_camera("127.0.0.1", 0)
        sims.append(Sim(sim, f"socket://{h}:{p}", f"http://{ch}:{cp}/snapshot.png", sim.rig))
    lost = Sim(None, "socket://127.0.0.1:9", None, sims[1].rig)
    live = serve_factory(make_config(sims + [lost], tokens=TOKENS, ids=["a", "b", "bare"]), token="adm-tok")
    live.sims = dict(zip("ab", sims))
    try:
        for hid in "ab":
            live.wait_connected(hid)
            res = result_from_model(live.sims[hid].sim.rig.model(), head=hid, rms_px=0.2, stations=20)
            r = live.client.put(f"/heads/{hid}/calibration", content=json.dumps(res, default=_np),
                                headers={"Content-Type": "application/json"})
            assert r.status_code == 200, r.text
            live.__dict__.setdefault("old_ids", {})[hid] = r.json()["id"]
        yield live
    finally:
        for s in sims:
            s.sim.close()


def wait_run(live, rid, timeout=90.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        run = live.client.get(f"/calibrations/{rid}").json()
        if run["state"] not in ("queued", "running"):
            return run
        time.sleep(0.2)
    raise AssertionError(f"run {rid} did not finish: {run}")


def pointing_miss_px(live, hid, truth, world):
    """Point head ``hid`` at ``world``; how far from the principal point the truth then sees it (px)."""
    r = live.client.post(f"/heads/{hid}/point", json={"world": list(world)})
    assert r.status_code == 202, r.text
    live.wait_idle(hid)
    ps, ts = live.sims[hid].sim.head.steps(time.monotonic())
    px = truth.project_steps(np.array([world], float), ps, ts)[0]
    return float(np.hypot(*(px - truth.principal_point)))


def test_two_moved_heads_are_registered_at_once_and_point_right_again(two):
    live = two
    truths = {hid: move_base(live.sims[hid].sim, *MOVES[hid]) for hid in "ab"}
    board = live.sims["a"].rig.board
    target = (board.size[0] * 0.3, board.size[1] * 0.6, 0.0)   # on the board, off its centre
    floors = {}
    for hid in "ab":
        m = truths[hid]
        # one step on each axis, half of it each way: how near the centre whole steps can put a point
        floors[hid] = 0.5 * m.K[0, 0] * np.hypot(m.pan_scale, m.tilt_scale) + 0.3
        # the stale T6 points visibly wrong
        assert pointing_miss_px(live, hid, m, target) > 5 * floors[hid]

    r = live.client.post("/registrations", json={"heads": ["a", "b"], "stations": 4, "activate": True})
    assert r.status_code == 202, r.text
    parts = {p["head"]: p for p in r.json()["heads"]}
    assert all(parts[h]["accepted"] and parts[h]["run"]["params"]["kind"] == "register" for h in "ab"), parts
    for hid in "ab":
        run = wait_run(live, parts[hid]["run"]["id"])
        assert run["state"] == "succeeded", run
        active = live.client.get(f"/heads/{hid}/calibration").json()
        assert active["id"] == run["calibration"] and active["registered_from"] == live.old_ids[hid]
        reg = active["registration"]
        assert len(reg["stations"]) >= 3 and reg["rms_px"] < 1.0, reg
        new, truth = model_from_result(active), truths[hid]
        turn = float(np.degrees(rotation_error_rad(new.T_base_world[:3, :3], truth.T_base_world[:3, :3])))
        shift = float(np.linalg.norm(invert(new.T_base_world)[:3, 3] - invert(truth.T_base_world)[:3, 3]))
        assert turn < 0.05 and shift < 0.01, (hid, turn, shift)
        # nothing but T6 changed
        old = live.client.get(f"/heads/{hid}/calibrations/{live.old_ids[hid]}").json()
        for k in ("K", "dist", "pan", "tilt", "T_tilt_cam", "image_size"):
            assert active[k] == old[k], k
        assert pointing_miss_px(live, hid, truth, target) <= floors[hid], hid


def test_refusals_name_the_head_and_start_nothing(two):
    live = two
    r = live.client.post("/registrations", json={"heads": ["a", "nope"]})
    assert r.status_code == 404 and "nope" in r.text
    assert all(run["params"].get("kind") != "register" for run in live.service.store.list_runs("a"))
    r = live.client.post("/registrations", json={"heads": ["a"], "stations": 2})
    assert r.status_code == 422 and "3 to 6 stations" in r.text
    r = live.client.post("/registrations", json={"heads": ["a", "a"]})
    assert r.status_code == 422 and "named twice" in r.text
    r = live.client.post("/registrations", json={"heads": ["a"]}, headers=VIEWER)
    assert r.status_code == 403
    # a head that can't run one is answered per head; the others start
    r = live.client.post("/registrations", json={"heads": ["a", "bare"]})
    assert r.status_code == 202, r.text
    parts = {p["head"]: p for p in r.json()["heads"]}
    assert parts["a"]["accepted"] and not parts["bare"]["accepted"]
    assert parts["bare"]["error"] == "invalid" and "no camera" in parts["bare"]["detail"], parts["bare"]
    # a second registration of a head whose run is going: refused for that head, nothing else started
    r = live.client.post("/registrations", json={"heads": ["a"]})
    assert r.json()["heads"][0]["error"] == "busy", r.json()
    assert wait_run(live, parts["a"]["run"]["id"])["state"] == "succeeded"
