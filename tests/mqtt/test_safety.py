"""Late, doubled and unauthorised commands never move a head; a halt overtakes everything queued."""

from __future__ import annotations

import json
import threading
import time

import pytest
from paho.mqtt.packettypes import PacketTypes

from pantilt_service.mqtt.client import props

from .conftest import wait_for


@pytest.fixture
def host(mqtt_serve):
    return mqtt_serve("lab1", "flir-ptu")


def test_an_expired_command_is_refused_and_never_reaches_the_wire(host, client):
    c = client("op", "pantilt/lab1/+/reply")
    before = host.moves_on_wire()
    r = c.command("lab1", host.head, "move", {"pan_steps": 300, "expires_at": time.time() - 0.5})
    assert r["status"] == 409 and r["body"]["error"] == "expired", r
    time.sleep(0.5)
    assert host.moves_on_wire() == before and host.worker().state().pan_steps == 0


def test_a_redelivered_command_runs_once(host, client):
    """QoS 1 redelivery is the same message again: the core refuses its request_id the second time."""
    c = client("op", "pantilt/lab1/+/reply")
    before = len(host.moves_on_wire())
    msg = json.dumps({"pan_steps": 40, "relative": True, "request_id": "once-1"})
    for _ in range(3):
        c.publish(f"pantilt/lab1/{host.head}/cmd/move", msg)
    wait_for(lambda: len(c.replies_to("once-1")) == 3, 10, what="three replies")
    statuses = sorted(r["status"] for r in c.replies_to("once-1"))
    assert statuses == [202, 409, 409], c.replies_to("once-1")
    assert {r["body"].get("error") for r in c.replies_to("once-1") if r["status"] == 409} == {"duplicate"}
    host.live.wait_idle(host.head)
    assert len(host.moves_on_wire()) == before + 1
    assert host.worker().state().pan_steps == 40   # not 80 or 120


class SlowFirst:
    """The core, but its first command takes ``delay`` s before it starts (a slow solve, a busy port)."""

    def __init__(self, control, delay):
        self.control, self.delay, self.first = control, delay, threading.Event()

    def __getattr__(self, name):
        return getattr(self.control, name)

    def execute_sync(self, *a, **kw):
        if not self.first.is_set():
            self.first.set()
            time.sleep(self.delay)
        return self.control.execute_sync(*a, **kw)


def test_message_expiry_counts_while_a_command_waits_in_its_lane(host, client):
    c = client("op", "pantilt/lab1/+/reply")
    host.adapter.control = SlowFirst(host.adapter.control, 1.6)
    c.publish(f"pantilt/lab1/{host.head}/cmd/move", {"pan_steps": 0, "request_id": "slow"})
    wait_for(host.adapter.control.first.is_set, 5, what="the slow command started")
    c.publish(f"pantilt/lab1/{host.head}/cmd/move", {"pan_steps": 250, "request_id": "late"},
              properties=props(PacketTypes.PUBLISH, MessageExpiryInterval=1))
    r = c.wait_reply("late", 10)
    assert r["status"] == 409 and r["body"]["error"] == "expired", r
    assert c.wait_reply("slow")["status"] == 202
    time.sleep(0.3)
    assert not any("250" in m for m in host.moves_on_wire())


def test_halt_is_answered_at_once_and_voids_what_waits_behind_a_slow_command(host, client):
    c = client("op", "pantilt/lab1/+/reply")
    host.adapter.control = SlowFirst(host.adapter.control, 2.0)
    c.publish(f"pantilt/lab1/{host.head}/cmd/move", {"pan_steps": 0, "request_id": "slow"})
    wait_for(host.adapter.control.first.is_set, 5, what="the slow command started")
    c.publish(f"pantilt/lab1/{host.head}/cmd/move", {"pan_steps": -480, "request_id": "queued"})
    time.sleep(0.1)
    t0 = time.monotonic()
    r = c.command("lab1", host.head, "halt", {"request_id": "stop"})
    took = time.monotonic() - t0
    assert r["status"] == 200 and r["body"] == {"halted": True}
    assert took < 0.5, f"the halt took {took:.2f} s: it waited behind the lane"
    q = c.wait_reply("queued", 10)
    assert q["status"] == 409 and q["body"]["error"] == "superseded", q
    c.wait_reply("slow", 10)
    time.sleep(0.3)
    assert not any("-480" in m for m in host.moves_on_wire())


def test_acls_refuse_a_viewers_command_and_other_sites_writes(host, client, broker):
    got = {}

    def acked(user, topic, payload):
        c = client(user)
        done = threading.Event()

        def on_publish(_c, _u, mid, reason_code, _p):
            got[(user, topic)] = reason_code
            done.set()
        c.link.client.on_publish = on_publish
        c.publish(topic, payload)
        assert done.wait(5)
        return got[(user, topic)]

    watcher = client("op", "pantilt/lab1/+/reply")
    cmd = f"pantilt/lab1/{host.head}/cmd/move"
    body = json.dumps({"pan_steps": 200, "request_id": "acl"})
    assert acked("viewer", cmd, body).value == 135            # Not authorized
    assert acked("lab2", cmd, body).value == 135              # another site's service
    assert acked("op", f"pantilt/lab1/{host.head}/state", "{}").value == 135   # no spoofed state
    assert acked("viewer", "pantilt/lab1/availability", "online").value == 135
    time.sleep(0.5)
    assert not watcher.replies_to("acl") and host.worker().state().pan_steps == 0
    assert host.moves_on_wire() == []
    # the viewer still reads everything
    v = client("viewer", f"pantilt/lab1/{host.head}/state")
    assert json.loads(v.retained(f"pantilt/lab1/{host.head}/state"))["id"] == host.head


def test_a_halt_while_the_service_stops_still_halts(host, client):
    """The adapter stops before the heads do; a halt in that moment is done, other commands are refused."""
    c = client("op", "pantilt/lab1/+/reply")
    host.adapter._running = False   # the state stop() puts it in before it disconnects
    r = c.command("lab1", host.head, "move", {"pan_steps": 200})
    assert r["status"] == 503 and r["body"]["error"] == "unavailable"
    assert c.command("lab1", host.head, "halt")["status"] == 200
    r = c.command("lab1", "nohead", "halt", {"request_id": "h-unknown"})
    assert r["status"] == 404 and r["request_id"] == "h-unknown"
    host.adapter._running = True
    assert host.moves_on_wire() == []
