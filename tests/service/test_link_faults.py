"""The service in use on a bad link: the real app under uvicorn, the real simulator over TCP.

- The rig's ``[faults]`` (1 % of bytes dropped, 1 % corrupted, added latency,
  the link closing every ~2 s) while clients hammer the API: no request ever
  gets a 500 (503/504 are the honest answers), every state the service shows
  is self-consistent, and once the link heals a move ends where it was asked.
- The simulator killed and restarted on the same port (a power-cycled unit,
  back at step 0): the head shows as offline with the position unknown, moves
  are refused with 503/504, the service reconnects by itself, re-reads the
  position (the restarted unit's, not the stale one) before moving, and moves
  again to where it is asked.
"""

from __future__ import annotations

import collections
import random
import threading
import time

import httpx
import pytest

from drivers.sim.rig import Faults

FAST = {"max_speed": 20000, "acceleration": 80000}
FAULTS = {"drop_rate": 0.01, "corrupt_rate": 0.01, "latency_ms": 3.0, "disconnect_after_s": 2.0}
HEADS = {"flir-ptu": "ptu1", "pelco-d": "pelco1"}
OK_UNDER_FAULTS = {200, 201, 202, 204, 409, 422, 502, 503, 504}


def _check_state(j: dict) -> None:
    """What a client sees must never contradict itself, faulty link or not."""
    assert j["move_status"] in ("IDLE", "MOVING", "UNKNOWN"), j
    if not j["connected"] or j["position_source"] != "unit":
        assert j["move_status"] == "UNKNOWN", j
    if j["move_status"] == "UNKNOWN":
        assert j["position_source"] == "unknown" or not j["connected"], j
    if j["position_source"] == "unknown":
        assert j["move_status"] == "UNKNOWN", j


class Hammer:
    """Client threads mixing reads and writes; every status code counted, every state checked."""

    def __init__(self, url: str, head: str, limits: dict, n_threads: int = 4, seed: int = 1):
        self.url, self.head, self.limits = url, head, limits
        self.codes: collections.Counter = collections.Counter()
        self.by_route: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.states: collections.Counter = collections.Counter()
        self.bad: list = []
        self.errors: list = []
        self.refusals: list = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, args=(seed + i,), daemon=True) for i in range(n_threads)]

    def __enter__(self):
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        for t in self._threads:
            t.join(20)
        assert not any(t.is_alive() for t in self._threads), "a client thread hung"

    def _run(self, seed: int) -> None:
        rng = random.Random(seed)
        h = f"/heads/{self.head}"
        (plo, phi), (tlo, thi) = self.limits["pan_steps"], self.limits["tilt_steps"]
        with httpx.Client(base_url=self.url + "/api/v1", timeout=30) as c:
            while not self._stop.is_set():
                r = rng.random()
                if r < 0.35:
                    route, req = "GET head", lambda: c.get(h)
                elif r < 0.45:
                    route, req = "GET heads", lambda: c.get("/heads")
                elif r < 0.52:
                    route, req = "GET frames", lambda: c.get(h + "/frames", params={"n": 20})
                elif r < 0.72:
                    body = {"pan_steps": rng.randint(plo // 8, phi // 8), "tilt_steps": rng.randint(tlo // 8, thi // 8)}
                    route, req = "POST move", lambda: c.post(h + "/move", json=body)
                elif r < 0.80:
                    body = {"pan_steps": rng.randint(-200, 200), "relative": True}
                    route, req = "POST move rel", lambda: c.post(h + "/move", json=body)
                elif r < 0.85:
                    route, req = "POST halt", lambda: c.post(h + "/halt")
                elif r < 0.90:
                    body = {"pan_deg_s": rng.uniform(-5, 5), "tilt_deg_s": 0.0, "timeout_s": 0.3}
                    route, req = "POST velocity", lambda: c.post(h + "/velocity", json=body)
                elif r < 0.95:
                    route, req = "GET presets", lambda: c.get(h + "/presets")
                else:
                    route, req = "GET healthz", lambda: c.get("/healthz")
                try:
                    resp = req()
                except httpx.HTTPError as e:      # the service must answer, even under faults
                    with self._lock:
                        self.errors.append(f"{route}: {type(e).__name__}: {e}")
                    continue
                with self._lock:
                    self.codes[resp.status_code] += 1
                    self.by_route[route][resp.status_code] += 1
                    if resp.status_code not in OK_UNDER_FAULTS:
                        self.bad.append((route, resp.status_code, resp.text[:300]))
                if resp.status_code >= 400:
                    with self._lock:
                        self.refusals.append((route, resp.status_code, resp.text[:200]))
                    j = resp.json()       # every refusal is JSON with a reason
                    assert isinstance(j.get("detail"), str) and j["detail"], (route, resp.text)
                if route == "GET head" and resp.status_code == 200:
                    j = resp.json()
                    try:
                        _check_state(j)
                    except AssertionError as e:
                        with self._lock:
                            self.bad.append((route, "inconsistent state", str(e)))
                    with self._lock:
                        self.states[(j["connected"], j["move_status"], j["position_source"])] += 1
                time.sleep(rng.uniform(0.0, 0.03))


def _wait_for(cond, timeout: float, what: str, poll: float = 0.05):
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        last = cond()
        if last:
            return last
        time.sleep(poll)
    raise AssertionError(f"{what} within {timeout} s (last: {last})")


def _true(sim) -> tuple[int, int]:
    return tuple(round(x) for x in sim.true_steps())


def _move_and_check(live, head: str, sim, target: tuple[int, int], tries: int = 5) -> dict:
    """An absolute move on a healed link ends at ``target``, by the service's account and the unit's."""
    for i in range(tries):
        r = live.client.post(f"/heads/{head}/move", json={"pan_steps": target[0], "tilt_steps": target[1]})
        if r.status_code == 202:
            break
        assert r.status_code in (503, 504), r.text
        time.sleep(0.5)
    else:
        raise AssertionError(f"move never accepted: {r.status_code} {r.text}")
    assert r.json()["target"]["pan"]["steps"] == target[0]
    assert sim.sim.head.wait_idle(15)
    assert _true(sim) == target
    j = _wait_for(lambda: (lambda j: j if (j["pan"]["steps"], j["tilt"]["steps"]) == target
                           and j["move_status"] == "IDLE" else None)(live.client.get(f"/heads/{head}").json()),
                  5, f"the service reporting {target} IDLE")
    assert j["position_source"] == "unit" and j["connected"] is True
    return j


@pytest.mark.timeout(90)
@pytest.mark.parametrize("protocol", ["flir-ptu", "pelco-d"])
def test_hammered_through_a_faulty_link_no_500_then_heals(protocol, sim_factory, serve_factory, config_factory):
    sim = sim_factory(protocol, camera=False, faults=FAULTS, **FAST)
    live = serve_factory(config_factory([sim]))
    head = HEADS[protocol]
    _wait_for(lambda: live.service.worker(head).limits is not None, 20, "the head connecting through the faults")
    limits = live.client.get(f"/heads/{head}").json()["limits"]
    t0 = time.monotonic()
    with Hammer(live.url, head, limits) as hammer:
        time.sleep(8.0)      # four link closures at least
    took = time.monotonic() - t0
    total = sum(hammer.codes.values())
    print(f"\n{protocol} faulty link, {took:.1f} s, {total} requests: codes {dict(sorted(hammer.codes.items()))}")
    for route, c in sorted(hammer.by_route.items()):
        print(f"  {route:14s} {dict(sorted(c.items()))}")
    for ref in hammer.refusals[:6]:
        print("  refused:", *ref)
    print(f"  states (connected, move_status, position_source): {dict(hammer.states)}")
    links = sim.sim.links
    print(f"  links {len(links)}, dropped {sum(l.dropped for l in links)}, corrupted {sum(l.corrupted for l in links)}")
    assert not hammer.errors, hammer.errors[:5]
    assert hammer.codes[500] == 0 and not hammer.bad, hammer.bad[:5]
    assert total > 100, hammer.codes
    assert hammer.by_route["POST move"][202] > 0, "no move got through the faults at all"
    assert hammer.by_route["GET head"][200] == sum(hammer.by_route["GET head"].values()), \
        "reading the state from memory must not fail because the link does"
    assert len(links) >= 3, "the link did not close and reopen (the fault injection is not on)"
    assert sum(l.dropped + l.corrupted for l in links) > 0

    # heal the link: new connections are clean; the one in use closes within ~2 s
    sim.sim.rig.faults = Faults()
    _wait_for(lambda: sim.sim.links and sim.sim.links[-1].faults.disconnect_after_s == 0
              and not sim.sim.links[-1].closed, 10, "a clean connection")
    live.wait_connected(head, 10)
    rng = random.Random(7)
    for _ in range(2):
        target = (rng.randint(limits["pan_steps"][0] // 4, limits["pan_steps"][1] // 4),
                  rng.randint(limits["tilt_steps"][0] // 4, limits["tilt_steps"][1] // 4))
        _move_and_check(live, head, sim, target)
    health = live.client.get("/healthz").json()
    assert health["heads"][head] is True


@pytest.mark.timeout(90)
@pytest.mark.parametrize("protocol", ["flir-ptu", "pelco-d"])
def test_simulator_killed_and_restarted_on_the_same_port(protocol, sim_factory, serve_factory, config_factory):
    from drivers.sim.simulator import Simulator
    sim = sim_factory(protocol, camera=False, **FAST)
    port = int(sim.url.rsplit(":", 1)[1])
    live = serve_factory(config_factory([sim]))
    head = HEADS[protocol]
    live.wait_connected(head, 15)
    _move_and_check(live, head, sim, (2500, 400))
    codes: collections.Counter = collections.Counter()
    events: list = []
    stop_events = threading.Event()
    subscribed = threading.Event()

    def listen():
        try:
            with httpx.Client(base_url=live.url + "/api/v1", timeout=httpx.Timeout(5, read=30.0)) as c:
                with c.stream("GET", "/events") as resp:
                    for line in resp.iter_lines():
                        if line.startswith(": connected"):     # sent once the stream is subscribed
                            subscribed.set()
                        if line.startswith("data:"):
                            events.append(line[5:].strip())
                        if stop_events.is_set():
                            return
        except httpx.HTTPError:
            pass
    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    assert subscribed.wait(10), "the event stream did not open"

    # kill the unit
    sim.sim.close()
    down = _wait_for(lambda: (lambda j: j if not j["connected"] else None)(live.client.get(f"/heads/{head}").json()),
                     10, "the service noticing the unit is gone")
    assert down["move_status"] == "UNKNOWN" and down["position_source"] == "unknown", down
    assert down["error"], down
    t_down = time.monotonic()
    while time.monotonic() - t_down < 3.0:     # clients keep asking while it is down
        for req in (lambda: live.client.get(f"/heads/{head}"), lambda: live.client.get("/heads"),
                    lambda: live.client.post(f"/heads/{head}/move", json={"pan_steps": 100}),
                    lambda: live.client.post(f"/heads/{head}/move", json={"pan_steps": 10, "relative": True}),
                    lambda: live.client.post(f"/heads/{head}/halt"),
                    lambda: live.client.post(f"/heads/{head}/home"),
                    lambda: live.client.post(f"/heads/{head}/presets", json={"name": "here"}),
                    lambda: live.client.get("/healthz")):
            r = req()
            codes[r.status_code] += 1
            assert r.status_code < 500 or r.status_code in (503, 504), r.text
            if r.request.method == "POST":    # nothing is sent, and no preset saves a stale position
                assert r.status_code in (503, 504), (r.request.url.path, r.status_code, r.text)
            if r.request.url.path.endswith(f"/heads/{head}"):
                j = r.json()
                _check_state(j)
                assert j["connected"] is False and j["move_status"] == "UNKNOWN"
        time.sleep(0.1)
    assert live.client.get("/healthz").json()["heads"][head] is False
    print(f"\n{protocol} unit down: codes {dict(sorted(codes.items()))}")

    # power it back on at the same address: a fresh unit, at step 0 (not where it was)
    sim2 = Simulator(sim.rig, seed=1)
    sim_factory.started.append(sim2)
    sim2.start_tcp("127.0.0.1", port)
    from tests.harness import Sim
    back = Sim(sim2, sim.url, None, sim.rig)
    up = _wait_for(lambda: (lambda j: j if j["connected"] and j["position_source"] == "unit" else None)(
        live.client.get(f"/heads/{head}").json()), 20, "the service reconnecting by itself")
    assert (up["pan"]["steps"], up["tilt"]["steps"]) == (0, 0), f"stale position after the restart: {up}"
    assert up["move_status"] == "IDLE"
    # a relative move counts from the re-read position, not from the stale 2500
    r = live.client.post(f"/heads/{head}/move", json={"pan_steps": 300, "relative": True})
    assert r.status_code == 202, r.text
    assert r.json()["target"]["pan"]["steps"] == 300
    assert sim2.head.wait_idle(15)
    assert _true(back) == (300, 0)
    stop_events.set()                   # the next move's events wake the listener and it leaves
    _move_and_check(live, head, back, (-1500, -300))
    listener.join(10)
    assert not listener.is_alive()
    text = "\n".join(events)
    assert '"link_down"' in text and '"link_up"' in text, text[-2000:]


class CuttableLink:
    """A loopback TCP relay in front of the simulator (a serial device server whose network can drop).

    ``cut()`` drops every connection and hangs up on new ones until ``restore()``;
    the simulated head behind it keeps doing whatever it was doing.
    """

    def __init__(self, upstream_port: int):
        import socket
        self._socket = socket
        self.upstream = upstream_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.1)
        self.port = self.listener.getsockname()[1]
        self.url = f"socket://127.0.0.1:{self.port}"
        self.up = threading.Event()
        self.up.set()
        self._stop = threading.Event()
        self._conns: list = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self):
        while not self._stop.is_set():
            try:
                client, _ = self.listener.accept()
            except (TimeoutError, OSError):
                continue
            if not self.up.is_set():
                client.close()
                continue
            try:
                server = self._socket.create_connection(("127.0.0.1", self.upstream), timeout=2)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._conns += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(a, b):
        try:
            while True:
                data = a.recv(4096)
                if not data:
                    break
                b.sendall(data)
        except OSError:
            pass
        for s in (a, b):
            try:
                s.close()
            except OSError:
                pass

    def cut(self):
        self.up.clear()
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            try:
                s.shutdown(self._socket.SHUT_RDWR)
                s.close()
            except OSError:
                pass

    def restore(self):
        self.up.set()

    def close(self):
        self._stop.set()
        self.cut()
        self._thread.join(2)
        self.listener.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("protocol", ["flir-ptu", "pelco-d"])
def test_deadman_stops_a_spinning_head_once_the_link_is_back(protocol, sim_factory, serve_factory, config_factory):
    """The client's continuous move times out while the link is down: the head must not spin on afterwards."""
    from tests.harness import Sim
    sim = sim_factory(protocol, camera=False, **FAST)
    relay = CuttableLink(int(sim.url.rsplit(":", 1)[1]))
    try:
        behind = Sim(sim.sim, relay.url, None, sim.rig)
        live = serve_factory(config_factory([behind]))
        head = HEADS[protocol]
        live.wait_connected(head, 15)
        r = live.client.post(f"/heads/{head}/velocity", json={"pan_deg_s": 4.0, "timeout_s": 1.0})
        assert r.status_code == 202, r.text
        _wait_for(lambda: sim.sim.head.moving(time.monotonic()), 3, "the head spinning")
        relay.cut()                     # the link drops; the unit spins on by itself
        time.sleep(2.5)                 # the dead-man passes while nothing can reach the unit
        j = live.client.get(f"/heads/{head}").json()
        assert j["connected"] is False and j["move_status"] == "UNKNOWN", j
        assert sim.sim.head.moving(time.monotonic())
        relay.restore()
        _wait_for(lambda: not sim.sim.head.moving(time.monotonic()), 8,
                  "the service halting the head once the link is back (its dead-man had expired)")
        a = sim.true_steps()
        time.sleep(0.5)
        assert sim.true_steps() == a, "still moving"
        j = _wait_for(lambda: (lambda j: j if j["connected"] and j["move_status"] == "IDLE" else None)(
            live.client.get(f"/heads/{head}").json()), 5, "IDLE after the halt")
        assert abs(j["pan"]["steps"] - round(a[0])) <= 1, (j, a)
    finally:
        relay.close()
