"""ViscaUnit against the simulated camera: what the contract suite doesn't reach.

VISCA over IP on a bad link (every move executed exactly once), the camera losing our
sequence session, both sockets busy (a move and a halt still go through), signed
positions at the limits, and the configuration's options. One simulator per module.
"""

import time

import pytest

from drivers.errors import CommandTimeout, ConfigError, LimitError, ProtocolError
from drivers.registry import open_unit, unit_options
from drivers.sim.simulator import Simulator
from tests.drivers.conftest import build_rig

LIMITS = {"pan": (-2267, 2267), "tilt": (-400, 1200)}


@pytest.fixture(scope="module")
def sim():
    # a bad network: a tenth of the datagrams lost, a tenth duplicated, a tenth overtaken, each way
    rig = build_rig("visca", faults={"datagram_loss": 0.1, "datagram_duplicate": 0.1, "datagram_reorder": 0.1,
                                     "reorder_ms": 20}, baudrate=1_000_000)
    s = Simulator(rig, seed=3)
    s.tcp = s.start_tcp()
    s.udp = s.start_udp()
    yield s
    s.close()


def _unit(url, timeout=1.0, **options):
    u = open_unit({"protocol": "visca", "port": url, "baudrate": 1_000_000, "address": 1, "timeout": timeout},
                  limits=LIMITS, **options)
    u.open()
    return u


@pytest.fixture
def ip_unit(sim):
    u = _unit(f"visca-udp://{sim.udp[0]}:{sim.udp[1]}")
    u.move_to(0, 0)
    u.wait(10)
    sim.engine.executed.clear()
    yield u
    u.close()


@pytest.fixture
def serial_unit(sim):
    u = _unit(f"socket://{sim.tcp[0]}:{sim.tcp[1]}")
    u.move_to(0, 0)
    u.wait(10)
    sim.engine.executed.clear()
    yield u
    u.close()


def test_lossy_duplicating_reordering_link_never_executes_a_move_twice(sim, ip_unit):
    u = ip_unit
    server = sim.udp_servers[-1]
    before = (server.dropped, server.duplicated, server.reordered, server.replayed)
    steps = [(37, -11), (-5, 23), (101, 0), (0, -40), (-60, 17)] * 4
    for dp, dt in steps:
        u.move_by(dp, dt)                 # relative: a second execution would show in the position
    assert u.wait(10) == (sum(p for p, _ in steps), sum(t for _, t in steps))
    assert sim.head.steps() == (292.0, -44.0)
    # one execution per call (a call that met a full buffer went as an absolute move to its target)
    assert len(sim.engine.executed) == len(steps)
    # the link really was bad, and the driver covered it by retransmitting (the camera replayed, not re-ran)
    after = (server.dropped, server.duplicated, server.reordered, server.replayed)
    assert all(a > b for a, b in zip(after[:3], before[:3])), (before, after)
    assert after[3] > before[3] and u.health().extra["retransmissions"] > 0
    u.move_to(-2267, -400)                # the negative ends: F725 and FE70 on the wire
    assert u.wait(10) == (-2267, -400) and u.position() == (-2267, -400)


def test_camera_that_lost_our_session_is_reset_and_the_command_goes_once(sim, ip_unit):
    u = ip_unit
    for session in sim.udp_servers[-1].sessions.values():
        session.highest = 1 << 31          # the camera restarted with another controller's numbers
    u.move_by(25, 0)
    assert u.wait(10) == (25, 0)
    assert [(c.kind, c.pan) for c in sim.engine.executed] == [("relative", 25)]
    assert u.health().extra["resets"] >= 2


def test_both_sockets_busy_a_move_and_a_halt_still_go_through(sim, serial_unit):
    u = serial_unit
    u.set_speed(pan=100, tilt=100)                     # slow moves keep their sockets busy
    u.move_to(1500, 0)
    u.move_to(-1500, 0)                                # socket 2; the head turns round
    u.move_to(200, 50)                                 # buffer full: both cancelled, then sent again
    assert u.health().extra["buffer_full"] == 1
    assert sim.head.pan.target == 200
    u.move_to(1000, 0)                                 # two busy again
    time.sleep(0.2)
    u.halt()                                           # buffer full for the stop too: cancelled, stopped
    assert u.health().extra["buffer_full"] == 2
    assert sim.head.wait_idle(2)
    stopped = u.wait(5)
    assert stopped == u.position() and abs(stopped[0] - sim.head.steps()[0]) <= 0.5
    kinds = [c.kind for c in sim.engine.executed]
    assert kinds == ["absolute"] * 4 + ["drive"]       # refused commands were never executed


def test_speeds_and_limits_are_checked_before_anything_is_sent(serial_unit):
    u = serial_unit
    sent = sum(f.direction == "tx" for f in u.frames.recent())
    with pytest.raises(LimitError, match="pan speed 5000"):
        u.velocity(pan=5000)
    with pytest.raises(LimitError, match="tilt speed"):
        u.velocity(tilt=4100)                          # tilt tops out at byte 0x14: 4000 counts/s
    with pytest.raises(LimitError, match="whole number"):
        u.move_to(pan=10.5)
    with pytest.raises(LimitError) as e:
        u.move_to(tilt=-401)
    assert e.value.axis == "tilt" and e.value.limits == (-400, 1200)
    with pytest.raises(ProtocolError, match="acceleration"):
        u.set_acceleration(pan=100)
    assert sum(f.direction == "tx" for f in u.frames.recent()) == sent
    u.set_speed(pan=1234, tilt=50)
    assert u.speeds() == (1200.0, 200.0)               # the bytes the camera takes: 0x06 and 0x01
    assert u.max_speed_bytes() == (0x18, 0x14)


def test_configuration_options():
    assert unit_options("visca", {"nominal_resolution_arcsec": 270.0, "max_speed": 1333}) == \
        {"nominal_resolution_arcsec": 270.0, "max_speed": 1333}
    with pytest.raises(ConfigError, match="max_speed") as e:
        unit_options("visca", {"max_speed": 0}, "heads[0].options")
    assert e.value.key == "heads[0].options.max_speed"
    with pytest.raises(ConfigError, match="unknown key 'o.tilt_offset': a visca unit takes") as e:
        unit_options("visca", {"tilt_offset": 1}, "o")
    with pytest.raises(ConfigError, match="1..7") as e:
        open_unit({"protocol": "visca", "port": "socket://127.0.0.1:9", "address": 8})
    u = open_unit({"protocol": "visca", "port": "socket://127.0.0.1:9", "address": 3,
                   "options": {"nominal_resolution_arcsec": 180.0}, "limits": {"pan_steps": [-100, 100]}})
    assert u.address == 3 and u.limits().pan == (-100, 100)
    assert u.resolution().pan == pytest.approx(0.05 * 3.141592653589793 / 180)


def test_a_service_configuration_takes_a_visca_head_and_refuses_its_mistakes_by_name():
    from pantilt_service.config_file import config_from_mapping
    head = {"id": "cam1", "protocol": "visca", "port": "visca-udp://192.0.2.7:52381", "address": 1,
            "options": {"nominal_resolution_arcsec": 270.0}}
    cfg = config_from_mapping({"heads": [head]})
    assert cfg.heads[0].protocol == "visca" and cfg.heads[0].options == {"nominal_resolution_arcsec": 270.0}
    with pytest.raises(ConfigError, match=r"heads\[0\].address must be 1..7") as e:
        config_from_mapping({"heads": [{**head, "address": 9}]})
    assert e.value.key == "heads[0].address"
    with pytest.raises(ConfigError) as e:
        config_from_mapping({"heads": [{**head, "options": {"step_mode": "half"}}]})
    assert e.value.key == "heads[0].options.step_mode"


def test_a_damaging_serial_line_never_gives_a_wrong_position():
    """VISCA has no checksum: a corrupted nibble reads as another position. Once the line shows damage
    (noise, timeouts, short replies) every read is confirmed by a second one that agrees."""
    rig = build_rig("visca", faults={"corrupt_rate": 0.01}, baudrate=1_000_000)
    with Simulator(rig, seed=1) as sim:
        sim.head.pan.set_position(-1234)
        sim.head.tilt.set_position(-321)
        u = _unit("socket://{}:{}".format(*sim.start_tcp()), timeout=0.05)   # replies take ~1 ms here
        try:
            reads = []
            for _ in range(300):
                try:
                    reads.append(u.position())
                except (ProtocolError, CommandTimeout):
                    pass                    # a clear failure is allowed (more on a loaded machine), a wrong answer not
        finally:
            u.close()
    assert len(reads) >= 250
    assert set(reads) == {(-1234, -321)}
    assert u.health().extra["confirmed_reads"] > 250
