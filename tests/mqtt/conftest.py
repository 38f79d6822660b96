"""MQTT fixtures: a real Mosquitto on a free loopback port, services on simulated heads, an MQTT 5 client.

- ``broker``: Mosquitto with a generated configuration: service accounts for sites lab1..lab3,
  an operator ``op`` and a viewer ``viewer`` (ACLs: only operators publish commands).
- ``mqtt_serve(site="lab1", protocol="flir-ptu", n=1, **mqtt) -> Host``: simulated heads, the
  real app under uvicorn with a real SQLite file, and its MQTT adapter, connected.
- ``client(user="op") -> Client``: paho (MQTT 5) with ``command(site, head, verb, body) -> reply``.
"""

from __future__ import annotations

import json
import threading
import time
import uuid

import pytest

from tests.harness import Harness, Live, SimPool, wait_for  # noqa: F401 (wait_for: re-exported)

PASSWORDS = {"lab1": "lab1-secret-0123", "lab2": "lab2-secret-0123", "lab3": "lab3-secret-0123",
             "op": "operator-secret-0123", "viewer": "viewer-secret-0123"}


def accounts():
    from pantilt_service.mqtt.broker import Account
    return [Account(s, PASSWORDS[s], "service", s) for s in ("lab1", "lab2", "lab3")] + \
        [Account("op", PASSWORDS["op"], "operator"), Account("viewer", PASSWORDS["viewer"], "viewer")]


@pytest.fixture
def sim_factory():
    pool = SimPool()
    yield pool
    pool.close()


@pytest.fixture
def broker(tmp_path):
    from pantilt_service.mqtt.broker import Mosquitto
    b = Mosquitto(tmp_path / "broker", accounts()).start()
    yield b
    b.stop()


def mqtt_config(broker, site="lab1", **kw):
    from pantilt_service.config import MqttConfig
    return MqttConfig(url=broker.url, site=site, username=site, password=PASSWORDS[site],
                      keepalive_s=kw.pop("keepalive_s", 5), **kw)


class Host:
    """One ``pantilt serve`` in this process: its simulators, the app, the adapter."""

    def __init__(self, live: Live, sims, adapter, heads: list[str]):
        self.live, self.sims, self.adapter, self.heads = live, sims, adapter, heads

    @property
    def head(self) -> str:
        return self.heads[0]

    def worker(self, head=None):
        return self.live.service.worker(head or self.head)

    def moves_on_wire(self, head=None) -> list[str]:
        """The position-move frames the service sent this head (FLIR PP/TP, Pelco-D 0x4b/0x4d)."""
        out = []
        for f in self.worker(head).frames(1000):
            if f["dir"] != "tx":
                continue
            text, hx = f["text"], f["hex"].split()
            if text[:2] in ("PP", "TP", "PO", "TO") and len(text) > 2 and (text[2].isdigit() or text[2] == "-"):
                out.append(text)
            elif len(hx) == 7 and hx[0] == "ff" and hx[3] in ("4b", "4d"):
                out.append(f["hex"])
        return out


@pytest.fixture
def mqtt_serve(broker, tmp_path):
    h = Harness(tmp_path)

    def serve(site="lab1", protocol="flir-ptu", n=1, **mqtt) -> Host:
        stack = h.stack([protocol] * n, camera=False, mqtt=mqtt_config(broker, site, **mqtt),
                        mqtt_client_id=f"pantilt-{site}-{uuid.uuid4().hex[:6]}", db=tmp_path / f"{site}.db")
        return Host(stack.live, stack.sims, stack.adapter, stack.heads)
    yield serve
    h.close()


class Client:
    """An MQTT 5 client with a list of every message it got and request/reply helpers."""

    def __init__(self, broker, user="op", client_id=None, **link):
        from pantilt_service.mqtt.client import MqttLink
        self.link = MqttLink(f"mqtt://127.0.0.1:{broker.port}", username=user, password=PASSWORDS.get(user, user),
                             client_id=client_id or f"test-{user}-{uuid.uuid4().hex[:6]}", keepalive=5, **link)
        self.seen: list = []
        self.arrivals: list = []     # (topic, payload, retained, time.monotonic())
        self._lock = threading.Lock()
        self._replies: dict[str, dict] = {}
        self._cv = threading.Condition()

    def start(self, *topics):
        for t in topics:
            self.link.subscribe(t, self._got, qos=1)
        self.link.start()
        assert self.link.wait_connected(10), self.link.last_error
        time.sleep(0.1)   # SUBACK
        return self

    def subscribe(self, topic):
        self.link.subscribe(topic, self._got, qos=1)
        time.sleep(0.1)

    def _got(self, msg):
        with self._lock:
            self.seen.append((msg.topic, bytes(msg.payload), msg.retain, msg.properties))
            self.arrivals.append((msg.topic, bytes(msg.payload), msg.retain, time.monotonic()))
        if msg.topic.endswith("/reply") or "/_reply/" in msg.topic:
            try:
                r = json.loads(msg.payload)
            except ValueError:
                return
            with self._cv:
                self._replies.setdefault(str(r.get("request_id")), r)
                self._replies.setdefault(f"{msg.topic}#{r.get('request_id')}#{len(self._replies)}", r)
                self._cv.notify_all()

    def publish(self, topic, payload, qos=1, **kw):
        info = self.link.publish(topic, payload if isinstance(payload, (bytes, str)) else json.dumps(payload),
                                 qos=qos, **kw)
        return info

    def wait_reply(self, request_id, timeout=10.0) -> dict:
        end = time.monotonic() + timeout
        with self._cv:
            while str(request_id) not in self._replies:
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no reply to {request_id!r} within {timeout} s")
                self._cv.wait(left)
            return self._replies[str(request_id)]

    def replies_to(self, request_id) -> list[dict]:
        with self._cv:
            return [r for k, r in self._replies.items() if "#" in k and str(r.get("request_id")) == str(request_id)]

    def command(self, site, head, verb, body=None, timeout=10.0, **kw) -> dict:
        body = dict(body or {})
        body.setdefault("request_id", uuid.uuid4().hex)
        self.publish(f"pantilt/{site}/{head}/cmd/{verb}", body, **kw)
        return self.wait_reply(body["request_id"], timeout)

    def retained(self, topic, timeout=5.0, where=lambda payload: True):
        """The newest message on ``topic`` satisfying ``where`` (waiting for it)."""
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                for t, payload, _r, _p in reversed(self.seen):
                    if t == topic and where(payload):
                        return payload
            if time.monotonic() > end:
                raise AssertionError(f"nothing on {topic} within {timeout} s")
            time.sleep(0.02)

    def close(self):
        self.link.stop()


@pytest.fixture
def client(broker):
    made = []

    def make(user="op", *topics, **kw) -> Client:
        c = Client(broker, user, **kw).start(*topics)
        made.append(c)
        return c
    yield make
    for c in made:
        c.close()
