"""Bad input an adversarial pass found: Unicode digits in ids, names that differ by a newline,
numbers as strings, huge names echoed back, and the connection a 500 took down with it.

Real app under uvicorn, real simulator over TCP, real SQLite file (see conftest.py).
"""

from __future__ import annotations

import copy
import http.client
import json

import pytest

from tests.service.test_link_faults import FAST

HEAD = "pelco1"


@pytest.fixture
def live(sim_factory, serve_factory, config_factory):
    sim = sim_factory("pelco-d", camera=True, **FAST)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    live.sim = sim
    return live


def _result():
    from pantilt_service.api.routes.calibrations import RESULT_EXAMPLE
    return {**copy.deepcopy(RESULT_EXAMPLE), "head": HEAD}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("bad", ["r-²", "r-١", "r-１", "c-²", "c-١", "r-1\n", "c-1\n"])
def test_ids_take_ascii_digits_only(live, bad):
    """'r-²' was a 500 on every route taking an id; 'r-١' (Arabic-Indic one) silently meant r-1."""
    store = live.service.store
    rid = store.create_run(HEAD, {"stations": 3}, "test", state="failed")
    cid = store.add_calibration(HEAD, _result(), source="test")
    assert (rid, cid) == ("r-1", "c-1")
    c = live.client
    enc = bad.replace("\n", "%0A")
    kind = "run" if bad.startswith("r") else "calibration"
    requests = ([("GET", f"/calibrations/{enc}", None), ("POST", f"/calibrations/{enc}/cancel", None),
                 ("GET", f"/calibrations/{enc}/events", None), ("GET", f"/calibrations/{enc}/stations/0/image", None)]
                if kind == "run" else
                [("GET", f"/heads/{HEAD}/calibrations/{enc}", None), ("PUT", f"/heads/{HEAD}/calibration", {"id": bad}),
                 ("POST", f"/heads/{HEAD}/calibrations", {"stations": 9, "intrinsics_from": bad})])
    for method, path, body in requests:
        r = c.request(method, path, json=body)
        assert r.status_code in (404, 422), (method, path, r.status_code, r.text)
        assert repr(bad) in r.json()["detail"] or bad.strip() in r.json()["detail"], r.text
    # and the real ids still work
    assert c.get(f"/calibrations/{rid}").status_code == 200
    assert c.get(f"/heads/{HEAD}/calibrations/{cid}").status_code == 200


@pytest.mark.timeout(60)
def test_after_a_500_the_keep_alive_connection_still_serves(live):
    """uvicorn closed the connection after any 500 (Starlette re-raises once its handler answered), so the
    client's next request on it was reset."""
    store = live.service.store
    real = store.list_presets
    calls = []

    def broken(head):   # a bug in the route, once
        calls.append(head)
        if len(calls) == 1:
            raise RuntimeError("internal detail 5150")
        return real(head)
    store.list_presets = broken
    conn = http.client.HTTPConnection("127.0.0.1", live.port, timeout=10)
    conn.auto_open = 0   # never reconnect behind the test's back: the second request must use this socket
    conn.connect()
    sock = conn.sock
    conn.request("GET", f"/api/v1/heads/{HEAD}/presets")
    r = conn.getresponse()
    body = json.loads(r.read())
    assert r.status == 500 and body["error"] == "internal", body
    assert "5150" not in json.dumps(body)            # the reason stays in the log
    assert (r.getheader("connection") or "").lower() != "close"
    for path in (f"/api/v1/heads/{HEAD}/presets", f"/api/v1/heads/{HEAD}"):
        conn.request("GET", path)
        r = conn.getresponse()
        assert r.status == 200, r.read()
        r.read()
    assert conn.sock is sock
    conn.close()
    text = live.client.get("/metrics").text
    assert 'status="500"' in text, "the 500 was not counted"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", ["door\n", "door ", " door", "do\tor", "door\r\n", "door\x00", "door\x7f"])
def test_preset_names_with_control_characters_or_outer_whitespace_are_refused(live, name):
    c = live.client
    assert c.post(f"/heads/{HEAD}/presets", json={"name": "door", "pan_steps": 10, "tilt_steps": 0}).status_code == 201
    r = c.post(f"/heads/{HEAD}/presets", json={"name": name, "pan_steps": 900, "tilt_steps": 0})
    assert r.status_code == 422, r.text
    assert "name" in r.json()["detail"] and ("control" in r.json()["detail"] or "whitespace" in r.json()["detail"])
    from urllib.parse import quote
    # going to or deleting takes any name a preset is stored under (tests/service/test_core_rules.py):
    # this one is not stored, so there is nothing to go to
    for method, path in (("POST", f"/heads/{HEAD}/presets/{quote(name)}/goto"),
                         ("DELETE", f"/heads/{HEAD}/presets/{quote(name)}")):
        r = c.request(method, path)
        assert r.status_code == 404 and r.json()["error"] == "not_found", (method, path, r.status_code, r.text)
    assert [p["name"] for p in c.get(f"/heads/{HEAD}/presets").json()] == ["door"]
    assert c.post(f"/heads/{HEAD}/presets", json={"name": "door 2.b_c-d", "pan_steps": 1, "tilt_steps": 0}
                  ).status_code == 201


@pytest.mark.timeout(60)
@pytest.mark.parametrize("field, path, value", [
    ("K", (0, 0), "1100"), ("K", (1, 1), True), ("T_tilt_cam", (0, 3), "0.02"), ("T_base_world", (3, 3), None),
    ("dist", (0,), "-0.08"), ("pan", ("scale",), "8.976e-4")])
def test_an_uploaded_calibration_with_numbers_as_strings_is_refused(live, field, path, value):
    """It was stored, activated and served back with strings where the spec has numbers."""
    c = live.client
    result = _result()
    target = result[field]
    for k in path[:-1]:
        target = target[k]
    target[path[-1]] = value
    r = c.put(f"/heads/{HEAD}/calibration", json=result)
    assert r.status_code == 422, r.text
    assert r.json()["key"].startswith(field) and field in r.json()["detail"], r.text
    assert c.get(f"/heads/{HEAD}/calibrations").json()["calibrations"] == []


@pytest.mark.timeout(60)
def test_error_messages_echo_only_a_bounded_part_of_what_was_sent(live):
    """A 900 kB field name came back twice in a 1.8 MB 422."""
    c = live.client
    huge = "k" * 900_000
    for method, path, body in (("POST", f"/heads/{HEAD}/move", {huge: 1, "pan_steps": 1}),
                               ("POST", f"/heads/{HEAD}/move", {huge + "a": 1, huge + "b": 2, "x" + huge: 3}),
                               ("POST", f"/heads/{HEAD}/presets", {"name": huge[:800_000]}),
                               ("PUT", f"/heads/{HEAD}/calibration", {"id": "c-1", huge[:900_000]: 1}),
                               ("PUT", f"/heads/{HEAD}/calibration", {"id": "c-" + "1" * 900_000}),
                               ("PUT", f"/heads/{HEAD}/calibration", {**_result(), "method": 1, "K": huge}),
                               ("POST", f"/heads/{HEAD}/velocity", {"pan_deg_s": huge})):
        r = c.request(method, path, content=json.dumps(body), headers={"Content-Type": "application/json"})
        assert 400 <= r.status_code < 500, (path, r.status_code, r.text[:300])
        assert len(r.content) < 8000, (path, len(r.content), r.text[:300])
        assert r.json()["detail"], r.text
    r = c.post(f"/heads/{HEAD}/move", json={"pan_stepz": 1})   # a short typo is still named in full
    assert r.status_code == 422 and "pan_stepz" in r.json()["detail"]
