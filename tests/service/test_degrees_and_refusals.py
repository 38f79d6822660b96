"""Review finding (H12): continuous moves in degrees follow the active calibration's sign.

A calibration may find an axis whose steps run against its angle (a negative scale; the spec
allows any non-zero scale). Absolute and relative moves in degrees already go through it; a
velocity in degrees per second must turn the head the same way, not the opposite.
Real app under uvicorn, real simulator over TCP, real SQLite file (see conftest.py).
"""

from __future__ import annotations

import json
import time

import pytest

from tests.service.test_link_faults import FAST, _wait_for

HEAD = "pelco1"


@pytest.mark.timeout(60)
def test_velocity_and_jog_in_degrees_follow_a_negative_calibrated_scale(sim_factory, serve_factory, config_factory):
    from websockets.sync.client import connect

    from pantilt_service.api.routes.calibrations import RESULT_EXAMPLE
    sim = sim_factory("pelco-d", camera=False, **FAST)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    c = live.client
    cal = {**RESULT_EXAMPLE, "head": HEAD, "pan": {"scale": -1.745e-4, "offset": 0.0},
           "tilt": {"scale": -1.745e-4, "offset": 0.0}}
    r = c.put(f"/heads/{HEAD}/calibration", json=cal)
    assert r.status_code == 200, r.text
    assert c.get(f"/heads/{HEAD}").json()["degrees_from"] == "calibration"

    def deg():
        return c.get(f"/heads/{HEAD}").json()["pan"]["deg"]

    live.wait_idle(HEAD)
    d0 = deg()
    r = c.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 5.0, "timeout_s": 0.4})
    assert r.status_code == 202, r.text
    assert r.json()["pan_steps_s"] < 0       # positive degrees are negative steps on this head
    live.wait_idle(HEAD)
    d1 = deg()
    assert d1 > d0 + 0.3, f"+5 deg/s took the head from {d0} to {d1} deg"
    # a positive stick on the jog channel turns towards positive degrees too
    url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    with connect(url) as ws:
        for _ in range(4):
            ws.send(json.dumps({"pan": 1.0, "tilt": 0.0, "speed": 0.2}))
            assert json.loads(ws.recv(2))["type"] == "ok"
            time.sleep(0.1)
    live.wait_idle(HEAD)
    d2 = deg()
    assert d2 > d1 + 0.3, f"a +pan jog took the head from {d1} to {d2} deg"
    # top speeds stay positive whatever the sign
    r = c.put(f"/heads/{HEAD}/speed", json={"pan_deg_s": 10.0})
    assert r.status_code in (200, 422), r.text
    if r.status_code == 200:
        assert r.json()["pan_steps_s"] > 0


@pytest.mark.timeout(60)
def test_a_run_on_a_head_without_camera_is_refused_before_anything_moves(sim_factory, serve_factory,
                                                                         config_factory):
    sim = sim_factory("pelco-d", camera=False, **FAST)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    live.wait_idle(HEAD)
    start = sim.true_steps()
    r = live.client.post(f"/heads/{HEAD}/calibrations", json={"stations": 9})
    assert r.status_code == 422, r.text
    assert "camera" in r.json()["detail"]
    time.sleep(1.0)
    assert sim.true_steps() == pytest.approx(start, abs=0.5), "the run moved a head it could never calibrate"
    assert live.client.get(f"/heads/{HEAD}").json()["leased_by"] is None
    assert live.client.get(f"/heads/{HEAD}/calibrations").json()["runs"] == []


@pytest.mark.timeout(60)
def test_degrees_through_a_degenerate_calibration_are_a_4xx_not_a_500(sim_factory, serve_factory, config_factory):
    """A stored calibration with a tiny (subnormal) scale turns degrees into infinite steps: refuse, don't crash."""
    from tests.harness import truth_result
    sim = sim_factory("pelco-d", camera=False, **FAST)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    c = live.client
    res = truth_result(sim, HEAD)
    r = c.put(f"/heads/{HEAD}/calibration", json={**res, "pan": {"scale": 5e-324, "offset": 0.0}})
    if r.status_code == 422:      # refused at the door is fine too
        return
    assert r.status_code == 200, r.text
    live.wait_idle(HEAD)
    start = sim.true_steps()
    for method, path, body in (("post", "/move", {"pan_deg": 10.0}), ("post", "/move", {"pan_deg": 1.0, "relative": True}),
                               ("post", "/velocity", {"pan_deg_s": 5.0, "timeout_s": 0.3}),
                               ("post", "/presets", {"name": "x", "pan_deg": 5.0})):
        r = getattr(c, method)(f"/heads/{HEAD}{path}", json=body)
        assert 400 <= r.status_code < 500, (path, body, r.status_code, r.text)
        assert "pan" in r.json()["detail"], r.text
    assert c.get(f"/heads/{HEAD}").status_code == 200
    time.sleep(0.5)
    assert sim.true_steps() == pytest.approx(start, abs=0.5)


@pytest.mark.timeout(60)
def test_another_heads_calibration_is_not_activated_here(sim_factory, serve_factory, config_factory):
    """`pantilt point` refuses a calibration whose "head" is another head; the API's PUT must too."""
    from tests.harness import truth_result
    sim = sim_factory("pelco-d", camera=False, **FAST)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    c = live.client
    res = truth_result(sim, "ptu7")
    r = c.put(f"/heads/{HEAD}/calibration", json=res)
    assert r.status_code == 422, r.text
    assert "ptu7" in r.json()["detail"] and r.json().get("key") == "head"
    assert c.get(f"/heads/{HEAD}/calibration").status_code == 404
    assert c.get(f"/heads/{HEAD}/calibrations").json()["calibrations"] == []
    assert c.put(f"/heads/{HEAD}/calibration", json={**res, "head": HEAD}).status_code == 200
