"""/healthz reports every composed door, so a supervisor sees a door that stopped.

One simulated head, composed as ``pantilt serve`` composes it (``compose.build_core`` and
``compose.serve`` on a thread): REST, MQTT on a real Mosquitto and rotctld on TCP. The tests run in
order on that one composition: all serving; the broker gone (MQTT degraded, still 200); the rotctld
door stopped (503 naming it, while REST still halts the head); REST itself stopped (the process
ends with a failure, for systemd's ``Restart=on-failure``).
"""

from __future__ import annotations

import threading

import httpx
import pytest

from tests.harness import Harness, make_config, wait_for
from tests.mqtt.conftest import accounts, mqtt_config


@pytest.fixture(scope="module")
def composed(tmp_path_factory):
    from pantilt_service import compose
    from pantilt_service.app import rest_door
    from pantilt_service.config import RotctldConfig
    from pantilt_service.edge.http import bind
    from pantilt_service.mqtt.broker import Mosquitto
    from pantilt_service.mqtt.door import MqttDoor
    from pantilt_service.rotctld.door import RotctldDoor
    tmp = tmp_path_factory.mktemp("door_health")
    broker = Mosquitto(tmp / "broker", accounts()).start()
    harness = Harness(tmp)
    stop, outcome, thread = threading.Event(), [], None
    try:
        sim = harness.sim("pelco-d", camera=False)
        config = make_config([sim])
        head = config.heads[0].id
        config.mqtt = mqtt_config(broker, "lab1")
        config.rotctld = RotctldConfig(head=head, port=0)
        core = compose.build_core(config, store_path=harness.db_path())
        rest = rest_door(core, config, bind("127.0.0.1", 0))
        doors = [rest, MqttDoor(core.control, config.mqtt), RotctldDoor(core.control, config.rotctld)]

        def run():
            try:
                outcome.append(compose.serve(core, doors, stop=stop))
            except BaseException as e:   # (the composition's outcome, for the last test)
                outcome.append(e)
        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        wait_for(lambda: all(d.health().get("serving") for d in doors) and doors[1].health()["broker"], 20,
                 what="the doors up")
        wait_for(lambda: core.service.worker(head).state().connected, 15, what="the head connected")
        yield {"url": f"{rest.url}/api/v1/healthz", "base": f"{rest.url}/api/v1", "head": head, "broker": broker,
               "doors": {d.name: d for d in doors}, "thread": thread, "outcome": outcome}
    finally:
        stop.set()
        if thread is not None:
            thread.join(30)
        harness.close()
        broker.stop()


def test_healthz_lists_every_composed_door(composed):
    r = httpx.get(composed["url"], timeout=5)
    body = r.json()
    assert r.status_code == 200, body
    assert set(body["doors"]) == {"rest", "mqtt", "rotctld"}, body
    assert all(d["serving"] for d in body["doors"].values()), body
    assert body["doors"]["mqtt"]["broker"] is True and body["problems"] == [], body
    assert body["ok"] is True and body["database"] == "ok" and body["heads"] == {composed["head"]: True}


def test_a_door_without_its_broker_is_degraded_not_down(composed):
    composed["broker"].stop()
    wait_for(lambda: not composed["doors"]["mqtt"].health()["broker"], 15, what="the broker gone")
    r = httpx.get(composed["url"], timeout=5)
    body = r.json()
    assert r.status_code == 200, body        # REST, rotctld and the heads still serve
    assert body["doors"]["mqtt"]["serving"] is True and body["doors"]["mqtt"]["broker"] is False, body
    assert body["problems"] == ["the mqtt door is degraded: not connected to the broker"], body


def test_a_door_that_stopped_makes_healthz_503_and_the_others_keep_serving(composed):
    composed["doors"]["rotctld"].stop()
    r = httpx.get(composed["url"], timeout=5)
    body = r.json()
    assert r.status_code == 503, body
    assert body["ok"] is False and body["doors"]["rotctld"]["serving"] is False, body
    assert "the rotctld door is not serving" in body["problems"], body
    # the composition goes on: REST still takes a halt for the head
    assert composed["thread"].is_alive()
    r = httpx.post(f"{composed['base']}/heads/{composed['head']}/halt", timeout=5)
    assert r.status_code == 200, r.text


def test_the_process_fails_when_the_door_healthz_is_on_stops(composed):
    composed["doors"]["rest"].stop()
    composed["thread"].join(15)
    assert not composed["thread"].is_alive()
    [outcome] = composed["outcome"]
    assert isinstance(outcome, RuntimeError) and "the rest door stopped serving" in str(outcome), outcome
