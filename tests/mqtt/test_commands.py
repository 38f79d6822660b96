"""Commands over a real Mosquitto: every verb answered on .../reply, refusals named, third-party clients."""

from __future__ import annotations

import json
import subprocess
import time
import uuid

import pytest

from .conftest import PASSWORDS, wait_for


@pytest.fixture
def host(mqtt_serve):
    return mqtt_serve("lab1", "flir-ptu")


def upload_truth(host):
    from tests.harness import truth_result
    result = truth_result(host.sims[0], host.head)
    r = host.live.client.put(f"/heads/{host.head}/calibration", json=result)
    assert r.status_code == 200, r.text


def test_every_verb_is_answered_with_the_rest_status_and_body(host, client):
    c = client("op", "pantilt/lab1/+/reply")
    h = host.head
    r = c.command("lab1", h, "move", {"pan_deg": 5.0, "tilt_deg": -2.0})
    assert r["status"] == 202 and r["body"]["accepted"] is True
    target = r["body"]["target"]["pan"]["steps"]
    host.live.wait_idle(h)
    assert host.worker().state().pan_steps == target and target != 0

    r = c.command("lab1", h, "move", {"pan_steps": 10, "relative": True})
    assert r["status"] == 202 and r["body"]["target"]["pan"]["steps"] == target + 10
    host.live.wait_idle(h)

    r = c.command("lab1", h, "preset", {"action": "save", "name": "door"})
    assert r["status"] == 201 and r["body"]["name"] == "door" and r["body"]["pan"]["steps"] == target + 10
    r = c.command("lab1", h, "home")
    assert r["status"] == 202 and r["body"]["target"]["pan"]["steps"] == 0
    host.live.wait_idle(h)
    r = c.command("lab1", h, "preset", {"name": "door"})
    assert r["status"] == 202 and r["body"]["target"]["pan"]["steps"] == target + 10
    host.live.wait_idle(h)
    assert host.worker().state().pan_steps == target + 10
    r = c.command("lab1", h, "preset", {"action": "delete", "name": "door"})
    assert r["status"] == 200 and r["body"] == {"name": "door", "deleted": True}
    r = c.command("lab1", h, "preset", {"name": "door"})
    assert r["status"] == 404 and r["body"]["error"] == "not_found"

    r = c.command("lab1", h, "velocity", {"pan_deg_s": 5.0, "timeout_s": 0.3})
    assert r["status"] == 202 and r["body"]["accepted"] and r["body"]["pan_steps_s"] > 0
    r = c.command("lab1", h, "halt")
    assert r["status"] == 200 and r["body"] == {"halted": True}
    host.live.wait_idle(h)

    # pointing needs a calibration: first the refusal, then the real thing
    r = c.command("lab1", h, "point", {"world": [0.5, 0.4, 0.0]})
    assert r["status"] == 409 and r["body"]["error"] == "no_calibration"
    upload_truth(host)
    r = c.command("lab1", h, "point", {"world": [0.5, 0.4, 0.0]})
    assert r["status"] == 202 and r["body"]["accepted"] and r["body"]["error_px"] < 1.0, r
    host.live.wait_idle(h)
    r = c.command("lab1", h, "center", {"pixel": [700, 400], "move": False})
    assert r["status"] == 202 and r["body"]["accepted"] and len(r["body"]["world"]) == 3, r


def test_refusals_name_what_is_wrong_and_move_nothing(host, client):
    c = client("op", "pantilt/lab1/+/reply")
    h = host.head
    before = len(host.moves_on_wire())
    cases = [
        ("move", b'{"pan_deg": 5', "invalid_json", 400),
        ("move", b'[1, 2]', "validation", 422),
        ("move", json.dumps({"pan_deg": 5, "pan_steps": 3}).encode(), "validation", 422),
        ("move", json.dumps({"pan_deg": True}).encode(), "validation", 422),
        ("move", json.dumps({"pan_dge": 5}).encode(), "validation", 422),
        ("move", json.dumps({"pan_steps": 10 ** 6}).encode(), "limit", 422),
        ("move", json.dumps({"pan_deg": 1, "expires_at": "soon"}).encode(), "validation", 422),
        ("spin", b"{}", "unknown_verb", 404),
        ("preset", json.dumps({"name": "x", "action": "rename"}).encode(), "validation", 422),
    ]
    for verb, payload, kind, status in cases:
        rid = uuid.uuid4().hex
        body = payload
        if payload.startswith(b"{") and payload.endswith(b"}"):
            body = json.dumps({**json.loads(payload), "request_id": rid}).encode()
            c.publish(f"pantilt/lab1/{h}/cmd/{verb}", body)
            r = c.wait_reply(rid)
        else:   # no request_id to be had from the payload: the MQTT 5 correlation data stands in
            from paho.mqtt.packettypes import PacketTypes

            from pantilt_service.mqtt.client import props
            c.publish(f"pantilt/lab1/{h}/cmd/{verb}", body,
                      properties=props(PacketTypes.PUBLISH, CorrelationData=rid.encode()))
            r = c.wait_reply(rid)
        assert (r["status"], r["body"]["error"]) == (status, kind), (verb, payload, r)
        assert r["body"]["detail"]
    r = c.command("lab1", "nohead", "move", {"pan_deg": 1})
    assert r["status"] == 404 and "ptu1" in r["body"]["detail"]
    time.sleep(0.3)
    assert len(host.moves_on_wire()) == before


def test_response_topic_and_correlation_data_are_honoured(host, client):
    from paho.mqtt.packettypes import PacketTypes

    from pantilt_service.mqtt.client import props
    mine = "pantilt/_reply/lab1/test-client"   # the site's reply area
    c = client("op", mine)
    corr = b"\x00\xffcorr"
    c.publish(f"pantilt/lab1/{host.head}/cmd/move", {"pan_deg": 2.0, "request_id": "rt-1"},
              properties=props(PacketTypes.PUBLISH, ResponseTopic=mine, CorrelationData=corr))
    r = c.wait_reply("rt-1")
    assert r["status"] == 202
    got = [(t, p) for t, _payload, _r, p in c.seen if t == mine]
    assert got and getattr(got[0][1], "CorrelationData", None) == corr


def test_mosquitto_pub_and_sub_drive_a_head(host, broker):
    """A third-party client: Debian's mosquitto_pub / mosquitto_sub, MQTT 3.1.1 and 5."""
    base = ["-h", "127.0.0.1", "-p", str(broker.port), "-u", "op", "-P", PASSWORDS["op"]]
    sub = subprocess.Popen(["mosquitto_sub", *base, "-t", f"pantilt/lab1/{host.head}/reply", "-C", "1", "-W", "10"],
                           stdout=subprocess.PIPE, text=True)
    time.sleep(0.3)
    subprocess.run(["mosquitto_pub", *base, "-q", "1", "-t", f"pantilt/lab1/{host.head}/cmd/move",
                    "-m", json.dumps({"pan_steps": 321, "request_id": "cli-1"})], check=True, timeout=10)
    out, _ = sub.communicate(timeout=15)
    reply = json.loads(out)
    assert reply["request_id"] == "cli-1" and reply["status"] == 202
    host.live.wait_idle(host.head)
    assert host.worker().state().pan_steps == 321
    # the retained state as any client sees it, MQTT 5 this time
    state = subprocess.run(["mosquitto_sub", *base, "-V", "mqttv5", "-t", f"pantilt/lab1/{host.head}/state",
                            "-C", "1", "-W", "5"], capture_output=True, text=True, timeout=10)
    wait_for(lambda: json.loads(subprocess.run(
        ["mosquitto_sub", *base, "-t", f"pantilt/lab1/{host.head}/state", "-C", "1", "-W", "5"],
        capture_output=True, text=True, timeout=10).stdout)["pan"]["steps"] == 321, 5, what="retained state 321")
    assert json.loads(state.stdout)["id"] == host.head


def test_move_and_preset_goto_carry_a_speed_and_pelco_d_says_it_moves_at_its_own(mqtt_serve, client):
    flir, pelco = mqtt_serve("lab1", "flir-ptu"), mqtt_serve("lab2", "pelco-d")
    c = client("op", "pantilt/+/+/reply")
    axes, res = flir.sims[0].sim.engine.axes, 185.1428 / 3600
    r = c.command("lab1", flir.head, "move", {"pan_deg": 4.0, "speed": {"pan_deg_s": 20.0, "tilt_deg_s": 10.0}})
    assert r["status"] == 202 and r["body"]["speed"]["accepted"] is True, r
    assert (axes["pan"].desired_speed, axes["tilt"].desired_speed) == (round(20.0 / res), round(10.0 / res))
    flir.live.wait_idle(flir.head)
    assert c.command("lab1", flir.head, "preset", {"action": "save", "name": "door"})["status"] == 201
    r = c.command("lab1", flir.head, "preset", {"name": "door", "speed": {"pan_deg_s": 30.0}})
    assert r["status"] == 202 and r["body"]["speed"]["pan_steps_s"] == pytest.approx(30.0 / res, abs=0.01), r
    assert axes["pan"].desired_speed == round(30.0 / res)
    flir.live.wait_idle(flir.head)
    # a speed where none belongs, or one that can't be, is refused by name and nothing is sent
    sent = len(flir.moves_on_wire())
    for verb, body in (("preset", {"action": "delete", "name": "door", "speed": {"pan_deg_s": 5.0}}),
                       ("move", {"pan_deg": 1.0, "speed": {"pan_deg_s": -5.0}})):
        r = c.command("lab1", flir.head, verb, body)
        assert r["status"] == 422 and "speed" in r["body"]["detail"], r
    assert len(flir.moves_on_wire()) == sent
    # Pelco-D can't set a position move's speed: the move goes at the unit's own, and the reply says so
    r = c.command("lab2", pelco.head, "move", {"pan_steps": 300, "speed": {"pan_deg_s": 20.0}})
    assert r["status"] == 202 and r["body"]["speed"]["accepted"] is False and r["body"]["speed"]["note"], r
    pelco.live.wait_idle(pelco.head)
    assert pelco.worker().state().pan_steps == 300
