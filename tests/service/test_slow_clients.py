"""Slow and idle clients: connections that never send a request, dribble headers or a body.

Real sockets on 127.0.0.1 against the service as ``pantilt serve`` runs it (``edge.http.server_config``:
the guarded HTTP protocol, the concurrency limit), in-process with short timeouts, and once
against ``pantilt demo`` itself with the shipped defaults.
"""

from __future__ import annotations

import json
import re
import select
import socket
import subprocess
import sys
import threading
import time

import httpx
import pytest

HEAD = "pelco1"


class Served:
    def __init__(self, app, **limits):
        import uvicorn

        from pantilt_service.edge.http import Limits, bind, server_config
        self.app = app
        self.sock = bind("127.0.0.1", 0)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(server_config(app, log_level="warning", limits=Limits(**limits)))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)
        self.thread.start()
        end = time.monotonic() + 10
        while not self.server.started:
            assert time.monotonic() < end and self.thread.is_alive(), "uvicorn did not start"
            time.sleep(0.02)

    def stop(self):
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()


@pytest.fixture
def served(sim_factory, config_factory, tmp_path):
    from pantilt_service.app import create_app
    sim = sim_factory("pelco-d", camera=False)
    app = create_app(config_factory([sim]), store_path=tmp_path / "pantilt.db")
    made = []

    def start(**limits) -> Served:
        s = Served(app, **limits)
        made.append(s)
        deadline = time.monotonic() + 15
        while not app.state.service.worker(HEAD).state().connected:
            assert time.monotonic() < deadline, "the head did not connect"
            time.sleep(0.05)
        return s
    yield start
    for s in made:
        s.stop()


def _open_idle(port: int, n: int, start: bytes = b"GET ") -> list[socket.socket]:
    """``n`` connections that send ``start`` (the beginning of a request line) and then nothing more.

    One that sends nothing at all is not handed to the service until it does (see
    test_silent_connections_never_reach_the_service): these are the ones the guarded protocol bounds.
    """
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        if start:
            s.sendall(start)
        s.setblocking(False)
        socks.append(s)
    return socks


def _closed_by_peer(s: socket.socket) -> bool:
    p = select.poll()   # (select() stops at descriptor 1024)
    p.register(s, select.POLLIN)
    if not p.poll(0):
        return False
    try:
        return s.recv(1) == b""
    except (ConnectionResetError, BlockingIOError):
        return True


def _count_closed(socks) -> int:
    return sum(1 for s in socks if _closed_by_peer(s))


def _halt_time(url: str) -> float:
    t0 = time.monotonic()
    r = httpx.post(f"{url}/api/v1/heads/{HEAD}/halt", timeout=10)
    took = time.monotonic() - t0
    assert r.status_code == 200, r.text
    return took


@pytest.mark.timeout(60)
def test_idle_connections_are_bounded_and_closed_and_halt_gets_through(served):
    s = served(header_timeout_s=1.5, body_timeout_s=1.5, max_idle=40)
    socks = _open_idle(s.port, 250)
    try:
        time.sleep(0.5)
        closed_at_once = _count_closed(socks)
        # beyond the 40 that may wait, each new connection closed the oldest waiting one
        assert closed_at_once >= 250 - 40 - 5, closed_at_once
        assert _halt_time(s.url) < 1.0
        end = time.monotonic() + 1.5 + 3.0
        while _count_closed(socks) + closed_at_once < 250:
            assert time.monotonic() < end, "idle connections outlived the header timeout"
            time.sleep(0.1)
    finally:
        for x in socks:
            x.close()


@pytest.mark.timeout(60)
def test_silent_connections_never_reach_the_service(served):
    """Issue 17: a flood of connections that never send a byte, reopened as they were closed, kept the
    accept queue hundreds deep, and a halt's connection waited its turn behind them (2-10 s with other
    floods about). Deferred accept (TCP_DEFER_ACCEPT): the kernel hands the service a connection only
    once its request arrives, so the silent ones cost the service nothing and wait for nobody."""
    s = served(header_timeout_s=10.0, max_idle=40)
    state = s.server.server_state
    socks = _open_idle(s.port, 400, start=b"")
    try:
        time.sleep(0.5)
        assert len(state.connections) <= 2, f"{len(state.connections)} silent connections were accepted"
        assert _count_closed(socks) == 0      # not refused either: a slow client's request still comes in
        took = [_halt_time(s.url) for _ in range(3)]
        assert max(took) < 1.0, took
        socks[0].setblocking(True)
        socks[0].sendall(f"GET /api/v1/heads/{HEAD} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
        socks[0].settimeout(5)
        assert socks[0].recv(4096).startswith(b"HTTP/1.1 200"), "a connection that spoke late was not served"
    finally:
        for x in socks:
            x.close()


@pytest.mark.timeout(60)
def test_dribbled_headers_and_a_stalled_body_are_cut_off(served):
    s = served(header_timeout_s=1.0, body_timeout_s=1.0)
    # headers one byte at a time, each well within any per-byte timeout: the whole must still come in time
    slow = socket.create_connection(("127.0.0.1", s.port), timeout=5)
    request = f"GET /api/v1/heads/{HEAD} HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Padding: {'x' * 200}\r\n\r\n".encode()
    t0, cut = time.monotonic(), None
    try:
        for b in request:
            slow.sendall(bytes([b]))
            time.sleep(0.02)
            if _closed_by_peer(slow):
                cut = time.monotonic() - t0
                break
    except (BrokenPipeError, ConnectionResetError):
        cut = time.monotonic() - t0
    slow.close()
    assert cut is not None and cut < 2.5, f"a connection dribbling its headers was kept ({cut})"
    # a body declared but never sent
    stall = socket.create_connection(("127.0.0.1", s.port), timeout=5)
    stall.sendall(f"POST /api/v1/heads/{HEAD}/presets HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: "
                  "application/json\r\nContent-Length: 100\r\n\r\n{\"name\":".encode())
    t0 = time.monotonic()
    stall.settimeout(5)
    try:
        data = stall.recv(4096)
    except ConnectionResetError:
        data = b""
    took = time.monotonic() - t0
    stall.close()
    assert took < 3.0 and b"201" not in data, (took, data[:200])
    assert _halt_time(s.url) < 1.0


@pytest.mark.timeout(60)
def test_long_responses_and_sockets_are_not_cut_and_keep_alive_requests_work(served):
    """The timeouts are for a request's arrival, not for an event stream or the jog socket."""
    from websockets.sync.client import connect
    s = served(header_timeout_s=0.8, body_timeout_s=0.8)
    with httpx.Client(base_url=s.url + "/api/v1", timeout=10) as c:
        with c.stream("GET", "/events") as stream, connect(s.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog") as ws:
            lines = stream.iter_lines()
            assert next(lines).startswith(": connected")
            time.sleep(2.0)
            ws.send(json.dumps({"pan": 0.0, "tilt": 0.0}))
            assert json.loads(ws.recv(3))["type"] == "ok"
            assert c.post(f"/heads/{HEAD}/halt").status_code == 200    # one keep-alive connection, reused
            s.app.state.service.bus.publish({"type": "probe", "head": "elsewhere"})
            assert any('"probe"' in line for line in lines)            # the stream opened 2 s ago still flows
        for _ in range(3):   # several requests on one keep-alive connection, each within the timeout
            assert c.get(f"/heads/{HEAD}").status_code == 200
            time.sleep(0.4)


@pytest.mark.timeout(60)
def test_beyond_the_concurrency_limit_requests_get_503_but_a_halt_never(served):
    s = served(limit_concurrency=12)
    streams = []
    try:
        for _ in range(14):
            c = httpx.Client(base_url=s.url + "/api/v1", timeout=10)
            cm = c.stream("GET", "/events")
            r = cm.__enter__()
            streams.append((c, cm, r))
        codes = [r.status_code for _, _, r in streams]
        assert 503 in codes and codes.count(200) <= 12, codes
        assert httpx.get(s.url + f"/api/v1/heads/{HEAD}", timeout=10).status_code == 503
        assert _halt_time(s.url) < 1.0
    finally:
        for c, cm, _ in streams:
            cm.__exit__(None, None, None)
            c.close()


@pytest.mark.timeout(90)
def test_pantilt_demo_closes_half_open_connections_with_its_defaults(tmp_path):
    from pantilt_service.edge import connections
    exe = [sys.executable, "-m", "pantilt_service.cli", "demo", "--port", "0", "--database", str(tmp_path / "d.db")]
    from tests.conftest import ROOT
    p = subprocess.Popen(exe, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        port = None
        end = time.monotonic() + 30
        for line in p.stdout:
            m = re.search(r"http://127\.0\.0\.1:(\d+)/ ", line)
            if m:
                port = int(m.group(1))
                break
            assert time.monotonic() < end
        assert port, "the demo printed no address"
        url = f"http://127.0.0.1:{port}"
        end = time.monotonic() + 20
        while True:
            try:
                if httpx.get(url + "/api/v1/heads/ptu1", timeout=5).json().get("connected"):
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < end, "the demo did not come up"
            time.sleep(0.2)
        threading.Thread(target=lambda: [None for _ in p.stdout], daemon=True).start()   # keep its pipe drained
        n = connections.MAX_IDLE + 200
        socks = _open_idle(port, n)
        try:
            time.sleep(0.5)
            closed_at_once = _count_closed(socks)
            assert closed_at_once >= n - connections.MAX_IDLE - 5, closed_at_once
            t0 = time.monotonic()
            r = httpx.post(url + "/api/v1/heads/ptu1/halt", timeout=10)
            assert r.status_code == 200 and time.monotonic() - t0 < 1.0
            end = time.monotonic() + connections.HEADER_TIMEOUT_S + 5
            while _count_closed(socks) + closed_at_once < n:
                assert time.monotonic() < end, "half-open connections outlived the header timeout"
                time.sleep(0.2)
        finally:
            for x in socks:
                x.close()
    finally:
        p.terminate()
        p.wait(15)
