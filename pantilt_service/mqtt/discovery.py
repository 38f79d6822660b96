"""Home Assistant MQTT discovery: each head a device with its position, moving state and buttons.

Per head (device ``pantilt_<site>_<head>``): sensors for pan and tilt in degrees, a binary
sensor for moving, buttons for halt and home, and one button per preset (going to it). They
read the retained state topic and press by publishing to the command topics, so Home Assistant
needs an operator account on the broker. Availability is the site's ``online``/``offline``. A
preset that is gone gets an empty retained config, which removes its button.
"""

from __future__ import annotations

import hashlib
import json
import re

from .topics import Topics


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
                                               "payload_press": "{}"}),
            ("button", f"{_slug(head)}_home", {"name": "home", "command_topic": t.cmd(site, head, "home"),
                                               "payload_press": "{}"}),
        ]
        for name in presets:
            tag = hashlib.sha1(name.encode()).hexdigest()[:8]   # names differing only in punctuation stay apart
            entities.append(("button", f"{_slug(head)}_preset_{_slug(name)}_{tag}", {
                "name": f"preset {name}", "command_topic": t.cmd(site, head, "preset"),
                "payload_press": json.dumps({"name": name})}))
        out, now = [], set()
        for component, object_id, cfg in entities:
            topic = self._topic(component, object_id)
            now.add(topic)
            out.append((topic, json.dumps({**cfg, **common, "unique_id": f"{uid}_{object_id[len(_slug(head)) + 1:]}",
                                           "object_id": f"{uid}_{object_id[len(_slug(head)) + 1:]}"}).encode()))
        for gone in sorted(self._published.get(head, set()) - now):
            out.append((gone, b""))
        self._published[head] = now
        return out
