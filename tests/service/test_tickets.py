"""A URL ticket opens only what it was asked for: one path, or one kind of URL (events, jog, snapshot,
stream), and is spent by a try on any other. Real app under uvicorn with tokens, a simulated FLIR head
with its camera, one service for the module.
"""

from __future__ import annotations

import json

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect


HEAD = "ptu1"
VIEWER, OPERATOR = "tk-viewer-0f3e2a", "tk-operator-9b1c77"


@pytest.fixture(scope="module")
def live(module_harness):
    return module_harness.stack("flir-ptu", tokens={VIEWER: "viewer", OPERATOR: "operator"})


def _ticket(live, tok=VIEWER, **purpose) -> httpx.Response:
    return httpx.post(live.url + "/api/v1/tickets", headers={"Authorization": f"Bearer {tok}"}, timeout=10,
                      **({"json": purpose} if purpose else {}))


def _get(live, path, ticket) -> httpx.Response:
    return httpx.get(live.url + "/api/v1" + path, params={"ticket": ticket}, timeout=10)


def test_a_ticket_for_events_does_not_open_a_snapshot(live):
    r = _ticket(live)                                   # no body: what the dashboard always asked for
    assert r.status_code == 201 and r.json()["kind"] == "events", r.text
    t = r.json()["ticket"]
    r = _get(live, f"/heads/{HEAD}/snapshot", t)
    assert r.status_code == 401 and "issued for events URLs" in r.json()["detail"], r.text
    assert t not in r.text
    with httpx.stream("GET", live.url + "/api/v1/events", params={"ticket": t}, timeout=10) as resp:
        assert resp.status_code == 401, "a ticket tried on the wrong URL is spent"


def test_a_ticket_for_a_path_opens_that_path_only(live):
    snap = f"/api/v1/heads/{HEAD}/snapshot"
    r = _ticket(live, path=snap + "?ignored=1")
    assert r.status_code == 201 and r.json()["path"] == snap and r.json()["kind"] is None, r.text
    assert _get(live, f"/heads/{HEAD}/snapshot", r.json()["ticket"]).status_code == 200
    t = _ticket(live, path=snap).json()["ticket"]
    r = _get(live, f"/heads/{HEAD}/stream.mjpeg", t)
    assert r.status_code == 401 and snap in r.json()["detail"], r.text


def test_a_jog_ticket_drives_the_jog_socket_and_an_events_ticket_does_not(live):
    ws_url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog?ticket="
    with connect(ws_url + _ticket(live, OPERATOR).json()["ticket"]) as ws:
        with pytest.raises(ConnectionClosed) as e:
            ws.send(json.dumps({"pan": 0.0, "tilt": 0.0}))
            ws.recv(3)
    assert e.value.rcvd.code == 4401
    with connect(ws_url + _ticket(live, OPERATOR, kind="jog").json()["ticket"]) as ws:
        ws.send(json.dumps({"pan": 0.0, "tilt": 0.0}))
        assert json.loads(ws.recv(3))["type"] == "ok"


@pytest.mark.parametrize("purpose,words", [({"path": "/api/v1/heads/ptu1/move"}, "takes the Authorization header"),
                                           ({"kind": "everything"}, "kind"),
                                           ({"kind": "jog", "path": "/api/v1/heads/ptu1/jog"}, "not both")])
def test_a_ticket_for_what_takes_none_is_refused_saying_why(live, purpose, words):
    r = _ticket(live, **purpose)
    assert r.status_code == 422 and words in r.json()["detail"], r.text
    assert not r.json()["detail"].startswith("Value error")
