"""Clients misusing the API: garbage on the jog channel, booleans for numbers, streams that must end.

Real app under uvicorn, real simulator over TCP, real SQLite file (see conftest.py).
"""

from __future__ import annotations

import json
import threading
import time

import pytest

from tests.service.test_link_faults import FAST

HEAD = "pelco1"


@pytest.fixture
def serve_head(sim_factory, serve_factory, config_factory):
    """Start a simulated Pelco-D head (options for the simulator) and the service on it: (sim, live)."""
    def start(**sim_options):
        sim = sim_factory("pelco-d", **sim_options)
        live = serve_factory(config_factory([sim]))
        live.wait_connected(HEAD, 15)
        return sim, live
    return start


@pytest.fixture
def live(serve_head):
    sim, live = serve_head(camera=False, **FAST)
    live.wait_idle(HEAD)
    live.sim = sim
    return live


@pytest.mark.timeout(60)
def test_jog_channel_survives_garbage_and_answers_each_message(live):
    """A binary frame or JSON nested past the parser's depth is an error message, not a dropped socket."""
    from websockets.sync.client import connect
    url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    start = live.sim.true_steps()
    with connect(url) as ws:
        for bad in (b"\x00\x01 binary", '{"pan":' * 5000 + "1" + "}" * 5000, "[" * 100000):
            ws.send(bad)
            msg = json.loads(ws.recv(3))
            assert msg["type"] == "error" and msg["error"] == "validation", msg
        ws.send(json.dumps({"pan": 0.0, "tilt": 0.0}))
        assert json.loads(ws.recv(3))["type"] == "ok"     # still open and listening
    time.sleep(0.3)
    assert live.sim.true_steps() == pytest.approx(start, abs=0.5)


@pytest.mark.timeout(60)
def test_jog_reports_the_same_error_kinds_as_rest(live):
    """A refused jog message names the refusal as REST does ("busy", "limit"), not a Python class name."""
    from websockets.sync.client import connect
    live.service.worker(HEAD).lease("r-test")      # as a calibration run holds it
    try:
        rest = live.client.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 5.0})
        assert rest.status_code == 409
        url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
        start = live.sim.true_steps()
        with connect(url) as ws:
            ws.send(json.dumps({"pan": 1.0, "tilt": 0.0, "speed": 0.5}))
            msg = json.loads(ws.recv(3))
        assert msg["type"] == "error" and msg["error"] == rest.json()["error"] == "busy", msg
        assert "r-test" in msg["detail"]
        time.sleep(0.2)
        assert live.sim.true_steps() == pytest.approx(start, abs=0.5)
    finally:
        live.service.worker(HEAD).release("r-test")


@pytest.mark.timeout(60)
def test_jog_to_an_unknown_head_closes_with_4404(live):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    url = live.url.replace("http", "ws") + "/api/v1/heads/no-such-head/jog"
    with connect(url) as ws:
        with pytest.raises(ConnectionClosed) as e:
            ws.recv(3)
    assert e.value.rcvd is not None and e.value.rcvd.code == 4404, e.value
    assert "no-such-head" in e.value.rcvd.reason


@pytest.mark.timeout(60)
def test_booleans_are_not_numbers(live):
    """``true`` for a step count or a speed is a client bug: 422 naming the field, and nothing moves."""
    from websockets.sync.client import connect
    c = live.client
    start = live.sim.true_steps()
    for path, body, field in (("move", {"pan_steps": True}, "pan_steps"),
                              ("move", {"tilt_deg": False, "relative": True}, "tilt_deg"),
                              ("velocity", {"pan_deg_s": True, "timeout_s": 0.5}, "pan_deg_s"),
                              ("velocity", {"pan_deg_s": 5.0, "timeout_s": True}, "timeout_s"),
                              ("presets", {"name": "b", "pan_steps": True, "tilt_steps": 0}, "pan_steps")):
        r = c.post(f"/heads/{HEAD}/{path}", json=body)
        assert r.status_code == 422, (path, body, r.text)
        assert field in r.json()["detail"], r.text
    url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    with connect(url) as ws:
        ws.send(json.dumps({"pan": True, "speed": 1}))
        msg = json.loads(ws.recv(3))
        assert msg["type"] == "error" and "pan" in msg["detail"], msg
    time.sleep(0.5)
    assert live.sim.true_steps() == pytest.approx(start, abs=0.5), "a boolean moved the head"
    # the real thing still works
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 1, "relative": True}).status_code == 202


@pytest.mark.timeout(60)
def test_events_of_a_finished_run_end_while_other_events_flow(serve_head):
    """A finished run's stream ends, even resumed past its last event while the bus is busy."""
    sim, live = serve_head(camera=True, **FAST)
    c = live.client
    r = c.post(f"/heads/{HEAD}/calibrations", json={"stations": 9})
    assert r.status_code == 202, r.text
    rid = r.json()["id"]
    assert c.post(f"/calibrations/{rid}/cancel").status_code == 200
    end = time.monotonic() + 10
    while c.get(f"/calibrations/{rid}").json()["state"] not in ("cancelled", "failed", "succeeded"):
        assert time.monotonic() < end
        time.sleep(0.1)
    stop = threading.Event()

    def chatter():   # other heads' events, twice a second: never 5 s of silence on the bus
        while not stop.is_set():
            live.service.bus.publish({"type": "state", "head": "elsewhere"})
            time.sleep(0.5)
    t = threading.Thread(target=chatter, daemon=True)
    t.start()
    try:
        for headers in ({}, {"Last-Event-ID": "999999999"}):
            t0 = time.monotonic()
            with c.stream("GET", f"/calibrations/{rid}/events", headers=headers, timeout=12) as r:
                assert r.status_code == 200
                body = r.read().decode()
            assert time.monotonic() - t0 < 7, f"the stream of finished run {rid} did not end ({headers})"
            if not headers:
                assert '"type":"finished"' in body
    finally:
        stop.set()
        t.join(2)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("field, value", [
    ("T_base_world", [[1, 0, 0, 1e308], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
    ("T_tilt_cam", [[1, 0, 0, 1e308], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
    ("pan", {"scale": 1e308, "offset": 0.0})])
def test_pointing_through_an_absurd_calibration_is_a_4xx_not_a_500(live, field, value):
    """An uploaded calibration whose numbers overflow: refused at upload, or pointing through it says why."""
    from pantilt_service.api.routes.calibrations import RESULT_EXAMPLE
    c = live.client
    r = c.put(f"/heads/{HEAD}/calibration", json={**RESULT_EXAMPLE, "head": HEAD, field: value})
    if r.status_code == 200:
        for path, body in (("point", {"world": [0.7, 0.5, 0.0], "move": False}),
                           ("point", {"world": [0.0, 0.0, 0.0], "move": False}),
                           ("center", {"pixel": [640, 480], "move": False}),
                           ("center", {"pixel": [0, 0], "depth": 1e-300, "move": False})):
            r = c.post(f"/heads/{HEAD}/{path}", json=body)
            assert r.status_code < 500, (path, body, r.text)
            if r.status_code >= 400:
                assert r.json()["detail"], r.text
    else:
        assert r.status_code == 422, r.text


@pytest.mark.timeout(60)
@pytest.mark.parametrize("content, says", [
    (b'{"pan_steps": 1' + b"0" * 5000 + b"}", "digits"),
    (b"[" * 100000 + b"]" * 100000, "nested"),
    (b'{"pan_steps": 1, "x": "\xff\xfe"}', "UTF-8")])
def test_a_body_the_json_parser_gives_up_on_says_why(live, content, says):
    r = live.client.post(f"/heads/{HEAD}/move", content=content, headers={"Content-Type": "application/json"})
    assert 400 <= r.status_code < 500, r.text
    assert says.lower() in r.json()["detail"].lower(), r.text


@pytest.mark.timeout(60)
def test_a_zero_relative_move_during_a_move_reports_the_move_going_on(serve_head):
    """Nothing to do, so the head goes on to the target in flight: that is the target to report."""
    sim, live = serve_head(camera=False)
    c = live.client
    r = c.post(f"/heads/{HEAD}/move", json={"pan_steps": 2500, "tilt_steps": 300})
    assert r.status_code == 202, r.text
    time.sleep(0.3)
    assert sim.sim.head.moving(time.monotonic())
    r = c.post(f"/heads/{HEAD}/move", json={"pan_steps": 0, "tilt_steps": 0, "relative": True})
    assert r.status_code == 202, r.text
    assert r.json()["target"]["pan"]["steps"] == 2500 and r.json()["target"]["tilt"]["steps"] == 300, r.text
    live.wait_idle(HEAD)
    assert sim.true_steps() == pytest.approx((2500, 300), abs=0.5)


@pytest.mark.timeout(60)
def test_closing_a_jog_socket_does_not_halt_a_newer_move_of_another_client(serve_head):
    """The newest move wins: a jog that was replaced by a REST move must not stop that move as it closes."""
    from websockets.sync.client import connect
    sim, live = serve_head(camera=False)
    url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    with connect(url) as ws:
        ws.send(json.dumps({"pan": 0.5, "speed": 0.5}))
        assert json.loads(ws.recv(3))["type"] == "ok"
        time.sleep(0.2)
        r = live.client.post(f"/heads/{HEAD}/move", json={"pan_steps": -600, "tilt_steps": 100})
        assert r.status_code == 202, r.text
        time.sleep(0.05)
    live.wait_idle(HEAD)
    assert sim.sim.head.wait_idle(5)
    assert sim.true_steps() == pytest.approx((-600, 100), abs=0.5), "the jog's close halted the newer move"
    # a jog that is still the newest move is stopped at once by closing
    with connect(url) as ws:
        ws.send(json.dumps({"pan": 0.5, "speed": 0.5}))
        assert json.loads(ws.recv(3))["type"] == "ok"
        time.sleep(0.2)
        assert sim.sim.head.moving(time.monotonic())
    t0 = time.monotonic()
    assert sim.sim.head.wait_idle(3)
    assert time.monotonic() - t0 < 0.35, "closing the jog socket did not stop the head before its dead-man"


@pytest.mark.timeout(90)
def test_a_halt_during_a_run_ends_it_saying_it_was_halted(serve_head):
    """An operator's halt stops the run's move: the run ends naming the halt, not 'an obstacle'."""
    sim, live = serve_head(camera=True)
    c = live.client
    r = c.post(f"/heads/{HEAD}/calibrations", json={"stations": 9})
    assert r.status_code == 202, r.text
    rid = r.json()["id"]
    end = time.monotonic() + 20
    while not sim.sim.head.moving(time.monotonic()):
        assert time.monotonic() < end, "the run never moved the head"
        time.sleep(0.01)
    assert c.post(f"/heads/{HEAD}/halt").status_code == 200
    while (run := c.get(f"/calibrations/{rid}").json())["state"] in ("queued", "running"):
        assert time.monotonic() < end, "the run went on after the halt"
        time.sleep(0.05)
    assert run["state"] == "cancelled" and run["halted"] is True, run   # (issue 25: a halted run says so)
    assert "halt" in run["error"] and "obstacle" not in run["error"], run["error"]
    assert "POST /" not in run["error"], "a route is no word an operator (or an ONVIF, MQTT user) halted by"
    assert sim.sim.head.wait_idle(3)
    at = sim.true_steps()
    time.sleep(0.5)
    assert sim.true_steps() == pytest.approx(at, abs=0.5), "the head moved on after the halt"
    assert c.get(f"/heads/{HEAD}").json()["leased_by"] is None


@pytest.mark.timeout(60)
def test_an_uploaded_calibration_nested_too_deep_is_refused_before_it_is_stored(live):
    """JSON that parses but can't be served back (pydantic's serialisation depth) must not be stored."""
    from pantilt_service.api.routes.calibrations import RESULT_EXAMPLE
    c = live.client
    notes = "x"
    for _ in range(500):
        notes = [notes]
    r = c.put(f"/heads/{HEAD}/calibration", json={**RESULT_EXAMPLE, "head": HEAD, "notes": notes})
    assert r.status_code == 422, r.text
    assert "nested" in r.json()["detail"], r.text
    assert c.get(f"/heads/{HEAD}/calibrations").json()["calibrations"] == []
    assert c.get(f"/heads/{HEAD}/calibration").status_code == 404
    # a sensible extra field is still kept
    r = c.put(f"/heads/{HEAD}/calibration", json={**RESULT_EXAMPLE, "head": HEAD, "notes": {"by": ["me"]}})
    assert r.status_code == 200, r.text
    assert c.get(f"/heads/{HEAD}/calibration").json()["notes"] == {"by": ["me"]}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("path, body", [("point", {"world": [0.7, 0.5, 0.0]}), ("center", {"pixel": [700, 500]})])
def test_a_superseded_point_or_center_is_answered_as_a_superseded_move(serve_head, path, body):
    """Like move, home and preset go-to: 202 saying superseded (ONVIF: the newest move wins), not a 409."""
    import concurrent.futures

    from pantilt_service.api.routes.calibrations import RESULT_EXAMPLE
    sim, live = serve_head(camera=False, faults={"latency_ms": 250.0}, **FAST)
    live.wait_idle(HEAD)
    c = live.client
    assert c.put(f"/heads/{HEAD}/calibration", json={**RESULT_EXAMPLE, "head": HEAD}).status_code == 200
    w = live.service.worker(HEAD)
    w.submit("call", "position")          # keeps the worker on the slow line for a while
    with concurrent.futures.ThreadPoolExecutor(1) as ex:
        import httpx
        fut = ex.submit(httpx.post, f"{live.url}/api/v1/heads/{HEAD}/{path}", json=body, timeout=15)
        end = time.monotonic() + 5
        while not w.pending_moves:
            assert time.monotonic() < end, "the pointing move was never queued"
            time.sleep(0.002)
        r = c.post(f"/heads/{HEAD}/move", json={"pan_steps": 10, "tilt_steps": 0})
        assert r.status_code == 202, r.text
        r = fut.result(15)
    assert r.status_code == 202, r.text
    assert r.json()["superseded"] is True and r.json()["accepted"] is True, r.text
    live.wait_idle(HEAD)
    assert sim.true_steps() == pytest.approx((10, 0), abs=0.5)


@pytest.mark.timeout(60)
def test_a_body_of_many_unknown_fields_is_one_short_422(live):
    """90 000 unknown fields (1 MB) must not make 90 000 errors: 8 MB back and seconds of the event loop
    (a halt waited behind two such requests for ~4 s)."""
    body = "{" + ",".join(f'"k{i}":0' for i in range(90000)) + "}"
    r = live.client.post(f"/heads/{HEAD}/move", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text[:300]
    assert len(r.content) < 5000, f"{len(r.content)} bytes of errors"
    assert "k0" in r.json()["detail"] and "90000" in r.json()["detail"], r.json()["detail"]
    # and an ordinary typo still names the field
    r = live.client.post(f"/heads/{HEAD}/move", json={"pan_step": 10})
    assert r.status_code == 422 and "pan_step" in r.json()["detail"], r.text


@pytest.mark.timeout(60)
def test_a_filtered_event_stream_keeps_alive_while_other_heads_chatter(live, monkeypatch):
    """``?head=`` drops the other heads' events; the stream must still send its keep-alive comments,
    else a proxy's read timeout cuts a quiet head's stream while the bus is busy."""
    from pantilt_service.api.routes import events
    monkeypatch.setattr(events, "KEEPALIVE_S", 0.5)
    stop = threading.Event()

    def chatter():
        while not stop.is_set():
            live.service.bus.publish({"type": "state", "head": "elsewhere"})
            time.sleep(0.1)
    t = threading.Thread(target=chatter, daemon=True)
    t.start()
    try:
        with live.client.stream("GET", "/events", params={"head": HEAD}, timeout=10) as r:
            assert r.status_code == 200
            t0, seen = time.monotonic(), 0
            for line in r.iter_lines():
                if line.startswith(": keep-alive"):
                    seen += 1
                    if seen == 2:
                        break
                assert time.monotonic() - t0 < 4, "no keep-alive while other heads' events flowed"
    finally:
        stop.set()
        t.join(2)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ["velocity", "move_to"])
def test_a_halt_between_the_workers_last_check_and_the_wire_still_stops_the_move(serve_head, kind):
    """The worker checks for a newer halt just before sending a move; a halt landing right after that
    check went out first and the move after it: the head moved on after 'halted' (a velocity
    move for its whole dead-man). The port stays held from the check until the move is sent."""
    import concurrent.futures
    sim, live = serve_head(camera=False)
    live.wait_idle(HEAD)
    w = live.service.worker(HEAD)
    real = getattr(w.unit, kind)
    inside = threading.Event()

    def preempted(*args):   # the worker thread losing the CPU between the check and the send
        inside.set()
        time.sleep(0.3)
        return real(*args)
    setattr(w.unit, kind, preempted)
    body = ({"pan_deg_s": 5.0, "timeout_s": 5.0} if kind == "velocity" else {"pan_steps": 3000, "tilt_steps": 0})
    with concurrent.futures.ThreadPoolExecutor(1) as ex:
        import httpx
        fut = ex.submit(httpx.post, f"{live.url}/api/v1/heads/{HEAD}/{'velocity' if kind == 'velocity' else 'move'}",
                        json=body, timeout=15)
        assert inside.wait(5)
        r = live.client.post(f"/heads/{HEAD}/halt")
        assert r.status_code == 200, r.text
        assert fut.result(15).status_code in (202, 409)
    time.sleep(0.3)
    at = sim.true_steps()
    time.sleep(0.7)
    assert sim.true_steps() == pytest.approx(at, abs=0.5), f"the head kept moving after the halt ({kind})"
    assert not sim.sim.head.moving(time.monotonic())
    live.wait_idle(HEAD, 5)   # and the worker knows it: no move left behind in flight, no dead-man armed
