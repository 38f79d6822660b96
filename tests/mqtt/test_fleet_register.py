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


def _wait_final(host, run_id, timeout=30.0) -> dict:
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


def test_the_fronts_registrations_are_an_admins_and_a_hosts_refusal_is_its_answer(fleet):
    front, hosts = fleet
    lab1, lab2 = hosts["lab1"], hosts["lab2"]
    a, b = f"lab1:{lab1.head}", f"lab2:{lab2.head}"
    r = _post(front, "operator", {"heads": [a], **QUICK})
    assert r.status_code == 403, r.text
    # a head no host has refuses the whole request: nothing is sent to any site
    r = _post(front, "admin", {"heads": [a, "lab9:ptu1"], **QUICK})
    assert r.status_code == 404 and "lab9:ptu1" in r.json()["detail"], r.text
    r = _post(front, "admin", {"heads": [a, a], **QUICK})
    assert r.status_code == 422 and "twice" in r.json()["detail"], r.text
    # the host's own rule, answered by the host (3 to 6 stations): nothing started anywhere, its refusal
    r = _post(front, "admin", {"heads": [a], "stations": 2})
    assert r.status_code == 422 and "3 to 6 stations" in r.json()["detail"], r.text
    assert r.json()["sites"] == [{"site": "lab1", "status": 422, "heads": [a], "body": {
        "detail": "a registration takes 3 to 6 stations, not 2", "error": "validation"}}]
    # lab2's head has no camera: its host refuses it (a 202 with the head refused, as on the host)
    r = _post(front, "admin", {"heads": [b], **QUICK})
    assert r.status_code == 202, r.text
    (only,) = r.json()["heads"]
    assert only["head"] == b and not only["accepted"] and only["error"] == "invalid" and "camera" in only["detail"]
    assert _runs(lab1) == [] and _runs(lab2) == []


# -- the front's dashboard: the re-register card on the Operate view, in headless Chromium ------------------

def test_the_fleet_page_registers_heads_of_two_hosts_and_follows_each_sites_run(fleet):
    from tests.dashboard.conftest import launched_chromium
    front, hosts = fleet
    lab1, lab2 = hosts["lab1"], hosts["lab2"]
    a, b = f"lab1:{lab1.head}", f"lab2:{lab2.head}"
    with launched_chromium() as browser:
        context = browser.new_context(viewport={"width": 1440, "height": 900})
        context.add_init_script(f"sessionStorage.setItem('pantilt.token', {TOKENS['admin']!r});")
        page = context.new_page()
        errors = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("response", lambda r: errors.append(r.url) if r.status == 404 else None)
        page.goto(front.url + "/#operate")
        page.wait_for_selector(f'#register-heads .register-head[data-head="{b}"]')
        assert page.is_visible("#register-card") and not page.is_visible('#tabs [data-tab="calibration"]')
        # which heads share a world: both hosts publish their calibrations in "hall"
        worlds = page.inner_text("#register-worlds")
        assert "hall" in worlds and a in worlds and b in worlds, worlds
        for fid in (a, b):
            page.check(f'#register-heads .register-head[data-head="{fid}"] input')
        page.select_option("#register-stations", "3")
        page.uncheck("#register-activate")
        with page.expect_response(lambda r: r.url.endswith("/api/v1/registrations")) as answer:
            page.click("#register-start")
        out = answer.value.json()
        assert answer.value.status == 202 and sorted(s["site"] for s in out["sites"]) == ["lab1", "lab2"], out
        run_id = next(h["run"]["id"] for h in out["heads"] if h["head"] == a)
        # lab1's run followed by its host's events through the front (running, then cancelled there: a
        # whole run would take seconds more); lab2's refusal from its host
        page.wait_for_selector(f'#register-table tr[data-head="{a}"][data-state="running"]')
        r = lab1.live.client.post(f"/calibrations/{run_id}/cancel")
        assert r.status_code == 200, r.text
        page.wait_for_selector(f'#register-table tr[data-head="{a}"][data-state="cancelled"]')
        refused = page.inner_text(f'#register-table tr[data-head="{b}"]')
        assert "refused" in refused and "camera" in refused, refused
        assert errors == [], errors
    assert [x["id"] for x in _runs(lab1)] == [run_id] and _runs(lab2) == []
    assert _wait_final(lab1, run_id)["state"] == "cancelled"
    # the host's audit names the caller at the front, an admin over MQTT
    who = [(e["action"], e["who"]) for e in lab1.live.client.get("/audit").json()
           if isinstance(e["detail"], dict) and e["detail"].get("run") == run_id]
    assert who == [("cancel", "local"), ("register", "mqtt:admin-at-front")], who   # newest first


def test_a_sites_admin_command_is_never_retained_nor_done_twice(fleet, monkeypatch):
    """What the front's account publishes itself: a retained registration is refused (it would start again on
    every reconnect), a bad body is named, a repeated request_id is refused by the host's core."""
    from .conftest import Client
    front, hosts = fleet
    lab1, lab2 = hosts["lab1"], hosts["lab2"]
    monkeypatch.setitem(PASSWORDS, "front", FRONT_PASSWORD)
    before = _runs(lab1)
    c = Client(front.broker, "front").start("pantilt/+/_admin/reply")
    try:
        c.publish("pantilt/_admin/lab1/register", {"heads": [lab1.head], "request_id": "kept", **QUICK}, retain=True)
        r = c.wait_reply("kept")
        assert r["status"] == 400 and r["body"]["error"] == "refused" and "retained" in r["body"]["detail"], r
        # and cleared by the site (its account may write its own admin topics): a new subscriber gets nothing
        late = Client(front.broker, "viewer").start("pantilt/_admin/lab1/#")
        try:
            time.sleep(0.3)   # a retained message is delivered with the SUBACK
            assert [m for m in late.seen if m[1]] == [], late.seen
        finally:
            late.close()
        c.publish("pantilt/_admin/lab1/register", {"heads": [lab1.head], "stations": "many", "request_id": "typo"})
        r = c.wait_reply("typo")
        assert r["status"] == 422 and "stations" in r["body"]["detail"], r
        assert _runs(lab1) == before
        errors = []
        for rid in ("twice", "twice"):   # lab2 refuses its head (no camera) the first time, the repeat as one
            c.publish("pantilt/_admin/lab2/register", {"heads": [lab2.head], "request_id": rid, **QUICK})
            wait_for(lambda: len(c.replies_to(rid)) == len(errors) + 1, 10, what="the reply")
            (head,) = c.replies_to(rid)[-1]["body"]["heads"]
            errors.append(head["error"])
        assert errors == ["invalid", "duplicate"], errors
    finally:
        c.close()
