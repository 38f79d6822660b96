"""The MQTT door as the composition root sees it (``edge.door.Door``): the adapter over the core.

Its edge is the broker's: accounts, ACLs and client ids are checked there (``deploy/mosquitto/``),
not by an HTTP listener, so this wrapper only starts, stops and reports the adapter.
"""

from __future__ import annotations

from ..config import MqttConfig
from .adapter import MqttAdapter


class MqttDoor:
    name = "mqtt"

    def __init__(self, control, cfg: MqttConfig, **kw):
        self.cfg = cfg
        self.adapter = MqttAdapter(cfg, control, **kw)
        self._started = False

    def start(self) -> "MqttDoor":
        self.adapter.start()
        self._started = True
        return self

    def stop(self) -> None:
        self._started = False
        self.adapter.stop()

    def banner(self) -> str:
        m = self.cfg
        return (f"MQTT {m.url} as site {m.site!r} ({m.topic_prefix}/{m.site}/...)"
                + (f", Home Assistant discovery under {m.discovery_prefix}/" if m.discovery_prefix else ""))

    def health(self) -> dict:
        # a broker that went away is no reason to stop the process: paho reconnects, REST carries on;
        # /healthz says the door is degraded meanwhile
        connected = self.adapter.link.connected
        return {"door": self.name, "serving": self._started, "broker": connected, "url": self.cfg.url,
                **({} if connected else {"degraded": "not connected to the broker"})}
