"""``pantilt demo``'s broker: a Mosquitto of its own on a free loopback port when Mosquitto is installed.

The demo's head then appears on it as site ``demo`` (``pantilt/demo/<head>/...``), and the banner
says how to watch it with mosquitto_sub and put ``pantilt fleet`` in front of it. Without
Mosquitto the demo runs as before and says how to get it.
"""

from __future__ import annotations

import secrets
import tempfile

from ..config import MqttConfig
from .broker import Account, Mosquitto, mosquitto_path

HOW_TO_ENABLE = ("MQTT: off (Mosquitto is not installed); `sudo apt-get install mosquitto mosquitto-clients` "
                 "and the demo also shows its head on a broker of its own")


def start_demo_broker(banner: str = "pantilt demo") -> tuple[Mosquitto, MqttConfig] | None:
    """A running broker and the ``[mqtt]`` of the demo's service; None (and the how-to) without Mosquitto."""
    if mosquitto_path() is None:
        print(f"{banner}: {HOW_TO_ENABLE}", flush=True)
        return None
    pw = {name: secrets.token_urlsafe(12) for name in ("demo", "operator", "viewer")}
    broker = Mosquitto(tempfile.mkdtemp(prefix="pantilt-demo-mqtt-"),
                       [Account("demo", pw["demo"], "service", "demo"), Account("operator", pw["operator"], "operator"),
                        Account("viewer", pw["viewer"], "viewer")]).start()
    port = broker.port
    print(f"{banner}: MQTT broker (Mosquitto) on mqtt://127.0.0.1:{port}, accounts operator / {pw['operator']} "
          f"and viewer / {pw['viewer']}", flush=True)
    print(f"{banner}:   watch: mosquitto_sub -h 127.0.0.1 -p {port} -u viewer -P {pw['viewer']} -t 'pantilt/#' -v",
          flush=True)
    print(f"{banner}:   fleet: PANTILT_MQTT_PASSWORD={pw['operator']} pantilt fleet --mqtt "
          f"mqtt://operator@127.0.0.1:{port} --port 8001", flush=True)
    return broker, MqttConfig(url=broker.url, site="demo", username="demo", password=pw["demo"], keepalive_s=10)
