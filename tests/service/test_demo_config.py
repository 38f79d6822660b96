"""``pantilt demo``'s in-memory configuration: the service sees the simulated head as the rig defines it."""

import pytest

from drivers.sim.rig import load_rig
from pantilt_service.commands.demo import RIG_FOR, RIGS, demo_config


@pytest.mark.parametrize("protocol", sorted(RIG_FOR))
def test_demo_head_takes_the_rigs_limits(protocol):
    # a Pelco-D unit can't report its limits: without the rig's, the service took the driver's defaults
    # ([-18000, 17999]) and accepted moves the simulated unit then refused, instead of a 422
    rig = load_rig(RIGS / RIG_FOR[protocol])
    (head,) = demo_config(rig, "socket://127.0.0.1:1", "http://127.0.0.1:2/snapshot.png").heads
    assert head.protocol == protocol
    assert head.limits.pan_steps == tuple(rig.head.pan_limits)
    assert head.limits.tilt_steps == tuple(rig.head.tilt_limits)


def test_demo_pelco_service_refuses_a_move_past_the_rigs_limit(tmp_path):
    from fastapi.testclient import TestClient

    from drivers.sim.simulator import Simulator
    from pantilt_service.app import create_app

    rig = load_rig(RIGS / RIG_FOR["pelco-d"])
    sim = Simulator(rig)
    try:
        host, port = sim.start_tcp("127.0.0.1", 0)
        config = demo_config(rig, f"socket://{host}:{port}", None, database=tmp_path / "d.db")
        # a loopback base URL: without tokens the service answers no other Host (such as "testserver")
        with TestClient(create_app(config), base_url="http://127.0.0.1") as client:
            beyond = rig.head.pan_limits[1] + 100
            r = client.post("/api/v1/heads/pelco1/move", json={"pan_steps": beyond})
            assert r.status_code == 422, r.text
            assert r.json()["limits"] == list(rig.head.pan_limits)
    finally:
        sim.close()
