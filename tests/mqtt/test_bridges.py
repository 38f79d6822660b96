"""Bridged sites (issue 24): two site brokers bridged to a central one, a fleet front on the central side.

Real Mosquitto processes on loopback: central, and per site a broker bridged up to it over MQTT 5 as
docs/fleet.md shows (``pantilt_service.mqtt.broker.bridge_lines``), its uplink a relay the test cuts
(:mod:`.uplink`). Site lab1 has a FLIR head, lab2 a Pelco-D one, each on its own ``pantilt serve``
connected to its own site's broker. One broker set for the module.
"""

from __future__ import annotations

import time
import uuid

import pytest
from paho.mqtt.packettypes import PacketTypes

from tests.harness import Live, SimPool, make_config

from .conftest import PASSWORDS, Client, accounts, mqtt_config, wait_for
from .uplink import Uplink

HEALED_WITHIN_S = 10.0     # Mosquitto 2.0 retries a bridge every few seconds, then resends the retained state


class Site:
    def __init__(self, name, broker, uplink, live, adapter, head):
        self.name, self.broker, self.uplink, self.live, self.adapter, self.head = \
            name, broker, uplink, live, adapter, head

    @property
    def fid(self) -> str:
        return f"{self.name}:{self.head}"

    def steps(self):
        s = self.live.service.worker(self.head).state()
        return s.pan_steps, s.tilt_steps

    def moves_on_wire(self) -> int:
        """Position moves sent to the unit so far (FLIR PP/TP, Pelco-D 0x4b/0x4d)."""
        n = 0
        for f in self.live.service.worker(self.head).frames(1000):
            hx = f["hex"].split()
            if f["dir"] == "tx" and ((f["text"][:2] in ("PP", "TP") and f["text"][2:3] not in ("", " "))
                                     or (len(hx) == 7 and hx[0] == "ff" and hx[3] in ("4b", "4d"))):
                n += 1
        return n


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    from pantilt_service.app import create_app
    from pantilt_service.fleet.app import create_fleet_app
    from pantilt_service.fleet.directory import FleetDirectory
    from pantilt_service.mqtt.adapter import attach
    from pantilt_service.mqtt.broker import Mosquitto, bridge_lines
    tmp = tmp_path_factory.mktemp("bridges")
    central = Mosquitto(tmp / "central", accounts()).start()
    started, pools, lives = [central], [], []
    out = {}
    try:
        for name, protocol in (("lab1", "flir-ptu"), ("lab2", "pelco-d")):
            uplink = Uplink(central.port)
            started.append(uplink)
            broker = Mosquitto(tmp / name, accounts(), extra=tuple(bridge_lines(
                "central", name, f"127.0.0.1:{uplink.port}", PASSWORDS[name]))).start()
            started.append(broker)
            pool = SimPool()
            pools.append(pool)
            config = make_config([pool(protocol, camera=False)])
            config.mqtt = mqtt_config(broker, name)
            app = create_app(config, store_path=tmp / f"{name}.db")
            adapter = attach(app, config.mqtt, client_id=f"pantilt-{name}-{uuid.uuid4().hex[:6]}")
            live = Live(app)
            lives.append(live)
            live.wait_connected(config.heads[0].id)
            assert adapter.link.wait_connected(10), adapter.link.last_error
            out[name] = Site(name, broker, uplink, live, adapter, config.heads[0].id)
        directory = FleetDirectory(central.url, username="op", password=PASSWORDS["op"])
        front = Live(create_fleet_app(directory))
        lives.append(front)
        wait_for(lambda: len(directory.ids()) == 2 and all(v["available"] for v in directory.views()), 15,
                 what="both sites' heads online at the central fleet front")
        watcher = Client(central, "viewer").start("pantilt/#")
        yield front, out, central, watcher
        watcher.close()
    finally:
        for live in reversed(lives):
            live.stop()
        for pool in pools:
            pool.close()
        for thing in reversed(started):
            (thing.close if isinstance(thing, Uplink) else thing.stop)()


def _front_agrees(front, site) -> bool:
    v = front.client.get(f"/heads/{site.fid}").json()
    return v["available"] and v["connected"] and (v["pan"]["steps"], v["tilt"]["steps"]) == site.steps()


def test_the_central_front_drives_heads_on_both_bridged_sites(sites):
    front, s, _central, _watcher = sites
    c = front.client
    assert {x["site"]: x["availability"] for x in c.get("/sites").json()} == {"lab1": "online", "lab2": "online"}
    for site, deg in ((s["lab1"], 4.0), (s["lab2"], -6.0)):
        r = c.post(f"/heads/{site.fid}/move", json={"pan_deg": deg})
        assert r.status_code == 202, r.text
        site.live.wait_idle(site.head)
        assert site.steps()[0] == r.json()["target"]["pan"]["steps"] != 0
        wait_for(lambda: _front_agrees(front, site), 5, what=f"{site.fid}'s state at the front")


def test_a_cut_uplink_leaves_local_control_shows_unreachable_runs_nothing_late_and_heals(sites):
    front, s, central, watcher = sites
    c = front.client
    lab1, lab2 = s["lab1"], s["lab2"]
    lab1.live.wait_idle(lab1.head)
    lab1.uplink.cut()
    wait_for(lambda: front.app.state.fleet.sites().get("lab1") == "unreachable", 5, what="lab1 unreachable")
    v = c.get(f"/heads/{lab1.fid}").json()
    assert v["availability"] == "unreachable" and not v["available"] and v["connected"] is False
    assert {x["site"]: x["availability"] for x in c.get("/sites").json()} == {"lab1": "unreachable", "lab2": "online"}
    # the front sends nothing to it; the other site is untouched
    r = c.post(f"/heads/{lab1.fid}/move", json={"pan_deg": 30})
    assert r.status_code == 503 and "unreachable" in r.json()["detail"] and "local control" in r.json()["detail"]
    assert c.post(f"/heads/{lab2.fid}/move", json={"pan_deg": 2}).status_code == 202

    # an automation on the central side sends lab1 commands anyway, meant for the next second
    from pantilt_service.mqtt.client import props
    late = [uuid.uuid4().hex, uuid.uuid4().hex]
    auto = Client(central, "op").start()
    try:
        auto.publish(f"pantilt/lab1/{lab1.head}/cmd/move", {"pan_deg": 40, "request_id": late[0]},
                     properties=props(PacketTypes.PUBLISH, MessageExpiryInterval=1))
        auto.publish(f"pantilt/lab1/{lab1.head}/cmd/move", {"pan_deg": 45, "request_id": late[1],
                                                            "expires_at": time.time() + 1})
    finally:
        auto.close()

    # local control goes on: the host's REST, and MQTT on the site's own broker
    r = lab1.live.client.post(f"/heads/{lab1.head}/move", json={"pan_deg": -7})
    assert r.status_code == 202
    lab1.live.wait_idle(lab1.head)
    local = Client(lab1.broker, "op").start(f"pantilt/lab1/{lab1.head}/reply")
    try:
        r = local.command("lab1", lab1.head, "move", {"pan_deg": -9, "tilt_deg": 3})
        assert r["status"] == 202, r
    finally:
        local.close()
    lab1.live.wait_idle(lab1.head)
    here = lab1.steps()
    assert here[0] == r["body"]["target"]["pan"]["steps"] and here[0] < 0
    moves = lab1.moves_on_wire()
    time.sleep(max(0.0, 1.2 - 0.0))   # both late commands have expired by now

    healed_at = time.monotonic()
    lab1.uplink.heal()
    wait_for(lambda: _front_agrees(front, lab1), HEALED_WITHIN_S, step=0.05,
             what="lab1 reachable again with its state whole at the front")
    took = time.monotonic() - healed_at
    assert front.app.state.fleet.sites()["lab1"] == "online"
    # the state moved during the cut is the front's now (not the one it had before the cut)
    assert c.get(f"/heads/{lab1.fid}").json()["pan"]["steps"] == here[0]
    time.sleep(0.5)   # a late command would be executing by now
    assert lab1.steps() == here and lab1.moves_on_wire() == moves
    replies = [r for rid in late for r in watcher.replies_to(rid)]
    assert all(r["status"] == 409 and r["body"]["error"] == "expired" for r in replies), replies
    # and the front drives it again
    r = c.post(f"/heads/{lab1.fid}/move", json={"pan_deg": 1})
    assert r.status_code == 202, r.text
    print(f"healed within {took:.2f} s")
