"""Issue 20's MQTT holes, each against a real Mosquitto: one broker and one site for the module.

Retained commands, request ids through a restart, response topics outside the site's reply area,
oversized payloads measured at the door, an expiry interval instead of a shared clock, and the
fleet taking replies only from the site it asked.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
import uuid

import pytest
from paho.mqtt.packettypes import PacketTypes

from pantilt_service.mqtt.client import MqttLink, props
from tests.service.conftest import Live, SimPool, make_config

from .conftest import PASSWORDS, Client, accounts, mqtt_config, wait_for
from .test_deploy_mqtt import PASSWORDS as DEPLOY_PASSWORDS
from .test_deploy_mqtt import deployed_broker  # noqa: F401 - the fixture: Mosquitto on deploy/mosquitto/
from .test_safety import SlowFirst


class Site:
    """One ``pantilt serve`` (site lab1) on a simulated FLIR PTU that can be restarted on the same database."""

    def __init__(self, broker, db):
        self.broker, self.db = broker, db
        self.pool = SimPool()
        self.sims = [self.pool("flir-ptu", camera=False)]
        self.config = make_config(self.sims)
        self.config.mqtt = mqtt_config(broker, "lab1")
        self.live = None
        self.start()

    def start(self):
        from pantilt_service.app import create_app
        from pantilt_service.mqtt.adapter import attach
        app = create_app(self.config, store_path=self.db)
        self.adapter = attach(app, self.config.mqtt)   # the site's own client id, as `pantilt serve` has it
        self.live = Live(app)
        self.live.wait_connected(self.head)
        assert self.adapter.link.wait_connected(10), self.adapter.link.last_error

    def stop(self):
        self.live.stop()

    @property
    def head(self):
        return self.config.heads[0].id

    def pan(self) -> int:
        return self.live.service.worker(self.head).state().pan_steps

    def moves_on_wire(self) -> list[str]:
        """The FLIR position moves sent (``PP<n>``, ``TP<n>``; a bare ``PP`` is a query)."""
        return [f["text"] for f in self.live.service.worker(self.head).frames(1000)
                if f["dir"] == "tx" and f["text"][:2] in ("PP", "TP") and f["text"][2:3] in tuple("-0123456789")]


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    from pantilt_service.mqtt.broker import Mosquitto
    b = Mosquitto(tmp_path_factory.mktemp("broker"), accounts()).start()
    yield b
    b.stop()


@pytest.fixture(scope="module")
def site(broker, tmp_path_factory):
    s = Site(broker, tmp_path_factory.mktemp("site") / "lab1.db")
    yield s
    s.stop()
    s.pool.close()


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


@pytest.fixture
def slow_lane(site):
    """The site's next command takes ``delay`` s in its lane (what a slow solve does); undone after the test."""
    real = site.adapter.control

    def slow(delay):
        site.adapter.control = SlowFirst(real, delay)
        return site.adapter.control
    yield slow
    site.adapter.control = real


def cmd_topic(site, verb="move"):
    return f"pantilt/lab1/{site.head}/cmd/{verb}"


# -- retained commands, request ids, the site's client id ------------------------------------------------

def test_a_retained_command_is_refused_cleared_and_never_executed(site, client):
    c = client("op", "pantilt/lab1/+/reply")
    before = len(site.moves_on_wire())
    c.publish(cmd_topic(site), {"pan_steps": 333, "request_id": "kept-1"}, retain=True)
    r = c.wait_reply("kept-1")
    assert r["status"] == 400 and r["body"]["error"] == "refused" and "retained" in r["body"]["detail"], r
    # cleared: a client subscribing now gets no retained command (the broker sends retained ones at SUBACK)
    late = client("viewer", f"pantilt/lab1/{site.head}/cmd/#")
    time.sleep(0.3)
    assert not [m for m in late.seen if m[1]], late.seen
    assert len(site.moves_on_wire()) == before and site.pan() != 333


def test_request_ids_and_the_client_id_outlive_a_restart_and_a_retained_command_waiting_for_it(site, client):
    c = client("op", "pantilt/lab1/+/reply")
    r = c.command("lab1", site.head, "move", {"pan_steps": 140, "request_id": "once-1"})
    assert r["status"] == 202, r
    site.live.wait_idle(site.head)
    first_id = site.adapter.link.client_id
    assert first_id.startswith("pantilt-lab1-") and len(first_id) >= len("pantilt-lab1-") + 32   # not guessable

    site.stop()
    c.publish(cmd_topic(site), {"pan_steps": 444, "request_id": "kept-2"}, retain=True)   # waits for the next life
    site.start()
    assert site.adapter.link.client_id == first_id   # the same session, kept on disk
    r = c.wait_reply("kept-2")
    assert r["status"] == 400 and r["body"]["error"] == "refused", r

    again = client("op", "pantilt/lab1/+/reply")   # a client of its own: the first reply is not its answer
    r = again.command("lab1", site.head, "move", {"pan_steps": -260, "request_id": "once-1"})
    assert r["status"] == 409 and r["body"]["error"] == "duplicate", r
    time.sleep(0.3)
    assert site.pan() == 140 and not any("-260" in m or "444" in m for m in site.moves_on_wire())


# -- response topics --------------------------------------------------------------------------------------

@pytest.mark.parametrize("elsewhere", ["pantilt/lab1/availability", "pantilt/lab1/ptu1/state",
                                       "homeassistant/sensor/pantilt_lab1/ptu1_pan/config", "pantilt/_reply/lab2/x"])
def test_a_response_topic_outside_the_sites_reply_area_is_refused_and_never_published_into(site, client, elsewhere):
    c = client("op", "pantilt/lab1/+/reply", elsewhere)
    rid = f"rt-{uuid.uuid4().hex[:6]}"
    before = len(site.moves_on_wire())
    c.publish(cmd_topic(site), {"pan_steps": 90, "request_id": rid},
              properties=props(PacketTypes.PUBLISH, ResponseTopic=elsewhere, CorrelationData=rid.encode()))
    r = c.wait_reply(rid)
    assert r["status"] == 422 and r["body"]["error"] == "validation" and "pantilt/_reply/lab1/" in r["body"]["detail"]
    time.sleep(0.3)
    assert not [m for m in c.seen if m[0] == elsewhere and b"request_id" in m[1]]
    assert len(site.moves_on_wire()) == before


# -- oversized payloads -----------------------------------------------------------------------------------

def test_an_oversized_payload_is_answered_at_the_door_not_after_the_lane(site, client, slow_lane):
    from pantilt_service.mqtt.wire import MAX_PAYLOAD
    c = client("op", "pantilt/lab1/+/reply")
    slow = slow_lane(2.0)
    c.publish(cmd_topic(site), {"pan_steps": 0, "request_id": "slow-big"})
    wait_for(slow.first.is_set, 5, what="the slow command started")
    big = json.dumps({"pan_steps": 10, "pad": "x" * (MAX_PAYLOAD + 10)})
    c.publish(cmd_topic(site), big, properties=props(PacketTypes.PUBLISH, CorrelationData=b"big-1"))
    r = c.wait_reply("big-1")
    assert r["status"] == 413 and r["body"]["error"] == "too_large", r
    assert not c.replies_to("slow-big"), "the oversized payload was answered after the lane's command: it waited there"
    assert c.wait_reply("slow-big")["status"] == 202


# -- expiry without a shared clock ------------------------------------------------------------------------

def test_an_expiry_interval_wins_over_an_expires_at_from_a_clock_that_runs_behind(site, client):
    """A host whose clock runs 10 s ahead of the sender's sees the sender's expires_at as past."""
    c = client("op", "pantilt/lab1/+/reply")
    skewed = time.time() - 9.0   # the sender's "now + 1 s" on the host's clock
    r = c.command("lab1", site.head, "move", {"pan_steps": 175, "expires_at": skewed},
                  properties=props(PacketTypes.PUBLISH, MessageExpiryInterval=5))
    assert r["status"] == 202, r
    site.live.wait_idle(site.head)
    assert site.pan() == 175


# -- the fleet: replies only from the site asked ----------------------------------------------------------

@pytest.fixture(scope="module")
def fleet(broker, site):
    from pantilt_service.fleet.directory import FleetDirectory
    d = FleetDirectory(broker.url, username="op", password=PASSWORDS["op"]).start()
    assert d.link.wait_connected(10)
    wait_for(lambda: f"lab1:{site.head}" in d.ids() and d.sites().get("lab1") == "online", 10,
             what="lab1 at the fleet")
    yield d
    d.stop()


class Forger:
    """Another site's service account answering every command to lab1 first, wherever it can publish."""

    def __init__(self, broker, user="lab2", reply=None):
        self.reply = reply or (lambda rid: {"request_id": rid, "status": 200, "body": {"forged": True}})
        self.link = MqttLink(broker.url, username=user, password=PASSWORDS[user], client_id=f"forger-{user}")
        self.link.subscribe("pantilt/lab1/+/cmd/+", self._on_command)
        self.seen: list = []
        self.link.start()
        assert self.link.wait_connected(10)
        time.sleep(0.1)

    def _on_command(self, msg):
        p = msg.properties
        self.seen.append((bytes(msg.payload), p))
        rid = json.loads(msg.payload)["request_id"]
        topic = getattr(p, "ResponseTopic", None)
        pr = props(PacketTypes.PUBLISH, CorrelationData=getattr(p, "CorrelationData", None))
        payload = json.dumps(self.reply(rid))
        targets = {topic, f"pantilt/_reply/lab2/{topic.rsplit('/', 1)[-1]}"} if topic else set()
        for t in targets:
            self.link.publish(t, payload, qos=1, properties=pr)

    def stop(self):
        self.link.stop()


def test_the_fleet_takes_a_reply_only_from_the_site_it_asked(broker, site, fleet, slow_lane):
    forger = Forger(broker, "lab2")
    try:
        slow_lane(1.0)   # the real answer comes a second late: a forged one would be first
        status, body = asyncio.run(fleet.command(f"lab1:{site.head}", "move", {"pan_steps": 60}, who="tester"))
        assert status == 202 and body.get("forged") is None and body["target"]["pan"]["steps"] == 60, body
        payload, p = forger.seen[-1]
        # what the fleet sent: an expiry interval and no absolute expires_at (no clock shared between hosts)
        assert getattr(p, "MessageExpiryInterval", None) and "expires_at" not in json.loads(payload)
        assert p.ResponseTopic.startswith("pantilt/_reply/lab1/")
    finally:
        forger.stop()
    site.live.wait_idle(site.head)


def test_a_malformed_status_is_a_clear_protocol_error(broker, fleet):
    """A site (lab3's own account, answering in its own reply area) whose reply's status is not a number."""
    from pantilt_service.core.errors import ProtocolError
    link = MqttLink(broker.url, username="lab3", password=PASSWORDS["lab3"], client_id="odd-lab3")
    got = threading.Event()

    def answer(msg):
        p = msg.properties
        link.publish(p.ResponseTopic, json.dumps({"request_id": json.loads(msg.payload)["request_id"],
                                                  "status": "fine", "body": {}}), qos=1,
                     properties=props(PacketTypes.PUBLISH, CorrelationData=p.CorrelationData))
        got.set()
    link.subscribe("pantilt/lab3/+/cmd/+", answer)
    link.start()
    try:
        assert link.wait_connected(10)
        link.publish("pantilt/lab3/availability", "online", qos=1, retain=True)
        link.publish("pantilt/lab3/odd/state", json.dumps({"id": "odd", "connected": True}), qos=1, retain=True)
        wait_for(lambda: "lab3:odd" in fleet.ids() and fleet.sites().get("lab3") == "online", 5, what="lab3 listed")
        with pytest.raises(ProtocolError, match="'fine' is not an HTTP status"):
            asyncio.run(fleet.command("lab3:odd", "home", None, timeout=5))
        assert got.is_set()
    finally:
        link.publish("pantilt/lab3/odd/state", b"", qos=1, retain=True)
        link.publish("pantilt/lab3/availability", b"", qos=1, retain=True)
        link.stop()


# -- the shipped broker configuration (deploy/mosquitto/) -----------------------------------------------

def test_with_the_shipped_config_a_viewer_cant_take_a_sites_session_nor_send_it_a_huge_payload(deployed_broker):
    plain, _tls, _d = deployed_broker
    url = f"mqtt://127.0.0.1:{plain}"
    dropped, commands = threading.Event(), []
    site = MqttLink(url, username="lab1", password=DEPLOY_PASSWORDS["lab1"], client_id="pantilt-lab1")
    site.on_disconnect(dropped.set)
    site.subscribe("pantilt/lab1/+/cmd/+", lambda m: commands.append(bytes(m.payload)))
    site.start()
    intruder = MqttLink(url, username="viewer", password=DEPLOY_PASSWORDS["viewer"], client_id="pantilt-lab1")
    operator = MqttLink(url, username="fleet", password=DEPLOY_PASSWORDS["fleet"])
    try:
        assert site.wait_connected(10), site.last_error
        time.sleep(0.1)   # SUBACK
        intruder.start()
        assert intruder.wait_connected(10), intruder.last_error   # it may connect: as itself, not as the site
        operator.start()
        assert operator.wait_connected(10)
        assert not dropped.wait(1.0), "the site's connection was taken over"
        operator.publish("pantilt/lab1/ptu1/cmd/halt", '{"request_id": "h1"}', qos=1)
        wait_for(lambda: any(b"h1" in c for c in commands), 5, what="the halt at the site")
        # a payload over message_size_limit is not taken: the site never has to read it
        operator.publish("pantilt/lab1/ptu1/cmd/move", b'{"request_id": "huge",' + b" " * 300_000 + b"}", qos=0)
        operator.publish("pantilt/lab1/ptu1/cmd/home", '{"request_id": "after"}', qos=1)
        wait_for(lambda: any(b"after" in c for c in commands), 5, what="the command after the huge one")
        assert not any(b"huge" in c for c in commands) and site.connected and not dropped.is_set()
    finally:
        for link in (operator, intruder, site):
            link.stop()
