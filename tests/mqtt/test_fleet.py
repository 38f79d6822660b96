"""``pantilt fleet`` in front of three hosts on simulated heads: the REST API and the dashboard."""

from __future__ import annotations

import pytest

from tests.dashboard.conftest import MAX_SCREENSHOT_BYTES, SCREENSHOTS, launched_chromium
from tests.harness import Live

from .conftest import PASSWORDS, wait_for


@pytest.fixture
def fleet(mqtt_serve, broker):
    from pantilt_service.fleet.app import create_fleet_app
    from pantilt_service.fleet.directory import FleetDirectory
    hosts = {"lab1": mqtt_serve("lab1", "flir-ptu"), "lab2": mqtt_serve("lab2", "pelco-d"),
             "lab3": mqtt_serve("lab3", "flir-ptu")}
    directory = FleetDirectory(broker.url, username="op", password=PASSWORDS["op"])
    live = Live(create_fleet_app(directory))
    wait_for(lambda: len(directory.ids()) == 3 and all(v["available"] for v in directory.views()), 10,
             what="three heads online at the fleet")
    yield live, hosts
    live.stop()


def test_the_fleet_lists_every_head_and_commands_them_over_mqtt(fleet):
    live, hosts = fleet
    c = live.client
    heads = {h["id"]: h for h in c.get("/heads").json()}
    assert set(heads) == {"lab1:ptu1", "lab2:pelco1", "lab3:ptu1"}
    assert {h["site"] for h in heads.values()} == {"lab1", "lab2", "lab3"}
    assert all(h["available"] and h["availability"] == "online" and h["connected"] for h in heads.values())
    assert heads["lab2:pelco1"]["protocol"] == "pelco-d" and heads["lab2:pelco1"]["head"] == "pelco1"
    assert c.get("/whoami").json()["fleet"] is True

    r = c.post("/heads/lab3:ptu1/move", json={"pan_deg": 6.0})
    assert r.status_code == 202, r.text
    steps = r.json()["target"]["pan"]["steps"]
    hosts["lab3"].live.wait_idle("ptu1")
    assert hosts["lab3"].worker().state().pan_steps == steps != 0
    assert hosts["lab1"].worker().state().pan_steps == 0   # the others stay
    wait_for(lambda: c.get("/heads/lab3:ptu1").json()["pan"]["steps"] == steps, 5, what="the fleet's state")

    # refusals: the host's own answer (a limit), or the fleet's before anything is sent
    r = c.post("/heads/lab1:ptu1/move", json={"pan_steps": 10 ** 6})
    assert r.status_code == 422 and r.json()["error"] == "limit"
    r = c.post("/heads/lab1:ptu1/move", json={"pan_dge": 1})
    assert r.status_code == 422 and r.json()["error"] == "validation"
    r = c.post("/heads/lab9:ptu1/move", json={"pan_deg": 1})
    assert r.status_code == 404 and "lab1:ptu1" in r.json()["detail"]
    assert c.get("/heads/lab1:ptu1/snapshot").status_code == 404

    # presets through the fleet: saved on the host, listed from its retained topic, gone to
    assert c.post("/heads/lab3:ptu1/presets", json={"name": "gate"}).status_code == 201
    # listed as soon as the save is answered (the host publishes the list before its reply)
    assert [p["name"] for p in c.get("/heads/lab3:ptu1/presets").json()] == ["gate"]
    assert c.post("/heads/lab3:ptu1/home").status_code == 202
    hosts["lab3"].live.wait_idle("ptu1")
    assert c.post("/heads/lab3:ptu1/presets/gate/goto").status_code == 202
    hosts["lab3"].live.wait_idle("ptu1")
    assert hosts["lab3"].worker().state().pan_steps == steps
    assert c.post("/heads/lab3:ptu1/halt").json() == {"halted": True}
    assert c.delete("/heads/lab3:ptu1/presets/gate").status_code == 204
    audit = hosts["lab3"].live.service.store.audit_log("ptu1", 20)
    assert any(a["detail"] and a["detail"].get("origin") == "mqtt" and a["who"] == "mqtt:local" for a in audit)

    # a host that goes away: its heads stay listed, offline, and commands to them are refused unsent
    hosts["lab2"].adapter.stop()
    wait_for(lambda: not c.get("/heads/lab2:pelco1").json()["available"], 5, what="lab2 offline")
    v = c.get("/heads/lab2:pelco1").json()
    assert v["availability"] == "offline" and v["connected"] is False
    r = c.post("/heads/lab2:pelco1/move", json={"pan_deg": 3})
    assert r.status_code == 503 and "offline" in r.json()["detail"]
    assert hosts["lab2"].worker().state().pan_steps == 0


def test_the_dashboard_lists_every_heads_site_and_moves_one_on_another_host(fleet, tmp_path):
    live, hosts = fleet
    with launched_chromium() as browser:
        page = browser.new_page(viewport={"width": 1440, "height": 900})
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(live.url + "/#operate")
        for fid in ("lab1:ptu1", "lab2:pelco1", "lab3:ptu1"):
            page.wait_for_selector(f'[id="head-{fid}"]')
        items = page.locator(".head-item")
        assert items.count() == 3
        text = page.locator('[id="head-lab2:pelco1"]').inner_text()
        assert "lab2" in text and "online" in text and "pelco-d" in text
        assert page.title() == "pantilt · fleet"
        assert "stay on each host" in page.locator("#camera-empty").inner_text()
        # select the head on the third host and send it somewhere
        page.click('[id="head-lab3:ptu1"]')
        assert "stay on each host" in page.locator("#camera-empty").inner_text()
        page.wait_for_function("document.getElementById('pan-deg').textContent !== '—'")
        page.fill("#goto-pan", "12")
        page.fill("#goto-tilt", "-3")
        page.click("#goto-go")
        hosts["lab3"].live.wait_idle("ptu1")
        wait_for(lambda: hosts["lab3"].worker().state().pan_steps not in (0, None), 5, what="lab3 moved")
        s = hosts["lab3"].worker().state()
        assert s.pan_steps > 0 and s.tilt_steps < 0
        assert hosts["lab1"].worker().state().pan_steps == 0
        # the dashboard follows the move, read back from the retained state
        page.wait_for_function("Math.abs(parseFloat(document.getElementById('pan-deg').textContent) - 12) < 0.2",
                               timeout=10000)
        # a host going offline is shown as such
        hosts["lab1"].adapter.stop()
        page.wait_for_function("document.getElementById('head-lab1:ptu1').innerText.includes('offline')",
                               timeout=10000)
        shot = SCREENSHOTS / "fleet.png"   # docs/fleet.md shows it
        page.screenshot(path=str(shot))
        if shot.stat().st_size > MAX_SCREENSHOT_BYTES:
            from PIL import Image
            with Image.open(shot) as im:
                im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(shot, optimize=True)
        assert not errors, errors


def test_pantilt_fleet_on_the_command_line(mqtt_serve, broker, tmp_path):
    import os
    import re
    import subprocess
    import sys
    import threading

    import httpx

    from tests.conftest import ROOT
    mqtt_serve("lab1")
    env = dict(os.environ, PYTHONPATH=str(ROOT), PANTILT_MQTT_PASSWORD=PASSWORDS["op"])
    cmd = [sys.executable, "-m", "pantilt_service.cli", "fleet", "--mqtt", f"mqtt://op@127.0.0.1:{broker.port}"]
    # an open API beyond loopback moves heads: refused without tokens
    r = subprocess.run(cmd + ["--host", "0.0.0.0"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 1 and "server.host" in r.stderr and "tokens" in r.stderr, r.stderr
    proc = subprocess.Popen(cmd + ["--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    try:
        url = None
        for line in proc.stdout:
            m = re.search(r"(http://127\.0\.0\.1:\d+)/ ", line)
            if m:
                url = m.group(1)
                break
        assert url, "pantilt fleet did not start"
        threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
        wait_for(lambda: [h["id"] for h in httpx.get(f"{url}/api/v1/heads", timeout=5).json()] == ["lab1:ptu1"], 10,
                 what="the fleet lists lab1:ptu1")
    finally:
        proc.terminate()
        proc.wait(15)


def test_a_host_of_another_version_is_listed_as_it_sent_its_state(broker, client):
    """A state with fields this fleet does not know, or without some it does, is passed on, not a 500."""
    import json

    from pantilt_service.fleet.app import create_fleet_app
    from pantilt_service.fleet.directory import FleetDirectory
    other = client("lab3")
    other.publish("pantilt/lab3/availability", "online", retain=True)
    other.publish("pantilt/lab3/old/state", json.dumps({"id": "old", "connected": True, "zoom": 2}), retain=True)
    live = Live(create_fleet_app(FleetDirectory(broker.url, username="op", password=PASSWORDS["op"])))
    try:
        wait_for(lambda: live.client.get("/heads").status_code == 200 and live.client.get("/heads").json(), 10,
                 what="the head listed")
        (h,) = live.client.get("/heads").json()
        assert h["id"] == "lab3:old" and h["zoom"] == 2 and h["available"] is True
        assert live.client.get("/heads/lab3:old").status_code == 200
    finally:
        live.stop()
