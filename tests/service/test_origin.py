"""Review finding (H12): without tokens, a web page in the local browser could drive the heads.

Real app under uvicorn, real simulator over TCP, real SQLite file (see conftest.py).
"""

from __future__ import annotations

import time

import pytest

from tests.service.test_link_faults import FAST

HEAD = "pelco1"


@pytest.mark.timeout(60)
def test_no_token_service_refuses_cross_site_requests(sim_factory, serve_factory, config_factory):
    """Without tokens the API is open to this machine, not to every web page its browser shows.

    A page on another site can send a body-less form POST (no CORS preflight) and open a
    WebSocket (browsers apply no CORS to those): both must be refused when the Origin is foreign;
    the dashboard's own (same-origin) requests and non-browser clients (no Origin) still work.
    """
    import httpx
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    sim = sim_factory("pelco-d", camera=False, **FAST)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD, 15)
    c = live.client
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": 500}).status_code == 202
    live.wait_idle(HEAD)
    evil = {"Origin": "http://evil.example", "Content-Type": "application/x-www-form-urlencoded"}
    r = httpx.post(f"{live.url}/api/v1/heads/{HEAD}/home", headers=evil)
    assert r.status_code == 403, r.text
    assert r.json()["error"] == "forbidden" and "origin" in r.json()["detail"].lower()
    time.sleep(0.5)
    assert sim.true_steps()[0] == pytest.approx(500, abs=0.5), "a cross-site POST moved the head"
    url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    with pytest.raises((ConnectionClosed, Exception)):
        with connect(url, additional_headers={"Origin": "http://evil.example"}) as ws:
            ws.send('{"pan": 1.0, "speed": 1.0}')
            ws.recv(2)
    time.sleep(0.3)
    assert not sim.sim.head.moving(time.monotonic()), "a cross-site WebSocket jogged the head"
    # same origin (the dashboard) and no Origin (scripts) are fine
    same = {"Origin": live.url}
    assert httpx.post(f"{live.url}/api/v1/heads/{HEAD}/home", headers=same).status_code == 202
    live.wait_idle(HEAD)
    with connect(url, additional_headers=same) as ws:
        ws.send('{"pan": 0.0, "tilt": 0.0}')
        assert '"ok"' in ws.recv(2)
    assert c.post(f"/heads/{HEAD}/halt").status_code == 200
