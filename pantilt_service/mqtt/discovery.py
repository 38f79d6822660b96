"""Home Assistant MQTT discovery: each head a device with its position, moving state and buttons.

Per head (device ``pantilt_<site>_<head>``): sensors for pan and tilt in degrees, a binary
sensor for moving, buttons for halt and home, and one button per preset (going to it). They
read the retained state topic and press by publishing to the command topics, so Home Assistant
needs an operator account on the broker. Availability is the site's ``online``/``offline``. A
preset that is gone gets an empty retained config, which removes its button.

A press expires: Home Assistant renders each button's ``command_template`` when it is pressed, with a
``request_id`` (a QoS 1 redelivery of the same press is done once) and an ``expires_at``
``PRESS_EXPIRES_S`` after the press by Home Assistant's clock (it can set no MQTT 5 message expiry;
the margin covers clocks a few seconds apart), so a press that waited for an offline site is refused
when it arrives, never executed. Entity ids come from ``default_entity_id`` (``<domain>.<id>``; HA
2025.10 deprecated ``object_id``) and every config names its ``origin``.
"""

from __future__ import annotations

import hashlib
import json
import re

from .topics import Topics

PRESS_EXPIRES_S = 30


def _origin() -> dict:
    """HA's ``origin``: who published a config (shown in HA's MQTT info, and named in its log messages)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return {"name": "pantilt", "sw_version": version("pantilt")}
    except PackageNotFoundError:
        return {"name": "pantilt"}


ORIGIN = _origin()


def press_template(body: dict | None = None) -> str:
    """A button's ``command_template``: ``body`` plus a request_id and an expires_at made at the press (Jinja)."""
    fields = "".join(f"{json.dumps(k)}: {json.dumps(v)}, " for k, v in (body or {}).items())
    return ("{" + fields + '"request_id": "ha-{{ now().timestamp() }}", '
            f'"expires_at": {{{{ now().timestamp() + {PRESS_EXPIRES_S} }}}}}}')


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", s)


class Discovery:
    def __init__(self, prefix: str, topics: Topics, site: str):
        self.prefix, self.topics, self.site = prefix, topics, site
        self.node = f"pantilt_{_slug(site)}"
        self._published: dict[str, set[str]] = {}   # head -> the config topics it has now

    def _topic(self, component: str, object_id: str) -> str:
        return f"{self.prefix}/{component}/{self.node}/{object_id}/config"

    def messages(self, head: str, view: dict, presets: list[str]) -> list[tuple[str, bytes]]:
        """(topic, retained payload) for every entity of ``head``; empty payloads remove stale ones."""
        site, t = self.site, self.topics
        uid = f"pantilt_{_slug(site)}_{_slug(head)}"
        device = {"identifiers": [uid], "name": f"{view.get('name') or head} ({site})",
                  "manufacturer": "pantilt", "model": view.get("protocol") or "pan-tilt head"}
        common = {"device": device, "availability_topic": t.availability(site),
                  "payload_available": "online", "payload_not_available": "offline"}
        state = t.state(site, head)
        entities: list[tuple[str, str, dict]] = [
            ("sensor", f"{_slug(head)}_pan", {"name": "pan", "state_topic": state, "unit_of_measurement": "°",
                                               "value_template": "{{ value_json.pan.deg }}",
                                               "state_class": "measurement"}),
            ("sensor", f"{_slug(head)}_tilt", {"name": "tilt", "state_topic": state, "unit_of_measurement": "°",
                                                "value_template": "{{ value_json.tilt.deg }}",
                                                "state_class": "measurement"}),
            ("binary_sensor", f"{_slug(head)}_moving", {
                "name": "moving", "state_topic": state, "device_class": "moving",
                "value_template": "{{ 'ON' if value_json.moving else 'OFF' }}"}),
            ("button", f"{_slug(head)}_halt", {"name": "halt", "command_topic": t.cmd(site, head, "halt"),
                                               "command_template": press_template(), "qos": 1, "retain": False}),
            ("button", f"{_slug(head)}_home", {"name": "home", "command_topic": t.cmd(site, head, "home"),
                                               "command_template": press_template(), "qos": 1, "retain": False}),
        ]
        for name in presets:
            tag = hashlib.sha1(name.encode()).hexdigest()[:8]   # names differing only in punctuation stay apart
            entities.append(("button", f"{_slug(head)}_preset_{_slug(name)}_{tag}", {
                "name": f"preset {name}", "command_topic": t.cmd(site, head, "preset"),
                "command_template": press_template({"name": name}), "qos": 1, "retain": False}))
        out, now = [], set()
        for component, object_id, cfg in entities:
            topic = self._topic(component, object_id)
            now.add(topic)
            entity = f"{uid}_{object_id[len(_slug(head)) + 1:]}"
            out.append((topic, json.dumps({**cfg, **common, "unique_id": entity, "origin": ORIGIN,
                                           "default_entity_id": f"{component}.{entity}"}).encode()))
        for gone in sorted(self._published.get(head, set()) - now):
            out.append((gone, b""))
        self._published[head] = now
        return out
