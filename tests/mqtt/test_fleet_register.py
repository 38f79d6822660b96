"""Registration from the fleet front (issue 24): ``POST /registrations`` with heads of two hosts, split per
site and sent as each site's admin command over MQTT, which only the fleet account may publish.

One real Mosquitto, two hosts for the module: lab1 (FLIR with the simulator's rendered camera) and lab2
(Pelco-D without a camera), both in world "hall", each with its rig's truth as the active calibration;
the front with an operator and an admin token. lab2's head is refused by its own host (no camera) while
lab1's run goes ahead: each site answers for its heads.
"""

from __future__ import annotations

import json
import threading
import time
import uuid

import pytest

from calibration.result import result_from_model
from tests.conftest import RIGS
from tests.harness import Harness, Live

from .conftest import PASSWORDS, accounts, mqtt_config, wait_for

FRONT_PASSWORD = "fleet-front-secret-0123"
TOKENS = {"operator": "fleet-operator-token-0123", "admin": "fleet-admin-token-01234"}
FINAL = ("succeeded", "failed", "cancelled", "interrupted")
QUICK = {"stations": 3, "settle_s": 0.0, "activate": False}


def _jsonable(x):
    return x.tolist() if hasattr(x, "tolist") else x


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    from pantilt_service.config import TokenConfig
    from pantilt_service.fleet.app import create_fleet_app
    from pantilt_service.fleet.directory import FleetDirectory
    from pantilt_service.mqtt.broker import Account, Mosquitto
    tmp = tmp_path_factory.mktemp("fleetreg")
    broker = Mosquitto(tmp / "broker", accounts() + [Account("front", FRONT_PASSWORD, "fleet")]).start()
    harness = Harness(tmp)
    front = None
    try:
        hosts = {}
        for site, sim in (("lab1", harness.sim("flir-ptu", camera=True)),
                          ("lab2", harness.sim("pelco-d", camera=False, rig=RIGS / "pelco-d-side.toml"))):
            stack = harness.stack(sims=[sim], mqtt=mqtt_config(broker, site, world="hall"),
                                  mqtt_client_id=f"pantilt-{site}-{uuid.uuid4().hex[:6]}", db=tmp / f"{site}.db")
            res = result_from_model(sim.rig.model(), head=stack.head, rms_px=0.2, stations=20)
            r = stack.live.client.put(f"/heads/{stack.head}/calibration", content=json.dumps(res, default=_jsonable),
                                      headers={"Content-Type": "application/json"})
            assert r.status_code == 200, r.text
            hosts[site] = stack
        directory = FleetDirectory(broker.url, username="front", password=FRONT_PASSWORD)
        front = Live(create_fleet_app(directory, tokens=[TokenConfig(role=r, token=t, name=f"{r}-at-front")
                                                         for r, t in TOKENS.items()]))
        wait_for(lambda: all((directory.calibration(f"{s}:{h.head}") or {}).get("world") == "hall"
                             for s, h in hosts.items() if f"{s}:{h.head}" in directory.ids())
                 and len(directory.ids()) == 2, 10, what="both heads and their calibrations at the front")
        front.directory, front.broker = directory, broker
        yield front, hosts
    finally:
        if front is not None:
            front.stop()
        harness.close()
        broker.stop()


def _post(front, role, body):
    return front.client.post("/registrations", json=body, headers={"Authorization": f"Bearer {TOKENS[role]}"})


def _wait_final(host, run_id, timeout=60.0) -> dict:
    return wait_for(lambda: (lambda r: r if r["state"] in FINAL else None)(
        host.live.client.get(f"/calibrations/{run_id}").json()), timeout, what=f"run {run_id} finished")


def test_only_the_fleet_account_publishes_a_sites_admin_commands(fleet):
    """The broker refuses an operator's and a viewer's registration (PUBACK 135), so no site ever sees it."""
    from pantilt_service.mqtt.client import MqttLink
    _front, hosts = fleet
    lab1 = hosts["lab1"]
    topic = "pantilt/_admin/lab1/register"
    body = json.dumps({"heads": [lab1.head], "request_id": "not-yours", **QUICK})
    port = _front.broker.port
    for user in ("op", "viewer"):
        link = MqttLink(f"mqtt://127.0.0.1:{port}", username=user, password=PASSWORDS[user],
                        client_id=f"test-{user}-{uuid.uuid4().hex[:6]}")
        done, got = threading.Event(), []
        link.client.on_publish = lambda _c, _u, _mid, rc, _p: (got.append(rc.value), done.set())
        link.start()
        try:
            assert link.wait_connected(10), link.last_error
            link.publish(topic, body, qos=1)
            assert done.wait(5)
            assert got == [135], (user, got)    # not authorized
        finally:
            link.stop()
    time.sleep(0.3)   # a run would be in the store by now
    assert _runs(lab1) == []


def _runs(host) -> list[dict]:
    r = host.live.client.get(f"/heads/{host.head}/calibrations")
    assert r.status_code == 200, r.text
    return r.json()["runs"]


def test_the_front_starts_a_registration_on_heads_of_two_hosts_each_site_answering_for_its_own(fleet):
    front, hosts = fleet
    lab1, lab2 = hosts["lab1"], hosts["lab2"]
    a, b = f"lab1:{lab1.head}", f"lab2:{lab2.head}"
    # an admin action at the front as on a host; a head no host has refuses the whole request, nothing sent
    r = _post(front, "operator", {"heads": [a], **QUICK})
    assert r.status_code == 403, r.text
    r = _post(front, "admin", {"heads": [a, "lab9:ptu1"], **QUICK})
    assert r.status_code == 404 and "lab9:ptu1" in r.json()["detail"], r.text
    r = _post(front, "admin", {"heads": [a], "stations": 2})
    assert r.status_code == 422, r.text      # the host's own rule, answered by the host: 3 to 6 stations
    assert _runs(lab1) == []

    r = _post(front, "admin", {"heads": [b, a], **QUICK})
    assert r.status_code == 202, r.text
    out = r.json()
    assert [x["head"] for x in out["heads"]] == [b, a]          # fleet ids, in the order asked
    refused, started = out["heads"]
    assert not refused["accepted"] and refused["error"] == "invalid" and "camera" in refused["detail"], refused
    assert started["accepted"] and started["run"]["state"] in ("queued", "running"), started
    assert sorted((s["site"], s["status"], s["heads"]) for s in out["sites"]) == [("lab1", 202, [a]),
                                                                                 ("lab2", 202, [b])]
    run_id = started["run"]["id"]
    assert [x["id"] for x in _runs(lab1)] == [run_id] and _runs(lab2) == []
    # the host's audit names the caller at the front, as an admin over MQTT
    who = [(e["action"], e["who"]) for e in lab1.live.client.get("/audit").json()
           if isinstance(e["detail"], dict) and e["detail"].get("run") == run_id]
    assert who == [("register", "mqtt:admin-at-front")], who
    done = _wait_final(lab1, run_id)
    assert done["state"] == "succeeded", done
