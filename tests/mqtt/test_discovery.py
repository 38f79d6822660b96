"""Home Assistant MQTT discovery: a device per head whose buttons, pressed as HA presses them, work."""

from __future__ import annotations

import datetime
import json

import jinja2

from .conftest import wait_for


def press(button) -> str:
    """What Home Assistant publishes when the button is pressed: its command template rendered (Jinja2)."""
    now = lambda: datetime.datetime.now(datetime.timezone.utc)   # noqa: E731 - HA's now()
    return jinja2.Environment().from_string(button["command_template"]).render(now=now)


def configs(c) -> dict[str, dict | None]:
    out = {}
    for topic, payload, _r, _p in list(c.seen):
        if topic.startswith("homeassistant/") and topic.endswith("/config"):
            out[topic] = json.loads(payload) if payload else None
    return out


def test_each_head_is_a_device_with_sensors_and_buttons_that_work(mqtt_serve, client):
    host = mqtt_serve("lab1", discovery_prefix="homeassistant")
    ha = client("op", "homeassistant/#", "pantilt/lab1/+/reply", "pantilt/lab1/+/state")
    wait_for(lambda: len([v for v in configs(ha).values() if v]) >= 5, 5, what="discovery configs")
    cfg = {t.split("/")[1] + "/" + t.split("/")[3]: v for t, v in configs(ha).items() if v}
    assert set(cfg) >= {"sensor/ptu1_pan", "sensor/ptu1_tilt", "binary_sensor/ptu1_moving", "button/ptu1_halt",
                        "button/ptu1_home"}
    pan = cfg["sensor/ptu1_pan"]
    assert pan["state_topic"] == "pantilt/lab1/ptu1/state" and pan["availability_topic"] == "pantilt/lab1/availability"
    assert pan["device"]["identifiers"] == ["pantilt_lab1_ptu1"] and pan["unique_id"] == "pantilt_lab1_ptu1_pan"
    assert len({v["unique_id"] for v in cfg.values()}) == len(cfg)

    # the value template reads what the state topic carries (HA renders it with Jinja: the same lookups)
    state = json.loads(ha.retained("pantilt/lab1/ptu1/state"))
    assert pan["value_template"] == "{{ value_json.pan.deg }}" and isinstance(state["pan"]["deg"], float)

    # a preset saved becomes a button; pressing it (HA renders its command template) goes there
    r = ha.command("lab1", "ptu1", "move", {"pan_steps": 150})
    host.live.wait_idle("ptu1")
    assert ha.command("lab1", "ptu1", "preset", {"action": "save", "name": "gate 2"})["status"] == 201
    wait_for(lambda: any(t.startswith("homeassistant/button/pantilt_lab1/ptu1_preset_gate_2") and v
                         for t, v in configs(ha).items()), 5, what="a preset button")
    topic, button = next((t, v) for t, v in configs(ha).items() if "ptu1_preset_gate_2" in t and v)
    assert ha.command("lab1", "ptu1", "home")["status"] == 202
    host.live.wait_idle("ptu1")
    ha.publish(button["command_topic"], press(button))
    wait_for(lambda: host.worker().state().pan_steps == 150, 10, what="the preset button moved the head")
    halt = cfg["button/ptu1_halt"]
    ha.publish(halt["command_topic"], press(halt))
    wait_for(lambda: any(json.loads(p).get("body") == {"halted": True} for t, p, _r, _p in list(ha.seen)
                         if t.endswith("/reply")), 5, what="the halt button's reply")
    # deleted: its button is removed (an empty retained config)
    assert ha.command("lab1", "ptu1", "preset", {"action": "delete", "name": "gate 2"})["status"] == 200
    wait_for(lambda: configs(ha).get(topic, 1) is None, 5, what="the preset button removed")
    assert r["status"] == 202
