"""The REST API against the real app under uvicorn, on the simulator over TCP, with a real SQLite file."""

from __future__ import annotations

import json
import math
import time

import httpx
import pytest

HEAD = "pelco1"


@pytest.fixture
def live(sim_factory, serve_factory, config_factory):
    sim = sim_factory("pelco-d", camera=_camera_available())
    live = serve_factory(config_factory([sim]))
    live.sim = sim
    live.wait_connected(HEAD)
    return live


@pytest.fixture(scope="module")
def shared(module_harness):
    """One head and service for the refusal tests (they must leave the head where it was)."""
    stack = module_harness.stack(("pelco-d",), camera=False)
    stack.live.sim = stack.sim
    return stack.live


def _camera_available():
    # H4's camera server; until it lands the snapshot test fails (the head has no camera) and the rest runs
    import importlib.util
    return importlib.util.find_spec("drivers.sim.camera_server") is not None


def _settle(live, head=HEAD):
    live.wait_idle(head)


def test_heads_list_and_state(live):
    c = live.client
    r = c.get("/heads")
    assert r.status_code == 200
    (h,) = r.json()
    assert h["id"] == HEAD and h["connected"] and h["move_status"] == "IDLE" and h["protocol"] == "pelco-d"
    assert h["position_source"] == "unit" and h["leased_by"] is None and h["calibration"] is None
    assert h["limits"]["pan_steps"] == [-18000, 17999] and h["limits"]["resolution_deg"]["pan"] == pytest.approx(0.01)
    assert h["degrees_from"] == "nominal"
    one = c.get(f"/heads/{HEAD}").json()
    assert one["id"] == HEAD and set(one["pan"]) == {"steps", "deg"}
    r = c.get("/heads/nope")
    assert r.status_code == 404 and r.json()["error"] == "not_found" and HEAD in r.json()["detail"]
    for path in ("/heads/nope/move", "/heads/nope/halt", "/heads/nope/presets"):
        assert c.post(path, json={"pan_steps": 1, "name": "x"}).status_code == 404


def test_move_absolute_relative_and_degrees(live):
    c = live.client
    r = c.post(f"/heads/{HEAD}/move", json={"pan_steps": 1500, "tilt_steps": -700})
    assert r.status_code == 202, r.text
    assert r.json()["target"] == {"pan": {"steps": 1500, "deg": 15.0}, "tilt": {"steps": -700, "deg": -7.0}}
    _settle(live)
    assert live.sim.true_steps() == pytest.approx((1500, -700), abs=0.5)
    h = c.get(f"/heads/{HEAD}").json()
    assert (h["pan"]["steps"], h["tilt"]["steps"]) == (1500, -700) and h["pan"]["deg"] == pytest.approx(15.0)
    r = c.post(f"/heads/{HEAD}/move", json={"pan_deg": 1.0, "relative": True})   # tilt stays
    assert r.status_code == 202
    assert r.json()["target"]["pan"]["steps"] == 1600 and r.json()["target"]["tilt"]["steps"] == -700
    _settle(live)
    assert live.sim.true_steps() == pytest.approx((1600, -700), abs=0.5)
    r = c.post(f"/heads/{HEAD}/move", json={"tilt_deg": 2.5})
    _settle(live)
    assert live.sim.true_steps() == pytest.approx((1600, 250), abs=0.5)


def test_newer_move_overrides(live):
    c = live.client
    c.post(f"/heads/{HEAD}/move", json={"pan_steps": 9000})
    time.sleep(0.15)
    r = c.post(f"/heads/{HEAD}/move", json={"pan_steps": -500})
    assert r.status_code == 202
    _settle(live)
    assert live.sim.true_steps()[0] == pytest.approx(-500, abs=0.5)


@pytest.mark.parametrize("body, field", [
    ({"pan_steps": 18000}, "pan"), ({"pan_steps": -18001}, "pan"), ({"tilt_steps": 9001}, "tilt"),
    ({"pan_deg": 180.5}, "pan"), ({"tilt_deg": -95}, "tilt"),
    ({"pan_steps": 18000, "relative": True}, "pan"), ({"tilt_deg": -90.5, "relative": True}, "tilt"),
])
def test_out_of_limit_moves_refused_and_nothing_moves(shared, body, field):
    live = shared
    c = live.client
    before = live.sim.true_steps()
    r = c.post(f"/heads/{HEAD}/move", json=body)
    assert r.status_code == 422, r.text
    j = r.json()
    assert j["error"] == "limit" and j["axis"] == field and field in j["detail"] and "limit" in j["detail"]
    time.sleep(0.3)
    assert live.sim.true_steps() == before and not live.sim.sim.head.moving(time.monotonic())


@pytest.mark.parametrize("content", [
    "{}", '{"pan_deg": "ten"}', '{"pan_deg": 1, "pan_steps": 1}', '{"pan_deg": 1, "speed": 3}',
    '{"pan_deg": NaN}', '{"pan_deg": Infinity}', '{"pan_steps": 1.5}', "not json", "[1, 2]", '{"pan_steps": 1e30}',
    '{"relative": true}', "",
])
def test_bad_move_bodies_are_422(shared, content):
    live = shared
    before = live.sim.true_steps()
    r = live.client.post(f"/heads/{HEAD}/move", content=content, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, (content, r.text)
    j = r.json()
    assert j["error"] == "validation" and isinstance(j["detail"], str) and j["detail"]
    assert live.sim.true_steps() == before


def test_body_size_limit(shared):
    live = shared
    big = '{"name": "' + "x" * (2 << 20) + '"}'
    r = live.client.post(f"/heads/{HEAD}/presets", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and r.json()["error"] == "too_large"


def test_halt_stops_a_move_short(live):
    c = live.client
    c.post(f"/heads/{HEAD}/move", json={"pan_steps": 15000})
    time.sleep(0.4)
    t0 = time.perf_counter()
    r = c.post(f"/heads/{HEAD}/halt")
    dt = time.perf_counter() - t0
    assert r.status_code == 200 and r.json() == {"halted": True}
    time.sleep(0.8)
    p = live.sim.true_steps()[0]
    assert 0 < p < 14000 and not live.sim.sim.head.moving(time.monotonic())
    assert dt < 1.0


def test_velocity_deadman_stops(live):
    c = live.client
    r = c.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 20.0, "timeout_s": 0.5})
    assert r.status_code == 202, r.text
    assert r.json()["pan_steps_s"] == pytest.approx(2000, rel=1e-6) and not r.json()["stopped"]
    time.sleep(0.25)
    assert live.sim.sim.head.moving(time.monotonic())
    time.sleep(1.2)   # no keep-alive: the worker's dead-man has stopped it
    assert not live.sim.sim.head.moving(time.monotonic())
    p1 = live.sim.true_steps()[0]
    assert p1 > 200
    time.sleep(0.3)
    assert live.sim.true_steps()[0] == p1
    # refreshing it keeps it going; a zero velocity stops it
    for _ in range(6):
        c.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": -20.0, "timeout_s": 0.4})
        time.sleep(0.2)
    assert live.sim.sim.head.moving(time.monotonic())
    r = c.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 0, "tilt_deg_s": 0})
    assert r.json()["stopped"]
    time.sleep(0.6)
    assert not live.sim.sim.head.moving(time.monotonic())
    for bad in ({"pan_deg_s": 1, "timeout_s": 20}, {"pan_deg_s": 1, "timeout_s": 0}, {"pan_deg_s": 1e9},
                {"pan": 1}):
        assert c.post(f"/heads/{HEAD}/velocity", json=bad).status_code == 422


def test_jog_websocket_stops_when_keepalive_stops(live):
    from websockets.sync.client import connect
    url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    with connect(url) as ws:
        for _ in range(5):
            ws.send(json.dumps({"pan": 1.0, "tilt": 0.0, "speed": 0.5}))
            assert json.loads(ws.recv(2))["type"] == "ok"
            time.sleep(0.1)
        assert live.sim.sim.head.moving(time.monotonic())
        time.sleep(1.3)   # keep-alives stop: the head stops by itself, the socket still open
        assert not live.sim.sim.head.moving(time.monotonic())
        assert json.loads(ws.recv(2)) == {"type": "stopped", "reason": "keep-alive timeout"}
        ws.send(json.dumps({"pan": 5}))
        assert json.loads(ws.recv(2))["type"] == "error"
        ws.send(json.dumps({"tilt": -1.0, "speed": 0.3}))
        assert json.loads(ws.recv(2))["type"] == "ok"
        time.sleep(0.15)
        assert live.sim.sim.head.moving(time.monotonic())
    time.sleep(0.5)   # closing stops it at once (well before the dead-man would)
    assert not live.sim.sim.head.moving(time.monotonic())


def test_home_speed_frames_snapshot(live):
    c = live.client
    c.post(f"/heads/{HEAD}/move", json={"pan_steps": 300, "tilt_steps": 300})
    _settle(live)
    r = c.post(f"/heads/{HEAD}/home")
    assert r.status_code == 202 and r.json()["target"]["pan"]["steps"] == 0
    _settle(live)
    assert live.sim.true_steps() == pytest.approx((0, 0), abs=0.5)
    r = c.put(f"/heads/{HEAD}/speed", json={"pan_deg_s": 30})
    assert r.status_code == 422 and r.json()["error"] == "unsupported"    # Pelco-D can't set it
    assert c.put(f"/heads/{HEAD}/speed", json={}).status_code == 422
    assert c.put(f"/heads/{HEAD}/speed", json={"pan_deg_s": -3}).status_code == 422
    frames = c.get(f"/heads/{HEAD}/frames", params={"n": 10}).json()
    assert 0 < len(frames) <= 10 and {f["dir"] for f in frames} <= {"tx", "rx"} and all(f["hex"] for f in frames)
    assert c.get(f"/heads/{HEAD}/frames", params={"n": 0}).status_code == 422
    r = c.get(f"/heads/{HEAD}/snapshot")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"


def test_presets(live):
    c = live.client
    c.post(f"/heads/{HEAD}/move", json={"pan_steps": 1234, "tilt_steps": -321})
    _settle(live)
    r = c.post(f"/heads/{HEAD}/presets", json={"name": "door"})
    assert r.status_code == 201 and r.json()["pan"] == {"steps": 1234, "deg": 12.34}
    r = c.post(f"/heads/{HEAD}/presets", json={"name": "gate", "pan_deg": -20, "tilt_steps": 100})
    assert r.status_code == 201 and r.json()["pan"]["steps"] == -2000 and r.json()["tilt"]["steps"] == 100
    assert [p["name"] for p in c.get(f"/heads/{HEAD}/presets").json()] == ["door", "gate"]
    assert c.post(f"/heads/{HEAD}/presets/gate/goto").status_code == 202
    _settle(live)
    assert live.sim.true_steps() == pytest.approx((-2000, 100), abs=0.5)
    assert c.post(f"/heads/{HEAD}/presets/nope/goto").status_code == 404
    r = c.post(f"/heads/{HEAD}/presets", json={"name": "far", "pan_steps": 99999})
    assert r.status_code == 422 and r.json()["error"] == "limit"
    for bad in ({"name": ""}, {"name": "../x"}, {"name": "a" * 65}, {"nme": "x"}, {"name": "x", "pan_deg": 1, "pan_steps": 1}):
        assert c.post(f"/heads/{HEAD}/presets", json=bad).status_code == 422, bad
    assert c.delete(f"/heads/{HEAD}/presets/door").status_code == 204
    assert c.delete(f"/heads/{HEAD}/presets/door").status_code == 404
    assert [p["name"] for p in c.get(f"/heads/{HEAD}/presets").json()] == ["gate"]


def test_pointing_without_calibration_is_409(shared):
    live = shared
    c = live.client
    r = c.post(f"/heads/{HEAD}/point", json={"world": [0.5, 0.4, 0.0]})
    assert r.status_code == 409 and r.json()["error"] == "no_calibration"
    r = c.post(f"/heads/{HEAD}/center", json={"pixel": [100, 100]})
    assert r.status_code == 409
    assert c.post(f"/heads/{HEAD}/point", json={"world": [0.5, 0.4]}).status_code == 422
    assert c.post(f"/heads/{HEAD}/center", json={"pixel": [1, 2], "depth": -1}).status_code == 422
    r = c.get(f"/heads/{HEAD}/calibration")
    assert r.status_code == 404


def _upload_rig_truth(live):
    """The simulator rig's true model as a section 4 result (JSON-clean), uploaded: (result, response)."""
    from tests.harness import truth_result
    result = truth_result(live.sim, HEAD)
    r = live.client.put(f"/heads/{HEAD}/calibration", json=result)
    assert r.status_code == 200, r.text
    return result, r


def test_calibration_upload_activate_and_bad_bodies(live):
    c = live.client
    result, r = _upload_rig_truth(live)
    cid = r.json()["id"]
    assert r.json()["active"] and cid.startswith("c-")
    got = c.get(f"/heads/{HEAD}/calibration").json()
    assert got["id"] == cid and got["pan"]["scale"] == pytest.approx(live.sim.rig.head.pan_scale)
    h = c.get(f"/heads/{HEAD}").json()
    assert h["calibration"] == cid and h["degrees_from"] == "calibration"
    r2 = c.put(f"/heads/{HEAD}/calibration", json=result)
    assert c.put(f"/heads/{HEAD}/calibration", json={"id": cid}).json()["id"] == cid
    assert c.get(f"/heads/{HEAD}/calibration").json()["id"] == cid
    hist = c.get(f"/heads/{HEAD}/calibrations").json()
    assert hist["active"] == cid and [x["id"] for x in hist["calibrations"]] == [r2.json()["id"], cid]
    assert c.get(f"/heads/{HEAD}/calibrations/{cid}").json()["id"] == cid
    for bad, code in (({"id": "c-999"}, 404), ({"id": "zz"}, 404), ({"id": 5}, 422), ({"id": cid, "x": 1}, 422),
                      ({"K": "no"}, 422), ({}, 422), ({**result, "K": [[1, 2], [3]]}, 422)):
        r = c.put(f"/heads/{HEAD}/calibration", json=bad)
        assert r.status_code == code, (bad, r.text)
    assert c.put(f"/heads/{HEAD}/calibration", content="[]", headers={"Content-Type": "application/json"}).status_code == 422
    # pointing now works: the board centre to the principal point
    board_centre = [0.7, 0.5, 0.0]
    r = c.post(f"/heads/{HEAD}/point", json={"world": board_centre})
    assert r.status_code == 202, r.text
    j = r.json()
    assert j["error_px"] < 1.0
    _settle(live)
    assert live.sim.true_steps() == pytest.approx((j["pan"]["steps"], j["tilt"]["steps"]), abs=0.5)
    assert j["outside_coverage"] is False       # a result that doesn't say how far its views reached
    K = live.sim.rig.camera.K
    r = c.post(f"/heads/{HEAD}/center", json={"pixel": [K[0][2] + 200, K[1][2] - 100]})
    assert r.status_code == 202, r.text
    _settle(live)
    # a calibration whose detections only reached 0.1 (normalised radius) from the principal point:
    # a pixel 300 px out is extrapolated, and the answer says so; the principal point is not
    narrow = {**result, "coverage": {"max_radius_norm": 0.1}}
    assert c.put(f"/heads/{HEAD}/calibration", json=narrow).status_code == 200
    r = c.post(f"/heads/{HEAD}/point", json={"world": board_centre, "pixel": [K[0][2] + 300, K[1][2]]})
    assert r.status_code == 202, r.text
    assert r.json()["outside_coverage"] is True
    _settle(live)
    r = c.post(f"/heads/{HEAD}/point", json={"world": board_centre})
    assert r.status_code == 202 and r.json()["outside_coverage"] is False, r.text
    _settle(live)
    for pixel, outside in (([K[0][2] + 300, K[1][2]], True), ([K[0][2] + 20, K[1][2]], False)):
        r = c.post(f"/heads/{HEAD}/center", json={"pixel": pixel, "depth": 2.0})
        assert r.status_code == 202 and r.json()["outside_coverage"] is outside, (pixel, r.text)
        _settle(live)


def test_center_whose_ray_misses_the_board_plane_takes_the_heads_default_depth(sim_factory, serve_factory,
                                                                               config_factory):
    """Looking away from the board (pan 150 deg), no pixel's ray meets its plane: the core takes
    heads.default_depth_m along the ray (it used to refuse the move); one that meets it still uses it."""
    import numpy as np

    from calibration.reposition import ray_world_at
    sim = sim_factory("pelco-d", camera=False)
    config = config_factory([sim])
    config.heads[0].default_depth_m = 7.5
    live = serve_factory(config)
    live.sim = sim
    live.wait_connected(HEAD)
    _upload_rig_truth(live)
    truth = sim.rig.model()
    K = sim.rig.camera.K
    pixel = [K[0][2] + 200, K[1][2] - 100]
    c = live.client
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 15000, "tilt_steps": 0}).status_code == 202
    _settle(live)
    steps = live.sim.true_steps()
    origin, d = ray_world_at(truth, np.array(pixel, float), *steps)
    assert -origin[2] / d[2] < 0, "the ray must miss the board plane here for this test to mean anything"
    r = c.post(f"/heads/{HEAD}/center", json={"pixel": pixel})
    assert r.status_code == 202, r.text
    assert r.json()["world"] == pytest.approx(list(origin + 7.5 * d), abs=1e-6)
    assert r.json()["error_px"] < 1.0
    _settle(live)
    # the point 7.5 m out along that ray is now on the principal point (the rig's truth says)
    uv = np.asarray(truth.project_steps((origin + 7.5 * d)[None], *live.sim.true_steps()), float).reshape(2)
    assert np.hypot(uv[0] - K[0][2], uv[1] - K[1][2]) < 1.5
    # facing the board again, the ray meets its plane and that is the depth (not 7.5 m)
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
    _settle(live)
    origin, d = ray_world_at(truth, np.array(pixel, float), *live.sim.true_steps())
    r = c.post(f"/heads/{HEAD}/center", json={"pixel": pixel, "move": False})
    assert r.status_code == 202, r.text
    assert r.json()["world"][2] == pytest.approx(0.0, abs=1e-9)
    assert r.json()["world"] == pytest.approx(list(origin - origin[2] / d[2] * d), abs=1e-6)


def _with(result, path, value):
    """A deep copy of ``result`` with ``path`` (keys and indices) set to ``value``."""
    out = json.loads(json.dumps(result))
    obj = out
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value
    return out


def test_implausible_calibration_upload_is_refused_and_the_active_one_stays(live):
    c = live.client
    result, r = _upload_rig_truth(live)
    cid = r.json()["id"]
    stored = [x["id"] for x in c.get(f"/heads/{HEAD}/calibrations").json()["calibrations"]]
    for path, value, key, shown in (
            (("T_base_world", 0, 3), 1e308, "T_base_world", "1e+308"),
            (("T_base_world", 1, 3), 2500.0, "T_base_world", "2500.0"),
            (("T_tilt_cam", 2, 3), 3.0, "T_tilt_cam", "3.0"),
            (("T_tilt_cam", 0, 0), 0.9, "T_tilt_cam", "not a rotation"),
            (("T_base_world", 3), [0, 0, 1, 1], "T_base_world", "[0.0, 0.0, 1.0, 1.0]"),
            (("pan", "scale"), 1e308, "pan.scale", "1e+308"),
            (("tilt", "scale"), 1e-12, "tilt.scale", "1e-12"),
            (("pan", "scale"), 0.5, "pan.scale", "0.5"),
            (("tilt", "offset"), 1e300, "tilt.offset", "1e+300"),
            (("K", 0, 0), 1e308, "K", "1e+308"),
            (("K", 1, 1), -5.0, "K", "fy=-5.0"),
            (("K", 0, 2), 9000.0, "K", "cx=9000.0"),
            (("image_size",), [1280, -960], "image_size", "-960"),
            (("image_size",), [1280, 960.5], "image_size", "960.5"),
            (("dist", 0), 1e308, "dist[0]", "1e+308"),
            (("dist", 3), 2.0, "dist[3]", "2.0")):
        bad = _with(result, path, value)
        r = c.put(f"/heads/{HEAD}/calibration", json=bad)
        assert r.status_code == 422, (path, value, r.text)
        j = r.json()
        assert j["error"] == "invalid" and j["key"] == key, (path, j)
        assert key in j["detail"] and shown in j["detail"], (path, j)
    # a non-finite number (Python's json reads NaN and Infinity) and an int too large for a float
    for text, key in (('"pan": {"scale": NaN, "offset": 0.0}', "pan.scale"),
                      ('"tilt": {"scale": Infinity, "offset": 0.0}', "tilt.scale")):
        body = json.dumps({k: v for k, v in result.items() if k != key.split(".")[0]})[:-1] + ", " + text + "}"
        r = c.put(f"/heads/{HEAD}/calibration", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and r.json().get("key") == key, r.text
    big = json.dumps(result).replace('"stations": 20', '"stations": 20, "K": [[1' + "0" * 400 + ', 0, 645], '
                                     '[0, 1100, 478], [0, 0, 1]]', 1)
    r = c.put(f"/heads/{HEAD}/calibration", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json().get("key") == "K", r.text
    # nothing was stored, and the calibration that was active still is
    assert c.get(f"/heads/{HEAD}/calibration").json()["id"] == cid
    hist = c.get(f"/heads/{HEAD}/calibrations").json()
    assert hist["active"] == cid and [x["id"] for x in hist["calibrations"]] == stored


def test_runs_unknown_and_refusals(shared):
    live = shared
    c = live.client
    for path in ("/calibrations/r-999", "/calibrations/bogus", "/calibrations/r-999/events",
                 "/calibrations/r-1/stations/0/image"):
        assert c.get(path).status_code == 404, path
    assert c.post("/calibrations/r-999/cancel").status_code == 404
    for bad in ({"pan_range_deg": [10, -10]}, {"stations": 1}, {"stations": 10 ** 6}, {"pan_range_deg": [1]},
                {"tilt_range_deg": [0, 1000]}, {"bogus": 1}):
        assert c.post(f"/heads/{HEAD}/calibrations", json=bad).status_code == 422, bad


def test_events_stream_reports_moves(live):
    c = live.client
    seen = []
    with httpx.Client(base_url=live.url + "/api/v1", timeout=10) as sc:
        with sc.stream("GET", "/events", params={"head": HEAD}) as resp:
            assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/event-stream")
            c.post(f"/heads/{HEAD}/move", json={"pan_steps": 400})
            end = time.monotonic() + 8
            for line in resp.iter_lines():
                if line.startswith("data: "):
                    seen.append(json.loads(line[6:]))
                    kinds = [e["type"] for e in seen]
                    # the state the move changed may come with the poll that saw it arrive, just after
                    if {"move_completed", "state"} <= set(kinds) or time.monotonic() > end:
                        break
    kinds = [e["type"] for e in seen]
    assert "move_started" in kinds and "state" in kinds and "move_completed" in kinds, kinds
    assert kinds.index("move_started") < kinds.index("move_completed"), kinds
    done = seen[kinds.index("move_completed")]
    assert done["head"] == HEAD and done["position_steps"][0] == 400 and done["reason"] == "arrived"


def _read_events(sc, until, headers=None, params=None, limit_s=8.0):
    """Events (data, SSE id) from /events until ``until(event)`` is true or ``limit_s`` passes."""
    got = []
    with sc.stream("GET", "/events", headers=headers or {}, params={"head": HEAD, **(params or {})}) as resp:
        assert resp.status_code == 200, resp.read()
        end, sse_id = time.monotonic() + limit_s, None
        for line in resp.iter_lines():
            if line.startswith("id: "):
                sse_id = int(line[4:])
            elif line.startswith("data: "):
                got.append((json.loads(line[6:]), sse_id))
                if until(got[-1][0]):
                    break
            if time.monotonic() > end:
                break
    return got


def test_events_missed_while_disconnected_are_replayed_on_reconnect(live):
    c = live.client
    with httpx.Client(base_url=live.url + "/api/v1", timeout=10) as sc:
        # a client sees one event, then drops the connection
        c.post(f"/heads/{HEAD}/move", json={"pan_steps": 150})
        seen = _read_events(sc, lambda e: True, params={"replay": 1})
        (last, last_id), = seen
        assert last["event_id"] == last_id and last["replayed"] is True    # history, not news
        # while it is away, a whole move happens
        c.post(f"/heads/{HEAD}/move", json={"pan_steps": -150})
        _settle(live)
        # EventSource reconnects with Last-Event-ID: it gets what it missed, in order, nothing twice
        missed = _read_events(sc, lambda e: e["type"] == "move_completed" and e["position_steps"][0] == -150,
                              headers={"Last-Event-ID": str(last_id)})
        ids = [e["event_id"] for e, _ in missed]
        assert ids == sorted(ids) and ids[0] > last_id and len(set(ids)) == len(ids), ids
        assert all(sse == e["event_id"] for e, sse in missed)
        kinds = [e["type"] for e, _ in missed]
        assert "move_started" in kinds and kinds[-1] == "move_completed", kinds
        assert all(e["head"] == HEAD and "replayed" not in e for e, _ in missed)
        # an id from before a restart (or long gone from the buffer) is told to re-read the state
        (gap, _), = _read_events(sc, lambda e: True, params={"since": 1})
        assert gap["type"] == "gap" and "re-read" in gap["detail"]
        for bad in ({"since": -1}, {"replay": 5000}):
            assert sc.get("/events", params=bad).status_code == 422, bad
        r = sc.get("/events", headers={"Last-Event-ID": "yesterday"})
        assert r.status_code == 422 and "Last-Event-ID" in r.json()["detail"]


def test_system_endpoints(live):
    c = live.client
    assert c.get("/whoami").json() == {"role": "admin", "auth_required": False, "name": "local"}
    h = httpx.get(live.url + "/healthz").json()
    assert h["ok"] and h["heads"] == {HEAD: True} and h["database"] == "ok"
    m = c.get("/metrics")
    assert m.status_code == 200
    assert f'pantilt_head_commands_total{{command="poll",head="{HEAD}"}}' in m.text
    assert "pantilt_head_command_seconds_bucket" in m.text and "pantilt_head_reconnects" in m.text
    c.post(f"/heads/{HEAD}/move", json={"pan_steps": 5})
    log = c.get("/audit", params={"head": HEAD}).json()
    assert log[0]["action"] == "move" and log[0]["who"] == "local"
    # responses are counted by route and status (a stream when it opens)
    with c.stream("GET", "/events") as r:
        assert r.status_code == 200
        m = c.get("/metrics").text
    for method, route, code in (("POST", "/heads/{head_id}/move", "202"), ("GET", "/events", "200"),
                                ("GET", "/whoami", "200")):
        assert f'pantilt_http_responses_total{{method="{method}",route="{route}",status="{code}"}} 1.0' in m, route
    assert httpx.get(live.url + "/").status_code == 200
    spec = c.get("/openapi.json").json()
    assert "/api/v1/heads/{head_id}/move" in spec["paths"]


def test_flir_head_moves_speed_and_velocity(sim_factory, serve_factory, config_factory):
    sim = sim_factory("flir-ptu", camera=False)
    live = serve_factory(config_factory([sim]))
    live.wait_connected("ptu1")
    c = live.client
    h = c.get("/heads/ptu1").json()
    assert h["protocol"] == "flir-ptu" and h["limits"]["pan_steps"] == [-3090, 3090]
    assert h["limits"]["resolution_deg"]["pan"] == pytest.approx(185.1428 / 3600, rel=1e-4)
    r = c.put("/heads/ptu1/speed", json={"pan_deg_s": 50.0, "tilt_deg_s": 40.0})
    assert r.status_code == 200, r.text
    assert r.json()["pan_steps_s"] == pytest.approx(50.0 / (185.1428 / 3600), rel=1e-3)
    r = c.post("/heads/ptu1/move", json={"pan_deg": 10.0, "tilt_deg": -5.0})
    assert r.status_code == 202
    target = r.json()["target"]
    assert target["pan"]["steps"] == round(10.0 / (185.1428 / 3600)) and abs(target["pan"]["deg"] - 10.0) < 0.03
    live.wait_idle("ptu1")
    assert sim.true_steps() == pytest.approx((target["pan"]["steps"], target["tilt"]["steps"]), abs=0.5)
    before = sim.true_steps()
    r = c.post("/heads/ptu1/move", json={"tilt_steps": 605})
    assert r.status_code == 422 and r.json()["limits"] == [-907, 604]
    assert sim.true_steps() == before
    assert c.post("/heads/ptu1/velocity", json={"pan_deg_s": -10, "timeout_s": 0.3}).status_code == 202
    time.sleep(1.0)
    assert not sim.sim.head.moving(time.monotonic()) and sim.true_steps()[0] < before[0] - 10


def test_a_move_may_carry_a_speed_and_a_pelco_head_says_it_moves_at_its_own(sim_factory, serve_factory,
                                                                            config_factory):
    flir, pelco = sim_factory("flir-ptu", camera=False), sim_factory("pelco-d", camera=False)
    live = serve_factory(config_factory([flir, pelco], ids=["ptu1", "pelco1"]))
    for h in ("ptu1", "pelco1"):
        live.wait_connected(h)
    c, res = live.client, 185.1428 / 3600
    axes = flir.sim.engine.axes
    r = c.post("/heads/ptu1/move", json={"pan_deg": 5.0, "speed": {"pan_deg_s": 20.0, "tilt_deg_s": 10.0}})
    assert r.status_code == 202, r.text
    sp = r.json()["speed"]
    assert sp["accepted"] is True and sp["pan_steps_s"] == pytest.approx(20.0 / res, abs=0.01)
    assert (axes["pan"].desired_speed, axes["tilt"].desired_speed) == (round(20.0 / res), round(10.0 / res))
    live.wait_idle("ptu1")
    assert flir.true_steps()[0] == pytest.approx(round(5.0 / res), abs=0.5)
    # a speed the body can't mean is refused by name, and nothing moves
    before = flir.true_steps()
    for bad in ({"pan_deg": 1.0, "speed": {"pan_deg_s": 0}}, {"pan_deg": 1.0, "speed": {}},
                {"pan_deg": 1.0, "speed": {"pan_deg_s": 5, "zoom": 1}}):
        r = c.post("/heads/ptu1/move", json=bad)
        assert r.status_code == 422 and "speed" in r.json()["detail"], (bad, r.text)
    time.sleep(0.2)
    assert flir.true_steps() == before
    # Pelco-D can't set a position move's speed: the move goes anyway, and the answer says why
    r = c.post("/heads/pelco1/move", json={"pan_steps": 300, "speed": {"pan_deg_s": 20.0}})
    assert r.status_code == 202, r.text
    assert r.json()["speed"]["accepted"] is False and r.json()["speed"]["note"]
    live.wait_idle("pelco1")
    assert pelco.true_steps()[0] == pytest.approx(300, abs=0.5)
    assert c.post("/heads/ptu1/move", json={"pan_deg": 0.0}).json()["speed"] is None     # none asked, none said


def test_snapshot_of_a_head_without_camera_is_404_not_an_outage(sim_factory, serve_factory):
    from tests.harness import make_config
    sim = sim_factory("pelco-d", camera=False)
    live = serve_factory(make_config([sim]))
    live.wait_connected(HEAD)
    r = live.client.get(f"/heads/{HEAD}/snapshot")
    assert r.status_code == 404 and "no camera" in r.json()["detail"] and r.json()["error"] == "not_found"
