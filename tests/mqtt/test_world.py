"""The world across hosts (issue 24): the fleet front triangulates and looks with heads on two hosts.

One real Mosquitto and three ``pantilt serve``-like services for the module, each with its own MQTT
connection and site: lab1 (FLIR, drivers/sim/rigs/ptu-d46.toml, and a second FLIR 35 degrees the other way
round the board) and lab2 (Pelco-D, pelco-d-side.toml, 40 degrees round the same board) in world "hall",
lab3 (FLIR) in its own. Each rig's truth is uploaded
to its host as the head's active calibration; the hosts publish it, the front holds it. Pixels are the
truth's projections at the steps the simulators really stand at. The front's dashboard is driven in
headless Chromium at the end (its hand-off panel, for heads on two hosts).
"""

from __future__ import annotations

import json
import time
import tomllib
import uuid

import numpy as np
import pytest

from calibration import triangulation as tr
from calibration.result import result_from_model
from drivers.sim.rig import load_rig
from tests.conftest import RIGS
from tests.harness import Live, Sim, make_config

from .conftest import Client, accounts, mqtt_config, wait_for

X = [0.55, 0.45, -0.7]        # between the heads and the board, off it
HALL = "hall"
FRONT_PASSWORD = "fleet-front-secret-0123"


class Site:
    def __init__(self, name, rig, live, sim, adapter, head):
        self.name, self.rig, self.live, self.sim, self.adapter, self.head = name, rig, live, sim, adapter, head

    @property
    def fid(self) -> str:
        return f"{self.name}:{self.head}"

    def steps(self) -> np.ndarray:
        return np.array(self.sim.head.steps(time.monotonic()), float)

    def pixel(self, world, steps=None) -> list[float]:
        st = self.steps() if steps is None else np.asarray(steps, float)
        return tr.pixels_at_steps(self.rig.model(), np.asarray(world, float)[None], st)[0].tolist()

    def upload(self, rms_px=0.2) -> str:
        res = result_from_model(self.rig.model(), head=self.head, rms_px=rms_px, stations=20)
        r = self.live.client.put(f"/heads/{self.head}/calibration", content=json.dumps(res, default=_np),
                                 headers={"Content-Type": "application/json"})
        assert r.status_code == 200, r.text
        return r.json()["id"]


def _np(x):
    return x.tolist() if isinstance(x, np.ndarray) else x.item()


def _moved(rig, degrees: float):
    """``rig`` with its base carried ``degrees`` round the board's centre (the world stays)."""
    import math

    import cv2

    from calibration import synthetic_heads as sh
    from drivers.sim.rig import rig_from_mapping
    T = sh.moved_about(rig.model(), math.radians(degrees), [0.7, 0.5, 0.0]).T_base_world
    table = tomllib.loads((RIGS / "ptu-d46.toml").read_text())
    table["T_base_world"] = {"rotvec": cv2.Rodrigues(T[:3, :3])[0].ravel().tolist(), "t": T[:3, 3].tolist()}
    return rig_from_mapping(table)


class World(list):
    """[front, sites], and ``restart_front()``: the front stopped and started again on its database."""


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from drivers.sim.simulator import Simulator
    from pantilt_service.app import create_app
    from pantilt_service.fleet.app import create_fleet_app
    from pantilt_service.fleet.directory import FleetDirectory
    from pantilt_service.mqtt.adapter import attach
    from pantilt_service.mqtt.broker import Mosquitto
    tmp = tmp_path_factory.mktemp("world")
    from pantilt_service.mqtt.broker import Account
    broker = Mosquitto(tmp / "broker", accounts() + [Account("front", FRONT_PASSWORD, "fleet")]).start()
    sites, sims, lives = {}, [], []
    try:
        for name, rig_file, frame in (("lab1", "ptu-d46.toml", HALL), ("lab2", "pelco-d-side.toml", HALL),
                                      ("lab3", "ptu-d46.toml", None)):
            rigs = [load_rig(RIGS / rig_file)]
            if name == "lab1":     # and a second head, 35 degrees the other way round the board, that sees nothing
                rigs.append(_moved(rigs[0], -35.0))
            host_sims = [Simulator(r) for r in rigs]
            sims.extend(host_sims)
            ports = [sm.start_tcp("127.0.0.1", 0) for sm in host_sims]
            config = make_config([Sim(sm, f"socket://{h}:{p}", None, r) for sm, (h, p), r in zip(host_sims, ports, rigs)])
            rig, sim = rigs[0], host_sims[0]
            config.mqtt = mqtt_config(broker, name, world=frame)
            app = create_app(config, store_path=tmp / f"{name}.db")
            adapter = attach(app, config.mqtt, client_id=f"pantilt-{name}-{uuid.uuid4().hex[:6]}")
            live = Live(app)
            lives.append(live)
            head = config.heads[0].id
            live.wait_connected(head)
            assert adapter.link.wait_connected(10), adapter.link.last_error
            sites[name] = Site(name, rig, live, sim, adapter, head)
            if len(rigs) > 1:
                live.wait_connected(config.heads[1].id)
                sites[f"{name}b"] = Site(name, rigs[1], live, host_sims[1], adapter, config.heads[1].id)
        for s in sites.values():
            s.upload()

        def start_front():
            directory = FleetDirectory(broker.url, username="front", password=FRONT_PASSWORD)
            front = Live(create_fleet_app(directory, store_path=tmp / "front.db"))
            lives.append(front)
            wait_for(lambda: all((c := directory.calibration(s.fid)) and c["id"] == s.live.client.get(
                f"/heads/{s.head}").json()["calibration"] for s in sites.values() if s.fid in directory.ids()) and
                len(directory.ids()) == len(sites), 10, what="the heads and their calibrations at the front")
            front.broker = broker
            return front

        world = World([start_front(), sites])

        def restart_front():
            world[0].stop()
            lives.remove(world[0])
            world[0] = start_front()
            return world[0]
        world.restart_front = restart_front
        yield world
    finally:
        for live in reversed(lives):
            live.stop()
        for sim in sims:
            sim.close()
        broker.stop()


def _floor_px(rig):
    """Half a step on each axis seen through the lens: the best whole steps can centre a point."""
    f = rig.camera.K[0, 0]
    return float(np.hypot(0.5 * rig.head.pan_scale * f, 0.5 * rig.head.tilt_scale * f))


def _distance_to_polyline(p, line):
    a, d = line[:-1], np.diff(line, axis=0)
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - p, axis=1)))


def _polled_at_rest(site):
    """The host's poll history ends with two polls where the head rests: a track's sightings take their steps
    from it (extrapolated past the last poll at the last two's rate)."""
    w = site.live.service.worker(site.head)
    rest = site.steps().tolist()
    wait_for(lambda: len(h := w.position_history()) >= 2 and list(h[-1][1:]) == rest and list(h[-2][1:]) == rest,
             3, what=f"{site.fid}'s poll history at its rest")


def _idle(front, site):
    site.live.wait_idle(site.head)
    steps = site.steps()
    wait_for(lambda: (v := front.client.get(f"/heads/{site.fid}").json())["pan"]["steps"] == steps[0]
             and v["tilt"]["steps"] == steps[1] and not v["moving"], 5, what=f"{site.fid} at rest at the front")


def test_a_target_is_looked_at_and_triangulated_by_heads_on_two_hosts(world):
    front, sites = world
    c = front.client
    a, b = sites["lab1"], sites["lab2"]
    r = c.post("/targets/look", json={"world": X, "heads": [a.fid, b.fid]})
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["world"] == X and [h["head"] for h in body["heads"]] == [a.fid, b.fid]
    assert all(h["accepted"] and h["error"] is None for h in body["heads"]), body
    for s, h in zip((a, b), body["heads"]):
        _idle(front, s)
        assert (s.steps() == [h["pan"]["steps"], h["tilt"]["steps"]]).all()
        miss = np.linalg.norm(np.array(s.pixel(X)) - s.rig.camera.K[:2, 2])
        assert miss <= _floor_px(s.rig) + 1e-6, (s.fid, miss)
        # each head's own point, executed and audited on its host
        audit = s.live.service.store.audit_log(s.head, 5)
        assert any(e["action"] == "point" and e["detail"].get("origin") == "mqtt" for e in audit), audit
    assert sites["lab3"].steps().tolist() == [0.0, 0.0]

    # nudge one head: the front triangulates from its published position and both calibrations
    assert c.post(f"/heads/{a.fid}/move", json={"pan_steps": 40, "tilt_steps": 20, "relative": True}).status_code == 202
    _idle(front, a)
    obs = [{"head": s.fid, "pixel": s.pixel(X)} for s in (a, b)]
    r = c.post("/targets/triangulate", json={"observations": obs})
    assert r.status_code == 200, r.text
    t = r.json()
    assert np.linalg.norm(np.array(t["world"]) - X) < 1e-6
    assert t["heads"] == [a.fid, b.fid] and [o["steps_from"] for o in t["observations"]] == ["current", "current"]
    assert [o["pan_steps"] for o in t["observations"]] == [int(a.steps()[0]), int(b.steps()[0])]
    assert [o["calibration"] for o in t["observations"]] == [
        s.live.client.get(f"/heads/{s.head}").json()["calibration"] for s in (a, b)]
    assert np.all(np.linalg.eigvalsh(np.array(t["covariance"])) > 0)

    # the ray of a's pixel in b's image passes through where b sees X
    r = c.post("/targets/ray", json={"head": a.fid, "pixel": obs[0]["pixel"], "heads": [b.fid], "near": 0.3,
                                     "far": 3.0, "samples": 200})
    assert r.status_code == 200, r.text
    curve = np.array([p for p in r.json()["heads"][0]["curve"] if p is not None])
    assert _distance_to_polyline(np.array(b.pixel(X)), curve) < 0.5


def test_heads_in_different_world_frames_are_refused_and_nothing_moves(world):
    front, sites = world
    c = front.client
    a, lone = sites["lab1"], sites["lab3"]
    before = (a.steps().tolist(), lone.steps().tolist())
    r = c.post("/targets/look", json={"world": X, "heads": [a.fid, lone.fid]})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "different world frames" in detail and "'hall'" in detail and "'site:lab3'" in detail, detail
    assert lone.fid in detail and a.fid in detail
    obs = [{"head": s.fid, "pixel": s.pixel(X)} for s in (a, lone)]
    r = c.post("/targets/triangulate", json={"observations": obs})
    assert r.status_code == 422 and "different world frames" in r.json()["detail"]
    r = c.post("/targets/ray", json={"head": a.fid, "pixel": obs[0]["pixel"], "heads": [lone.fid]})
    assert r.status_code == 422 and "different world frames" in r.json()["detail"]
    r = c.post("/targets/look", json={"world": X, "heads": [a.fid, "lab9:ptu1"]})
    assert r.status_code == 404 and "lab9:ptu1" in r.json()["detail"]
    time.sleep(0.3)   # a move would have started by now (the hosts poll at 8 Hz)
    assert (a.steps().tolist(), lone.steps().tolist()) == before


def test_a_new_calibration_on_a_host_is_the_one_the_front_uses(world):
    front, sites = world
    c = front.client
    a, b = sites["lab1"], sites["lab2"]
    cid = a.upload(rms_px=0.25)
    wait_for(lambda: front.app.state.fleet.calibration(a.fid)["id"] == cid, 5, what="the new calibration published")
    obs = [{"head": s.fid, "pixel": s.pixel(X)} for s in (a, b)]
    t = c.post("/targets/triangulate", json={"observations": obs}).json()
    assert t["observations"][0]["calibration"] == cid


def test_automations_triangulate_and_look_over_mqtt_through_the_front(world):
    """The same over MQTT: ``pantilt/_fleet/targets/cmd/<verb>``, answered by the front alone."""
    from paho.mqtt.packettypes import PacketTypes

    from pantilt_service.mqtt.client import props
    front, sites = world
    a, b = sites["lab1"], sites["lab2"]
    auto = Client(front.broker, "op").start("pantilt/_fleet/targets/reply", "pantilt/_reply/_fleet/#")
    try:
        _idle(front, a)
        obs = [{"head": s.fid, "pixel": s.pixel(X)} for s in (a, b)]
        pr = props(PacketTypes.PUBLISH, ResponseTopic="pantilt/_reply/_fleet/auto1", CorrelationData=b"t-1")
        r = auto.command("_fleet", "targets", "triangulate", {"observations": obs, "request_id": "t-1"},
                         properties=pr)
        assert r["status"] == 200, r
        assert np.linalg.norm(np.array(r["body"]["world"]) - X) < 1e-6
        wait_for(lambda: len(auto.replies_to("t-1")) == 2, 5, what="the reply on the response topic too")

        target = [0.6, 0.5, -0.8]
        r = auto.command("_fleet", "targets", "look", {"world": target, "heads": [a.fid, b.fid], "request_id": "l-1"},
                         properties=props(PacketTypes.PUBLISH, MessageExpiryInterval=10))
        assert r["status"] == 202 and all(h["accepted"] for h in r["body"]["heads"]), r
        for s in (a, b):
            _idle(front, s)
            assert np.linalg.norm(np.array(s.pixel(target)) - s.rig.camera.K[:2, 2]) <= _floor_px(s.rig) + 1e-6
        here = (a.steps().tolist(), b.steps().tolist())

        # refusals, none of which moves a head: repeated, expired, misspelt, other worlds, a foreign reply area
        auto.publish("pantilt/_fleet/targets/cmd/look", {"world": X, "heads": [a.fid, b.fid], "request_id": "l-1"})
        r = wait_for(lambda: [x for x in auto.replies_to("l-1") if x["status"] != 202], 10, what="the repeat's reply")
        assert r[0]["status"] == 409 and r[0]["body"]["error"] == "duplicate", r
        r = auto.command("_fleet", "targets", "look", {"world": X, "heads": [a.fid], "expires_at": time.time() - 1})
        assert r["status"] == 409 and r["body"]["error"] == "expired", r
        r = auto.command("_fleet", "targets", "look", {"wrld": X, "heads": [a.fid]})
        assert r["status"] == 422 and "wrld" in r["body"]["detail"], r
        r = auto.command("_fleet", "targets", "look", {"world": X, "heads": [a.fid, sites["lab3"].fid]})
        assert r["status"] == 422 and "different world frames" in r["body"]["detail"], r
        r = auto.command("_fleet", "targets", "aim", {"world": X, "heads": [a.fid]})
        assert r["status"] == 404 and r["body"]["error"] == "unknown_verb", r
        r = auto.command("_fleet", "targets", "look", {"world": X, "heads": [a.fid], "request_id": "x-1"},
                         properties=props(PacketTypes.PUBLISH, ResponseTopic="pantilt/lab1/availability"))
        assert r["status"] == 422 and "_reply/_fleet" in r["body"]["detail"], r
        time.sleep(0.3)   # a move would have started by now
        assert (a.steps().tolist(), b.steps().tolist()) == here
    finally:
        auto.close()


# -- the front's dashboard (issue 24): the hand-off panel for these heads, in headless Chromium --------------
# Camera images stay on the hosts, so on the front the hand-off takes numbers: a world point, pixels.

@pytest.fixture
def front_page(world):
    from playwright.sync_api import sync_playwright

    from tests.dashboard.conftest import CHROMIUM_ARGS, chromium_path
    front, _ = world
    path = chromium_path()
    assert path, "Debian's chromium is missing (make test installs it)"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1440, "height": 900})
        page.errors = []
        page.on("console", lambda m: page.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: page.errors.append(str(e)))
        page.goto(front.url + "/#operate")
        page.wait_for_selector('#typed-heads .typed-head[data-head="lab3:ptu1"]')
        yield page
        browser.close()


def row(fid):
    return f'#typed-heads .typed-head[data-head="{fid}"]'


def test_the_fleet_pages_hand_off_looks_and_triangulates_with_heads_on_two_hosts(world, front_page):
    front, sites = world
    page = front_page
    a, b, lone = sites["lab1"], sites["lab2"], sites["lab3"]
    # no images here: no tiles, and nothing asked of the hosts' cameras
    assert page.locator(".handoff-tile").count() == 0 and not page.is_visible("#handoff-tiles")
    lone_before = lone.steps().tolist()
    page.uncheck(f"{row(lone.fid)} .typed-use")
    for k, x in zip("xyz", X):
        page.fill(f"#typed-world-{k}", str(x))
    page.click("#typed-look")
    page.wait_for_selector(f"{row(b.fid)} .typed-outcome >> text=turning to")
    for s in (a, b):
        _idle(front, s)
        miss = np.linalg.norm(np.array(s.pixel(X)) - s.rig.camera.K[:2, 2])
        assert miss <= _floor_px(s.rig) + 1e-6, (s.fid, miss)   # each centres X, the Pelco-D on its own host too
    assert lone.steps().tolist() == lone_before

    # the pixels where both see X (as their hosts' dashboards would show them): the front triangulates X
    for s in (a, b):
        u, v = s.pixel(X)
        page.fill(f"{row(s.fid)} .typed-u", f"{u:.3f}")
        page.fill(f"{row(s.fid)} .typed-v", f"{v:.3f}")
    for k in "xyz":
        page.fill(f"#typed-world-{k}", "")
    page.click("#typed-triangulate")
    page.wait_for_selector("#handoff-world")
    got = [float(page.input_value(f"#typed-world-{k}")) for k in "xyz"]
    assert np.allclose(got, X, atol=2e-3), got
    assert f"from {a.fid}, {b.fid}" in page.inner_text("#handoff-result")
    assert page.locator("#handoff-plan #plan-point").count() == 1
    assert page.locator("#handoff-plan .plan-cam").count() == 2
    from tests.dashboard.conftest import MAX_SCREENSHOT_BYTES, SCREENSHOTS
    shot = SCREENSHOTS / "fleet-handoff.png"
    page.locator("#handoff-card").screenshot(path=str(shot))
    if shot.stat().st_size > MAX_SCREENSHOT_BYTES:
        from PIL import Image
        with Image.open(shot) as im:
            im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(shot, optimize=True)

    assert page.errors == [], page.errors

    # a head of another world among them: the front refuses them all, says why, and nothing moves
    before = (a.steps().tolist(), b.steps().tolist(), lone.steps().tolist())
    page.check(f"{row(lone.fid)} .typed-use")
    page.click("#typed-look")
    page.wait_for_selector(".toast.error >> text=different world frames")
    time.sleep(0.3)   # a move would have started by now (the hosts poll at 8 Hz)
    assert (a.steps().tolist(), b.steps().tolist(), lone.steps().tolist()) == before
    assert [e for e in page.errors if "status of 422" not in e] == [], page.errors   # the refusal itself


def test_a_restarted_front_still_refuses_a_repeated_request_id_and_a_retained_command_is_cleared(world):
    """The front's request ids are claimed in its own database (``Store.claim_once``), so a repeat after a restart
    moves no head; a retained command is refused and cleared, so the broker hands it to no later subscriber."""
    front, sites = world
    a = sites["lab1"]
    target = [0.62, 0.47, -0.75]
    auto = Client(front.broker, "op").start("pantilt/_fleet/targets/reply")
    late = None
    try:
        _idle(front, a)
        r = auto.command("_fleet", "targets", "look", {"world": target, "heads": [a.fid], "request_id": "once-1"})
        assert r["status"] == 202 and r["body"]["heads"][0]["accepted"], r
        front = world.restart_front()
        assert a.live.client.post(f"/heads/{a.head}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
        _idle(front, a)
        here = a.steps().tolist()
        auto.publish("pantilt/_fleet/targets/cmd/look", {"world": target, "heads": [a.fid], "request_id": "once-1"})
        r = wait_for(lambda: [x for x in auto.replies_to("once-1") if x["status"] != 202], 10, what="the repeat's reply")
        assert r[0]["status"] == 409 and r[0]["body"]["error"] == "duplicate", r

        topic = "pantilt/_fleet/targets/cmd/look"
        auto.publish(topic, {"world": target, "heads": [a.fid], "request_id": "kept-1"}, retain=True)
        r = auto.wait_reply("kept-1")
        assert r["body"]["error"] == "refused" and "retained" in r["body"]["detail"], r
        time.sleep(0.2)                      # the clearing follows the reply from the front
        late = Client(front.broker, "op").start(topic)
        time.sleep(0.3)                      # a retained message comes just after the SUBACK
        assert not [m for m in late.seen if m[0] == topic and m[1]], late.seen
        assert a.steps().tolist() == here
    finally:
        auto.close()
        if late is not None:
            late.close()


def test_heads_on_two_hosts_follow_one_target_through_the_front_and_a_halt_on_one_ends_it(world):
    """``POST /targets/track`` at the front: each host tracks the target (detections posted at the front go to
    its host), publishes its sightings with its steps, and the front triangulates them."""
    front, sites = world
    a, b = sites["lab1"], sites["lab2"]
    c = front.client
    _idle(front, a)
    _idle(front, b)
    # a marker needs the heads' own frames, and these hosts have no camera: refused, nothing moves
    here = (a.steps().tolist(), b.steps().tolist())
    r = c.post("/targets/track", json={"heads": [a.fid, b.fid], "target": {"marker": 7}})
    assert r.status_code == 404 and "could track it" in r.json()["detail"] and "camera" in r.json()["detail"], r.text
    assert (a.steps().tolist(), b.steps().tolist()) == here

    assert c.post("/targets/look", json={"world": X, "heads": [a.fid, b.fid]}).status_code == 202
    for s in (a, b):
        _idle(front, s)
        _polled_at_rest(s)
    r = c.post("/targets/track", json={"heads": [a.fid, b.fid], "target": "external", "lost_after_s": 5})
    assert r.status_code == 202, r.text
    assert {h: v["role"] for h, v in r.json()["heads"].items()} == {a.fid: "sees", b.fid: "sees"}, r.json()
    for _ in range(3):
        for s in (a, b):
            r = c.post("/targets/track/detections", json={"head": s.fid, "time": time.time(), "pixel": s.pixel(X)})
            assert r.status_code == 202, r.text
        time.sleep(0.05)
    v = wait_for(lambda: (v := c.get("/targets/track").json())["fixes"] and v, 5, what="a fix at the front")
    assert v["state"] == "tracking" and np.linalg.norm(np.subtract(v["last_fix"]["world"], X)) < 0.02, v
    assert all(h["sightings"] >= 1 for h in v["heads"].values()), v["heads"]

    assert b.live.client.post(f"/heads/{b.head}/halt").status_code == 200
    v = wait_for(lambda: (v := c.get("/targets/track").json())["state"] != "tracking" and v, 5,
                 what="the front's track ended")
    assert v["state"] == "stopped" and "halt" in v["reason"] and b.fid in v["reason"], v
    wait_for(lambda: a.live.client.get(f"/heads/{a.head}/track").json()["state"] == "stopped", 5,
             what="lab1's own track stopped by the front")

    # the same verb for automations, on the front's MQTT door
    auto = Client(front.broker, "op").start("pantilt/_fleet/targets/reply")
    try:
        r = auto.command("_fleet", "targets", "track", {"heads": [a.fid, b.fid], "target": "external"})
        assert r["status"] == 202 and r["body"]["state"] == "acquiring", r
        r = auto.command("_fleet", "targets", "track", {"action": "stop"})
        assert r["status"] == 200 and r["body"]["state"] == "stopped" and r["body"]["reason"] == "stopped", r
    finally:
        auto.close()


def test_a_head_whose_own_track_lost_the_target_is_pointed_at_it_by_the_front(world):
    """Three heads: two see the target (detections posted), the third's own track gets none and ends lost;
    the front then points that head at the triangulated point, while the other two keep seeing it."""
    front, sites = world
    a, b, d = sites["lab1"], sites["lab2"], sites["lab1b"]
    c = front.client
    for s in (a, b, d):       # on whole steps (a track's velocity stops between them)
        assert s.live.client.post(f"/heads/{s.head}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
    for s in (a, b, d):
        _idle(front, s)
    # the two that see it look at it first: the fixes are then of heads at rest (what this test is not about:
    # sightings from heads turning fast, whose steps at the exposure the host interpolates)
    assert c.post("/targets/look", json={"world": X, "heads": [a.fid, b.fid]}).status_code == 202
    for s in (a, b):
        _idle(front, s)
        _polled_at_rest(s)
    r = c.post("/targets/track", json={"heads": [a.fid, b.fid, d.fid], "target": "external", "lost_after_s": 0.6})
    assert r.status_code == 202, r.text
    end, still = time.monotonic() + 10.0, 0
    while time.monotonic() < end and still < 4:      # until the three have been at rest a while
        for s in (a, b):
            c.post("/targets/track/detections", json={"head": s.fid, "time": time.time(), "pixel": s.pixel(X)})
        v = c.get("/targets/track").json()
        at_rest = v["heads"][d.fid]["looks"] >= 2 and not any(s.sim.head.moving() for s in (a, b, d))
        still = still + 1 if at_rest else 0
        time.sleep(0.1)
    assert v["state"] == "tracking" and v["heads"][d.fid]["role"] == "looks", (v["fixes"], v["heads"])
    assert "lost" in v["heads"][d.fid]["detail"], v["heads"][d.fid]
    d.live.wait_idle(d.head)
    # within half a degree: the fixes come from heads that are themselves turning onto the point
    off_deg = np.degrees(np.arctan(np.linalg.norm(np.array(d.pixel(X)) - d.rig.camera.K[:2, 2]) / d.rig.camera.K[0, 0]))
    assert off_deg < 0.5, off_deg
    assert c.delete("/targets/track").json()["state"] == "stopped"
