"""One edge for every HTTP door: REST, ONVIF and the fleet front get the same rules by being built on it.

One host composed as ``pantilt serve`` composes it (``compose.serve``: the core, then the REST, ONVIF
and MQTT doors) on a simulated FLIR head, a real Mosquitto on loopback, and ``pantilt fleet`` itself
in a subprocess in front of it; all without credentials and with short listener limits from the
configuration (``[server] header_timeout_s`` ...), so that a slow client is cut off in about a second.
Each refusal is also checked not to have moved the head (the simulator's own position).
"""

from __future__ import annotations

import http.client
import json
import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import httpx
import pytest

from tests.mqtt.conftest import PASSWORDS, accounts, mqtt_config, wait_for
from tests.onvif.conftest import NS, envelope, fault_codes
from tests.service.conftest import SimPool, make_config
from tests.service.test_slow_clients import _closed_by_peer, _count_closed, _open_idle

HEADER_TIMEOUT_S = 1.0
MAX_IDLE = 20
MAX_CONNECTIONS = 10
LIMITS = dict(header_timeout_s=HEADER_TIMEOUT_S, body_timeout_s=1.0, max_idle_connections=MAX_IDLE,
              max_connections=MAX_CONNECTIONS)
EVIL_HOST = "evil.example"
EVIL_ORIGIN = "https://evil.example"


def _continuous_move(head: str) -> str:
    return envelope(f'<tptz:ContinuousMove><tptz:ProfileToken>{head}</tptz:ProfileToken><tptz:Velocity>'
                    '<tt:PanTilt x="0.5" y="0"/></tptz:Velocity></tptz:ContinuousMove>', None)


def _stop(head: str) -> str:
    return envelope(f"<tptz:Stop><tptz:ProfileToken>{head}</tptz:ProfileToken></tptz:Stop>", None)


def _get_status(head: str) -> str:
    return envelope(f"<tptz:GetStatus><tptz:ProfileToken>{head}</tptz:ProfileToken></tptz:GetStatus>", None)


@dataclass
class HttpDoorUnderTest:
    """How to drive one door: a move, a read and a halt, each (method, path, body, content type)."""
    name: str
    port: int
    move: tuple
    read: tuple
    halt: tuple

    def request(self, what, *, host=None, origin=None, timeout=10.0) -> httpx.Response:
        method, path, body, ctype = getattr(self, what)
        headers = {"Content-Type": ctype} if ctype else {}
        headers["Host"] = host or f"127.0.0.1:{self.port}"
        if origin:
            headers["Origin"] = origin
        return httpx.request(method, f"http://127.0.0.1:{self.port}{path}", content=body, headers=headers,
                             timeout=timeout)


@dataclass
class Site:
    sim: object
    core: object
    doors: dict
    head: str


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    from pantilt_service.mqtt.broker import Mosquitto
    b = Mosquitto(tmp_path_factory.mktemp("edge-broker"), accounts()).start()
    yield b
    b.stop()


@pytest.fixture(scope="module")
def site(tmp_path_factory, broker):
    from pantilt_service import compose
    from pantilt_service.app import rest_door
    from pantilt_service.config import OnvifConfig
    from pantilt_service.edge.http import bind
    from pantilt_service.mqtt.door import MqttDoor
    from pantilt_service.onvif.server import OnvifServer
    from tests.conftest import ROOT
    tmp = tmp_path_factory.mktemp("edge")
    pool = SimPool()
    stop, fleet = threading.Event(), None
    thread = None
    try:
        sim = pool("flir-ptu", camera=False)
        config = make_config([sim], **LIMITS)
        config.mqtt = mqtt_config(broker, "lab1")
        config.onvif = OnvifConfig(port=0, discovery=False)
        head = config.heads[0].id
        core = compose.build_core(config, store_path=tmp / "lab1.db")
        rest = rest_door(core, config, bind("127.0.0.1", 0))
        onvif = OnvifServer(core.control, config, rest_port=rest.port, host="127.0.0.1", port=0,
                            counter=core.metrics.http)
        mqtt = MqttDoor(core.control, config.mqtt)
        thread = threading.Thread(target=compose.serve, args=(core, [rest, onvif, mqtt]), kwargs={"stop": stop},
                                  daemon=True)
        thread.start()
        wait_for(lambda: all(d.health()["serving"] for d in (rest, onvif, mqtt)) and mqtt.health()["broker"], 20,
                 what="the host's doors up")
        wait_for(lambda: core.service.worker(head).state().connected, 15, what="the head connected")

        # the fleet front as an operator runs it, with the same short limits from its configuration
        cfg = tmp / "fleet.toml"
        cfg.write_text("[server]\n" + "".join(f"{k} = {v}\n" for k, v in LIMITS.items()))
        env = dict(os.environ, PYTHONPATH=str(ROOT), PANTILT_MQTT_PASSWORD=PASSWORDS["op"])
        fleet = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "fleet", "--mqtt",
                                  f"mqtt://op@127.0.0.1:{broker.port}", "--port", "0", "--config", str(cfg)],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        fleet_port = None
        for line in fleet.stdout:
            m = re.search(r"http://127\.0\.0\.1:(\d+)/ ", line)
            if m:
                fleet_port = int(m.group(1))
                break
        assert fleet_port, "pantilt fleet did not start"
        threading.Thread(target=lambda: [None for _ in fleet.stdout], daemon=True).start()
        fid = f"lab1:{head}"
        wait_for(lambda: any(h["id"] == fid and h["available"]
                             for h in httpx.get(f"http://127.0.0.1:{fleet_port}/api/v1/heads", timeout=5).json()),
                 15, what="the fleet lists the head")
        doors = {
            "rest": HttpDoorUnderTest("rest", rest.port,
                                      move=("POST", f"/api/v1/heads/{head}/move", '{"pan_steps": 800}', "text/plain"),
                                      read=("GET", f"/api/v1/heads/{head}", None, None),
                                      halt=("POST", f"/api/v1/heads/{head}/halt", None, None)),
            "onvif": HttpDoorUnderTest("onvif", onvif.port,
                                       move=("POST", "/onvif/ptz_service", _continuous_move(head), "text/plain"),
                                       read=("POST", "/onvif/ptz_service", _get_status(head), "application/soap+xml"),
                                       halt=("POST", "/onvif/ptz_service", _stop(head), "application/soap+xml")),
            "fleet": HttpDoorUnderTest("fleet", fleet_port,
                                       move=("POST", f"/api/v1/heads/{fid}/move", '{"pan_steps": 800}', "text/plain"),
                                       read=("GET", "/api/v1/heads", None, None),
                                       halt=("POST", f"/api/v1/heads/{fid}/halt", None, None)),
        }
        yield Site(sim, core, doors, head)
    finally:
        if fleet is not None:
            fleet.terminate()
            fleet.wait(15)
        stop.set()
        if thread is not None:
            thread.join(30)
        pool.close()


DOORS = ("rest", "onvif", "fleet")


def _unmoved(site, before, wait=0.4):
    time.sleep(wait)   # a move that got through would be under way by now (the head runs ~3000 steps/s)
    assert site.sim.true_steps() == pytest.approx(before, abs=0.5), "a refused request moved the head"


def _refusal(door, r: httpx.Response, status: int, kind: str):
    assert r.status_code == status, (door.name, r.status_code, r.text[:300])
    if door.name == "onvif":   # refused in the door's own wire form: a SOAP fault
        from lxml import etree
        root = etree.fromstring(r.content)
        assert r.headers["content-type"].startswith("application/soap+xml")
        assert fault_codes(root)[:2] == ["Sender", "NotAuthorized"]
        assert root.findtext("s:Body/s:Fault/s:Detail/pt:Error", namespaces=NS) == kind
        return root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)
    assert r.json()["error"] == kind
    return r.json()["detail"]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", DOORS)
def test_every_http_door_without_credentials_refuses_a_rebound_host(site, name):
    """DNS rebinding: a page whose own name now points at 127.0.0.1 sends Host and Origin of its own name,
    so only the Host gives it away. ONVIF (text/plain ContinuousMove: 200, and the head ran 767 steps) and
    the fleet front (it listed and drove every head of every site) answered it."""
    door = site.doors[name]
    before = site.sim.true_steps()
    r = door.request("move", host=EVIL_HOST, origin=EVIL_ORIGIN)
    detail = _refusal(door, r, 421, "misdirected")
    assert EVIL_HOST in detail and "loopback" in detail
    _refusal(door, door.request("read", host=EVIL_HOST), 421, "misdirected")   # nor does it read anything
    _unmoved(site, before)
    assert door.request("read").status_code == 200   # the same read under a loopback name is answered


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", DOORS)
def test_every_http_door_without_credentials_refuses_changes_from_a_foreign_origin(site, name):
    """A cross-site text/plain POST needs no CORS preflight: the browser sends it with the page's Origin."""
    door = site.doors[name]
    before = site.sim.true_steps()
    detail = _refusal(door, door.request("move", origin=EVIL_ORIGIN), 403, "forbidden")
    assert "origin" in detail
    _unmoved(site, before)
    # the door's own origin (its dashboard) and clients without an Origin (scripts, NVRs) may
    assert door.request("halt", origin=f"http://127.0.0.1:{door.port}").status_code == 200
    assert door.request("halt").status_code == 200


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", DOORS)
def test_every_http_door_closes_slow_connections_and_serves_a_halt_beyond_its_load_limit(site, name):
    """About 1,100 one-byte connections to ONVIF or the fleet front exhausted the process's descriptors.
    Each door now cuts a connection that has not sent its headers within its header timeout, keeps at
    most ``max_idle_connections`` waiting (a new one closes the oldest), and beyond ``max_connections``
    answers 503, except to its halt (ONVIF's PTZ Stop, told from the body)."""
    door = site.doors[name]
    one = _open_idle(door.port, 1, start=b"P")[0]
    t0 = time.monotonic()
    try:
        wait_for(lambda: _closed_by_peer(one), HEADER_TIMEOUT_S + 2.0, step=0.05,
                 what=f"{name} closing a connection silent after one byte")
        assert time.monotonic() - t0 >= HEADER_TIMEOUT_S - 0.3
    finally:
        one.close()
    n = MAX_IDLE + 60
    flood = _open_idle(door.port, n, start=b"P")
    try:
        wait_for(lambda: _count_closed(flood) >= n - MAX_IDLE - 2, 3.0, step=0.05,
                 what=f"{name} closing the oldest waiting connections")
        # MAX_IDLE connections wait: beyond MAX_CONNECTIONS, anything but a halt is refused for load ...
        r = door.request("read")
        assert r.status_code == 503, (name, r.status_code, r.text[:200])
        # ... and a halt connects and is answered at once
        t0 = time.monotonic()
        r = door.request("halt", timeout=5)
        took = time.monotonic() - t0
        assert r.status_code == 200, (name, r.status_code, r.text[:300])
        assert took < 1.0, took
        wait_for(lambda: _count_closed(flood) == n, HEADER_TIMEOUT_S + 3.0, step=0.1,
                 what=f"{name} closing every waiting connection within its header timeout")
    finally:
        for s in flood:
            s.close()
    assert door.request("read").status_code == 200


@pytest.mark.timeout(60)
def test_the_fleet_front_contains_a_bug_and_keeps_the_connection(broker):
    """A bug in a fleet route was a 500 after which uvicorn closed the connection (no bug containment):
    now it is the host's answer, and the client's keep-alive connection serves its next request."""
    from pantilt_service.fleet.app import create_fleet_app
    from pantilt_service.fleet.directory import FleetDirectory
    from tests.service.conftest import Live
    directory = FleetDirectory(broker.url, username="op", password=PASSWORDS["op"])
    live = Live(create_fleet_app(directory))
    try:
        real, calls = directory.views, []

        def broken():   # a bug in the route, once
            calls.append(1)
            if len(calls) == 1:
                raise RuntimeError("internal detail 5150")
            return real()
        directory.views = broken
        conn = http.client.HTTPConnection("127.0.0.1", live.port, timeout=10)
        conn.auto_open = 0   # the second request must use this very socket
        conn.connect()
        sock = conn.sock
        conn.request("GET", "/api/v1/heads")
        r = conn.getresponse()
        body = json.loads(r.read())
        assert r.status == 500 and body["error"] == "internal" and "5150" not in json.dumps(body), body
        conn.request("GET", "/api/v1/heads")
        r = conn.getresponse()
        assert r.status == 200 and isinstance(json.loads(r.read()), list)
        assert conn.sock is sock
        conn.close()
        metrics = httpx.get(live.url + "/api/v1/metrics", timeout=5).text   # and the front counts its answers
        assert re.search(r'pantilt_http_responses_total\{method="GET",route="[^"]*/heads",status="500"\} 1', metrics)
    finally:
        live.stop()


@pytest.mark.timeout(60)
def test_with_tokens_the_fleet_dashboard_gets_a_ticket_for_its_event_stream(broker):
    """The fleet had no POST /tickets, so its dashboard (which opens EventSource with ?ticket=) never
    opened its event stream when tokens were configured. Same semantics as a host's."""
    from pantilt_service.config import TokenConfig
    from pantilt_service.fleet.app import create_fleet_app
    from pantilt_service.fleet.directory import FleetDirectory
    from tests.service.conftest import Live
    directory = FleetDirectory(broker.url, username="op", password=PASSWORDS["op"])
    live = Live(create_fleet_app(directory, tokens=[TokenConfig(role="viewer", token="fleet-viewer-0123",
                                                                name="wall")]))
    try:
        base = live.url + "/api/v1"
        assert httpx.post(base + "/tickets", timeout=5).status_code == 401   # a ticket needs the token
        r = httpx.post(base + "/tickets", headers={"Authorization": "Bearer fleet-viewer-0123"}, timeout=5)
        assert r.status_code == 201, r.text
        got = r.json()
        assert got["role"] == "viewer" and got["expires_in_s"] > 0
        assert httpx.get(base + "/events", timeout=5).status_code == 401
        with httpx.stream("GET", base + f"/events?ticket={got['ticket']}", timeout=5) as stream:
            assert stream.status_code == 200
            assert next(stream.iter_lines()).startswith(": connected")
        # spent by its one use; and no other route takes it
        assert httpx.get(base + f"/events?ticket={got['ticket']}", timeout=5).status_code == 401
        other = httpx.post(base + "/tickets", headers={"Authorization": "Bearer fleet-viewer-0123"}, timeout=5)
        assert httpx.get(base + f"/heads?ticket={other.json()['ticket']}", timeout=5).status_code == 401
    finally:
        live.stop()
