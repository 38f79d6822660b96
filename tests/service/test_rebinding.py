"""DNS rebinding in the no-token mode: a page whose own name now points at 127.0.0.1 gets nothing.

The browser sends ``Host: evil.example`` and ``Origin: http://evil.example``, so the same-origin
check passes; only the Host name shows the page isn't the dashboard.
Real app under uvicorn, real simulator over TCP, real SQLite file (see conftest.py).
"""

from __future__ import annotations

import base64
import os
import socket
import time

import httpx
import pytest

from tests.service.test_link_faults import FAST

HEAD = "pelco1"
EVIL = {"Host": "evil.example", "Origin": "http://evil.example"}


def _ws_handshake(port: int, host: str, path: str = f"/api/v1/heads/{HEAD}/jog") -> bytes:
    """The status line the service answers a WebSocket upgrade with (raw: a client library sets Host itself)."""
    key = base64.b64encode(os.urandom(16)).decode()
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((f"GET {path} HTTP/1.1\r\nHost: {host}\r\nOrigin: http://{host}\r\nUpgrade: websocket\r\n"
                   f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        return s.recv(4096).split(b"\r\n", 1)[0]


@pytest.fixture
def open_service(sim_factory, serve_factory, config_factory):
    sim = sim_factory("pelco-d", camera=True, **FAST)
    live = serve_factory(config_factory([sim], cors_origins=["http://ops.example:8080"]))
    live.sim = sim
    live.wait_connected(HEAD, 15)
    return live


@pytest.mark.timeout(60)
def test_a_rebound_name_can_neither_change_nor_read_anything(open_service):
    live = open_service
    base = live.url + "/api/v1"
    r = httpx.post(f"{base}/heads/{HEAD}/presets", json={"name": "evil", "pan_steps": 100, "tilt_steps": 0},
                   headers=EVIL)
    assert r.status_code == 421, r.text
    assert r.json()["error"] == "misdirected" and "evil.example" in r.json()["detail"]
    assert "loopback" in r.json()["detail"]
    for path in (f"/heads/{HEAD}/snapshot", "/audit", f"/heads/{HEAD}", "/events", "/whoami"):
        r = httpx.get(base + path, headers=EVIL, timeout=10)
        assert r.status_code == 421, (path, r.status_code)
    assert httpx.get(live.url + "/", headers=EVIL).status_code == 421          # nor the dashboard's page
    r = httpx.post(f"{base}/heads/{HEAD}/move", json={"pan_steps": 800}, headers=EVIL)
    assert r.status_code == 421
    assert b" 101 " not in _ws_handshake(live.port, "evil.example")
    time.sleep(0.3)
    assert live.sim.true_steps() == pytest.approx((0, 0), abs=0.5), "a rebound page moved the head"
    assert live.service.store.list_presets(HEAD) == []
    # a name given with a trailing dot, in capitals or with another port is still that name
    for host in ("EVIL.example", "evil.example.", "evil.example:80", "127.0.0.1.evil.example", "localhost.evil.example"):
        assert httpx.get(f"{base}/heads", headers={"Host": host}).status_code == 421, host


@pytest.mark.timeout(60)
def test_loopback_and_configured_names_still_work(open_service):
    live = open_service
    base = live.url + "/api/v1"
    for host in (f"127.0.0.1:{live.port}", f"localhost:{live.port}", "127.0.0.2", f"[::1]:{live.port}", "LOCALHOST",
                 "ops.example:8080"):
        r = httpx.get(f"{base}/heads/{HEAD}", headers={"Host": host})
        assert r.status_code == 200, (host, r.text)
    same = {"Host": f"localhost:{live.port}", "Origin": f"http://localhost:{live.port}"}
    r = httpx.post(f"{base}/heads/{HEAD}/presets", json={"name": "door", "pan_steps": 100, "tilt_steps": 0},
                   headers=same)
    assert r.status_code == 201, r.text
    assert b" 101 " in _ws_handshake(live.port, f"localhost:{live.port}")


@pytest.mark.timeout(60)
def test_with_tokens_any_name_is_served(sim_factory, serve_factory, config_factory):
    """Behind a reverse proxy the Host is the site's name; the tokens guard the API there."""
    sim = sim_factory("pelco-d", camera=False)
    live = serve_factory(config_factory([sim], tokens={"rebind-op-token-31415": "operator"}))
    live.wait_connected(HEAD, 15)
    r = httpx.get(f"{live.url}/api/v1/heads/{HEAD}", headers={"Host": "pantilt.example.org",
                                                               "Authorization": "Bearer rebind-op-token-31415"})
    assert r.status_code == 200, r.text
    r = httpx.get(f"{live.url}/api/v1/heads/{HEAD}", headers={"Host": "evil.example"})
    assert r.status_code == 401
