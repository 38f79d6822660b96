"""An MQTT halt (``pantilt/<site>/<head>/cmd/halt``, through a real Mosquitto) ends a calibration run while the
head rests at a station, as a REST halt does (tests/service/test_halt_runs.py)."""

from __future__ import annotations

import time
import uuid

from tests.mqtt.conftest import Client, mqtt_config
from tests.service.conftest import Live, Sim, make_config
from tests.service.test_halt_runs import (FAST_HEAD, HEAD, RANGES, after_first_station, assert_halted,
                                          assert_nothing_moves_after, finished)
from tests.small_rigs import small_rig_table


def test_an_mqtt_halt_ends_a_run_resting_at_a_station(broker, tmp_path):
    from drivers.sim.rig import rig_from_mapping
    from drivers.sim.simulator import Simulator
    from pantilt_service.app import create_app
    from pantilt_service.mqtt.adapter import attach
    table = small_rig_table()
    table["head"].update(FAST_HEAD)
    sim = Simulator(rig_from_mapping(table))
    h, p = sim.start_tcp("127.0.0.1", 0)
    ch, cp = sim.start_camera("127.0.0.1", 0)
    rig = Sim(sim, f"socket://{h}:{p}", f"http://{ch}:{cp}/snapshot.png", sim.rig)
    config = make_config([rig])
    config.mqtt = mqtt_config(broker, "lab1")
    app = create_app(config, store_path=tmp_path / "lab1.db")
    adapter = attach(app, config.mqtt, client_id=f"pantilt-lab1-{uuid.uuid4().hex[:6]}")
    live = Live(app)
    op = Client(broker, "op")
    events: list[dict] = []
    try:
        live.wait_connected(HEAD)
        assert adapter.link.wait_connected(10), adapter.link.last_error
        op.start("pantilt/lab1/#")
        live.service.bus.listen(events.append)
        rid = live.client.post(f"/heads/{HEAD}/calibrations", json=RANGES).json()["id"]
        after_first_station(events, rid, "move_completed")
        t = time.time()
        reply = op.command("lab1", HEAD, "halt", {})
        assert reply["status"] == 200, reply
        run = finished(live.client, rid, timeout=3.0)
        assert_halted(run)
        assert "mqtt" in run["error"], run["error"]
        assert_nothing_moves_after(live, rig, t)
    finally:
        op.close()
        live.stop()
        sim.close()
