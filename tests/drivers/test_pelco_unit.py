"""PelcoDUnit against the simulated head over real TCP (and a pty): moves, limits, multi-drop, timeouts, reconnects."""

from __future__ import annotations

import threading
import time

import pytest

from drivers.errors import CommandTimeout, ConfigError, LimitError, ProtocolError
from drivers.pelco_d import codec as c
from drivers.pelco_d.unit import PelcoDUnit
from drivers.registry import open_unit
from drivers.transport import Transport, shared_transport
from drivers.unit import Limits

RIG_LIMITS = {"pan": [-17000, 17000], "tilt": [-4500, 3000]}      # drivers/sim/rigs/pelco-d.toml


@pytest.fixture
def pelco(start_sim):
    return start_sim("pelco-d", "tcp")


@pytest.fixture
def unit(pelco):
    u = PelcoDUnit(Transport(pelco.url, timeout=0.5), address=1, limits=RIG_LIMITS)
    u.open()
    yield u
    u.close()


def tx_frames(unit):
    return [f.data for f in unit.frames.recent() if f.direction == "tx"]


def test_open_reads_position_and_reports_what_it_is(unit):
    assert unit.position() == (0, 0)
    assert unit.limits() == Limits((-17000, 17000), (-4500, 3000))
    assert unit.resolution().pan == pytest.approx(1.7453292519943295e-4)
    h = unit.health()
    assert h.connected and h.commands >= 2 and h.errors == 0
    assert tx_frames(unit)[:2] == [c.query_pan(1), c.query_tilt(1)]


def test_absolute_move_ends_at_target_in_the_profile_time(unit, pelco):
    t0 = time.monotonic()
    unit.move_to(9000, -1500)
    assert tx_frames(unit)[-2:] == [c.set_pan_position(1, 9000), c.set_tilt_position(1, 34500)]   # -15.00 wraps
    assert unit.is_moving()
    mid = unit.position()
    assert 0 < mid[0] < 9000
    assert unit.wait(timeout=5) == (9000, -1500)
    elapsed = time.monotonic() - t0
    # 9000 steps at 10000 steps/s and 20000 steps/s^2: 1.4 s (plus the polling)
    assert 1.35 < elapsed < 2.5
    assert pelco.sim.head.steps() == pytest.approx((9000, -1500))
    assert not unit.is_moving()


def test_limits_refused_before_sending(unit, pelco):
    sent = len(tx_frames(unit))
    with pytest.raises(LimitError) as e:
        unit.move_to(pan=17001)
    assert e.value.axis == "pan" and e.value.requested == 17001 and e.value.limits == (-17000, 17000)
    assert "17001" in str(e.value) and "pan" in str(e.value)
    with pytest.raises(LimitError) as e:
        unit.move_to(pan=100, tilt=-4501)        # one bad axis: neither is sent
    assert e.value.axis == "tilt" and e.value.limits == (-4500, 3000)
    with pytest.raises(LimitError):
        unit.move_to(pan=float("nan"))
    with pytest.raises(LimitError):
        unit.velocity(pan=20000)
    assert len(tx_frames(unit)) == sent
    time.sleep(0.1)
    assert pelco.sim.head.steps() == (0.0, 0.0) and not pelco.sim.head.moving()


@pytest.mark.parametrize("kwargs", [{"pan": 1000.7}, {"tilt": -0.5}])
def test_a_fractional_position_is_refused_naming_it(unit, pelco, kwargs):
    sent = len(tx_frames(unit))
    (axis, value), = kwargs.items()
    with pytest.raises(LimitError, match=rf"{axis}.*whole number of steps.*{value}") as e:
        unit.move_to(**kwargs)
    assert e.value.axis == axis and e.value.requested == value
    with pytest.raises(LimitError, match="whole number"):
        unit.move_by(**kwargs)
    assert len(tx_frames(unit)) == sent
    unit.move_to(pan=1000.0)
    assert unit.wait(5) == (1000, 0)


def test_relative_moves(unit, pelco):
    unit.move_to(1000, 1000)
    unit.wait(5)
    unit.move_by(pan=-3000, tilt=500)
    assert unit.wait(5) == (-2000, 1500)
    assert pelco.sim.head.steps() == pytest.approx((-2000, 1500))
    with pytest.raises(LimitError) as e:
        unit.move_by(tilt=2000)                  # 3500 > 3000
    assert e.value.axis == "tilt" and e.value.requested == 3500
    time.sleep(0.1)
    assert pelco.sim.head.steps() == pytest.approx((-2000, 1500))


def test_velocity_halt_and_what_pelco_cant_do(unit, pelco):
    unit.velocity(pan=5000, tilt=-2000)
    time.sleep(0.4)
    assert pelco.sim.head.pan.state()[1] == pytest.approx(5000)             # 0x20: exactly on the curve
    assert pelco.sim.head.tilt.state()[1] == pytest.approx(-c.speed_from_byte(13, 10000))
    assert unit.is_moving()
    unit.halt()
    final = unit.wait(3)
    assert pelco.sim.head.steps() == pytest.approx(final, abs=0.5)
    assert not pelco.sim.head.moving()
    with pytest.raises(ProtocolError, match="acceleration"):
        unit.set_acceleration(1000)
    with pytest.raises(ProtocolError, match="speed"):
        unit.set_speed(1000)


def test_unit_presets(unit, pelco):
    unit.move_to(-2500, 1200)
    unit.wait(5)
    unit.set_preset(5)
    unit.move_to(0, 0)
    unit.wait(5)
    unit.goto_preset(5)
    assert unit.is_moving()
    assert unit.wait(5) == (-2500, 1200)
    assert pelco.sim.head.steps() == pytest.approx((-2500, 1200))
    unit.clear_preset(5)
    assert 5 not in pelco.sim.engine.presets
    with pytest.raises(ConfigError, match="preset"):
        unit.goto_preset(0)


def test_unit_side_refusal_does_not_hang(pelco):
    # the driver's default limits (a full turn) are wider than this unit's +-17000
    u = PelcoDUnit(Transport(pelco.url, timeout=0.5), address=1)
    u.open()
    try:
        u.move_to(pan=17500)
        assert u.health().extra["alarm"] == 0x01
        t0 = time.monotonic()
        assert u.wait(3) == (0, 0)
        assert time.monotonic() - t0 < 1.5
        assert pelco.sim.head.steps() == (0.0, 0.0)
    finally:
        u.close()


def test_halt_goes_ahead_of_queued_queries(unit, pelco):
    unit.velocity(pan=8000)
    stop = threading.Event()

    def hammer():
        while not stop.is_set():
            unit.position()

    threads = [threading.Thread(target=hammer) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        time.sleep(0.2)
        t0 = time.monotonic()
        unit.halt()
        latency = time.monotonic() - t0
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    # at most the exchange on the wire now (a 14-byte query, ~15 ms) plus the stop's own 11 bytes
    assert latency < 0.15, latency
    unit.wait(3)
    assert not pelco.sim.head.moving()


def test_two_addresses_on_one_bus(start_sim):
    sim = start_sim("pelco-d", "tcp", address=2)
    bus = shared_transport(sim.url, timeout=0.2)
    u2 = PelcoDUnit(bus, address=2, limits=RIG_LIMITS)
    u1 = PelcoDUnit(shared_transport(sim.url, timeout=0.2), address=1, limits=RIG_LIMITS, retries=1)
    assert u1.transport is u2.transport
    u2.open()
    try:
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout, match="address 1"):
            u1.open()                                 # nobody at address 1: a clean timeout, port left to u2
        assert time.monotonic() - t0 < 1.5             # 2 attempts x 0.2 s
        assert bus.connected
        errors = []

        def open_1():                                  # three heads configured at address 1, none there
            try:
                PelcoDUnit(shared_transport(sim.url, timeout=0.2), address=1, retries=1).open()
            except Exception as e:                     # noqa: BLE001 - collected and checked below
                errors.append(e)

        threads = [threading.Thread(target=open_1) for _ in range(3)]
        for t in threads:
            t.start()
        u2.move_to(3000, 1000)
        assert u2.wait(5) == (3000, 1000)
        for t in threads:
            t.join(5)
        assert len(errors) == 3 and all(isinstance(e, CommandTimeout) for e in errors)
        assert sim.sim.head.steps() == pytest.approx((3000, 1000))
        assert sim.sim.engine.ignored >= 4
    finally:
        u1.close()
        u2.close()
    assert not bus.connected


def test_heads_on_one_bus_keep_their_own_reply_timeouts(start_sim):
    # the bus is opened with the first head's settings; the second head's timeout still holds for its replies
    sim = start_sim("pelco-d", "tcp", address=2)
    slow = open_unit({"protocol": "pelco-d", "port": sim.url, "baudrate": 9600, "address": 2, "timeout": 2.0},
                     limits=RIG_LIMITS)
    quick = open_unit({"protocol": "pelco-d", "port": sim.url, "baudrate": 9600, "address": 1, "timeout": 0.2},
                      limits=RIG_LIMITS, retries=0)
    assert quick.transport is slow.transport and slow.transport.timeout == 2.0
    slow.open()
    try:
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout, match=r"address 1.*0\.20 s"):
            quick.open()                              # nobody at address 1: its own 0.2 s, not the bus's 2 s
        assert time.monotonic() - t0 < 1.0
        assert slow.position() == (0, 0)
    finally:
        quick.close()
        slow.close()


def test_timeout_is_clear_and_bounded(pelco):
    u = PelcoDUnit(Transport(pelco.url, timeout=0.15), address=9, retries=2)
    t0 = time.monotonic()
    with pytest.raises(CommandTimeout) as e:
        u.open()
    elapsed = time.monotonic() - t0
    assert 0.4 < elapsed < 1.2                   # three attempts of 0.15 s
    assert "address 9" in str(e.value) and "replies = false" in str(e.value)
    assert "nothing came back" in str(e.value) and pelco.url in str(e.value)
    assert not u.transport.connected             # open() failed: the port is released


def test_reconnect_rereads_position_first(unit, pelco):
    unit.move_to(pan=2000)
    unit.wait(5)
    pelco.sim.links[-1].close()                  # the device server drops the TCP connection
    time.sleep(0.1)
    unit.move_to(pan=2500)
    assert unit.transport.reconnects == 1
    assert tx_frames(unit)[-3:] == [c.query_pan(1), c.query_tilt(1), c.set_pan_position(1, 2500)]
    assert unit.wait(5) == (2500, 0)
    assert pelco.sim.head.steps()[0] == pytest.approx(2500)


def test_a_shared_bus_reopened_by_one_unit_makes_the_other_reread(start_sim):
    sim = start_sim("pelco-d", "tcp")
    a = PelcoDUnit(shared_transport(sim.url, timeout=0.5), address=1, limits=RIG_LIMITS)
    b = PelcoDUnit(shared_transport(sim.url, timeout=0.5), address=1, limits=RIG_LIMITS)
    a.open()
    b.open()
    try:
        sim.sim.links[-1].close()
        time.sleep(0.1)
        assert a.position() == (0, 0)            # a reconnects
        assert a.transport.reconnects == 1
        b.move_to(tilt=100)
        assert tx_frames(b)[-3:] == [c.query_pan(1), c.query_tilt(1), c.set_tilt_position(1, 100)]
        b.move_to(tilt=200)                      # only once
        assert tx_frames(b)[-2:] == [c.set_tilt_position(1, 100), c.set_tilt_position(1, 200)]
    finally:
        a.close()
        b.close()


def test_moves_complete_through_a_flaky_link(start_sim):
    sim = start_sim("pelco-d", "tcp", faults={"disconnect_after_s": 0.7})
    u = PelcoDUnit(Transport(sim.url, timeout=0.3), address=1, limits=RIG_LIMITS)
    u.open()
    try:
        for target in (500, -500, 1000, 0, 800):
            u.move_to(pan=target)
            assert u.wait(5)[0] == target
        assert u.transport.reconnects >= 1
    finally:
        u.close()


# --------------------------------------------------------------------------- a unit that never answers
SILENT = {"replies": False}
# narrower than the rig's: a first move's start is unknown, so it lasts as long as the longest move could
SILENT_LIMITS = {"pan": [-5000, 9000], "tilt": [-2000, 2000]}


def silent_unit(sim, **kw) -> PelcoDUnit:
    h = sim.rig.head
    return PelcoDUnit(Transport(sim.url, timeout=0.5), address=1, limits=SILENT_LIMITS, replies=False,
                      max_speed=h.max_speed, acceleration=h.acceleration, **kw)


def test_a_silent_unit_is_estimated_from_the_commands_sent(start_sim):
    sim = start_sim("pelco-d", "tcp", options=SILENT)          # the simulated unit never answers
    u = silent_unit(sim)
    u.open()
    try:
        assert u.position_source == "unknown"
        with pytest.raises(ProtocolError, match="unknown until an absolute move"):
            u.position()
        with pytest.raises(ProtocolError, match="relative"):
            u.move_by(pan=10)
        t0 = time.monotonic()
        u.move_to(2000, 1000)
        assert time.monotonic() - t0 < 0.3                   # nothing awaited
        assert u.position_source == "estimated" and u.health().extra["position_source"] == "estimated"
        assert u.is_moving()
        assert u.wait(10) == (2000, 1000) == u.position()
        assert sim.sim.head.steps() == pytest.approx((2000, 1000))
        # from a known start, the estimate follows the trapezoid the head really moves by
        u.move_to(pan=9000)
        for _ in range(5):
            time.sleep(0.15)
            est, true = u.position()[0], sim.sim.head.steps()[0]
            assert abs(est - true) < 400, (est, true)          # 40 ms of skew at up to 10000 steps/s
        assert u.wait(10) == (9000, 1000)
        u.move_by(pan=-500, tilt=-1500)
        assert u.wait(10) == (8500, -500)
        assert sim.sim.head.steps() == pytest.approx((8500, -500))
        assert not [f for f in u.frames.recent() if f.direction == "rx"]      # never a byte back
    finally:
        u.close()


def test_a_silent_units_speed_move_and_halt_are_estimated(start_sim):
    sim = start_sim("pelco-d", "tcp", options=SILENT)
    u = silent_unit(sim)
    u.open()
    try:
        u.move_to(0, 0)
        u.wait(10)
        u.velocity(pan=400.0, tilt=-300.0)
        time.sleep(0.5)
        assert u.is_moving()
        with pytest.raises(ProtocolError, match="halt"):
            u.wait(1)                                         # a speed move never ends by itself
        (p, t), (tp, tt) = u.position(), sim.sim.head.steps()
        assert p > 150 and t < -100 and abs(p - tp) < 20 and abs(t - tt) < 20, ((p, t), (tp, tt))
        u.halt()
        stopped = u.wait(5)
        assert not u.is_moving()
        tp, tt = sim.sim.head.steps()
        assert abs(stopped[0] - tp) < 20 and abs(stopped[1] - tt) < 20, (stopped, (tp, tt))   # 50 ms at 400 steps/s
        assert u.position_source == "estimated"
        u.goto_preset(1)                                      # where only the unit knows
        assert u.position_source == "unknown" and u.is_moving()
    finally:
        u.close()


def test_a_silent_units_moves_time_out_and_never_hang(start_sim):
    sim = start_sim("pelco-d", "tcp", options=SILENT)
    u = silent_unit(sim)
    u.open()
    try:
        u.move_to(-5000, 0)
        u.wait(10)
        u.move_to(pan=9000)                                   # ~1.9 s of travel
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout, match="still moving after 0.3 s"):
            u.wait(timeout=0.3)
        assert 0.25 < time.monotonic() - t0 < 0.6
        assert u.wait(10) == (9000, 0)
        assert sim.sim.head.steps()[0] == pytest.approx(9000)
    finally:
        u.close()
    # a unit configured to answer, on a line that never does: refused in bounded time, not hung
    u = PelcoDUnit(Transport(sim.url, timeout=0.2), address=1, limits=RIG_LIMITS, retries=1)
    t0 = time.monotonic()
    with pytest.raises(CommandTimeout, match="replies = false"):
        u.open()
    assert time.monotonic() - t0 < 1.5


def test_over_a_pty(start_sim):
    sim = start_sim("pelco-d", "pty")
    u = PelcoDUnit(Transport(sim.url, timeout=0.5), address=1, limits=RIG_LIMITS)
    u.open()
    try:
        u.move_to(-4000, 2500)
        assert u.wait(5) == (-4000, 2500)
        assert sim.sim.head.steps() == pytest.approx((-4000, 2500))
    finally:
        u.close()


def test_offset_tilt_convention_on_the_wire(start_sim):
    sim = start_sim("pelco-d", "tcp")
    sim.sim.engine.tilt_convention = c.AxisConvention("offset", 9000)     # a unit that counts tilt from straight down
    u = PelcoDUnit(Transport(sim.url, timeout=0.5), tilt_convention="offset", limits=RIG_LIMITS)
    u.open()
    try:
        u.move_to(tilt=-3000)
        assert c.set_tilt_position(1, 6000) in tx_frames(u)
        assert u.wait(5) == (0, -3000)
    finally:
        u.close()


def test_directions_must_match_the_unit(start_sim):
    """A unit that counts both axes the other way: read and moved right only when told so."""
    sim = start_sim("pelco-d", "tcp", options={"pan_direction": -1, "tilt_direction": -1})
    sim.sim.head.pan.set_position(500)
    sim.sim.head.tilt.set_position(-300)
    naive = PelcoDUnit(Transport(sim.url, timeout=0.5), limits=RIG_LIMITS)
    naive.open()
    try:
        assert naive.position() == (-500, 300)                 # mirrored: the default reads it wrong
    finally:
        naive.close()
    u = open_unit({**sim.head_config(), "options": {"pan_direction": -1, "tilt_direction": -1}}, limits=RIG_LIMITS)
    u.open()
    try:
        assert u.position() == (500, -300)
        u.move_to(1200, 800)
        assert tx_frames(u)[-2:] == [c.set_pan_position(1, 36000 - 1200), c.set_tilt_position(1, 36000 - 800)]
        assert u.wait(5) == (1200, 800)
        assert sim.sim.head.steps() == pytest.approx((1200, 800))
        assert (u.health().extra["pan_direction"], u.health().extra["tilt_direction"]) == (-1, -1)
        u.velocity(pan=-500)                                   # speed moves keep their sense
        time.sleep(0.3)
        u.halt()
        assert u.wait(5)[0] < 1150 and sim.sim.head.steps()[0] < 1150
    finally:
        u.close()


def test_configuration_options_reach_the_unit_and_bad_ones_are_named(start_sim):
    from drivers.registry import unit_options
    sim = start_sim("pelco-d", "tcp")
    u = open_unit({**sim.head_config(), "options": {"tilt_convention": "offset", "tilt_offset": 4500,
                                                    "replies": True, "max_speed": 8000, "acceleration": 9000}},
                  limits=RIG_LIMITS)
    assert (u._tilt.kind, u._tilt.offset, u.replies, u.max_speed, u.acceleration) == \
        ("offset", 4500, "general", 8000.0, 9000.0)
    assert open_unit({**sim.head_config(), "options": {"replies": False}}).replies == "none"
    with pytest.raises(ConfigError) as e:
        unit_options("pelco-d", {"tilt_convetion": "wrap"}, "heads[0].options")
    assert e.value.key == "heads[0].options.tilt_convetion"
    assert "tilt_convention, tilt_offset, pan_direction, tilt_direction, replies, max_speed, acceleration" \
        in str(e.value)
    for table, key in (({"pan_direction": 2}, "pan_direction"), ({"replies": "maybe"}, "replies"),
                       ({"max_speed": 0}, "max_speed"), ({"tilt_offset": 10}, "tilt_offset")):
        with pytest.raises(ConfigError) as e:
            unit_options("pelco-d", table, "heads[1].options")
        assert e.value.key == f"heads[1].options.{key}" and f"heads[1].options.{key}" in str(e.value)
    with pytest.raises(ConfigError, match="flir-ptu unit takes unit_id, retries, confirm, reset_timeout") as e:
        unit_options("flir-ptu", {"tilt_direction": -1}, "heads[0].options")
    assert e.value.key == "heads[0].options.tilt_direction"
    assert unit_options("flir-ptu", {"unit_id": 3, "retries": 1}) == {"address": 3, "retries": 1}


@pytest.mark.parametrize("kwargs, key", [
    ({"address": 0}, "address"),
    ({"limits": {"pan": [0, 36000]}}, "limits.pan"),
    ({"limits": {"pan": [10, -10]}}, "limits.pan"),
    ({"limits": {"yaw": [0, 1]}}, "limits.yaw"),
    ({"tilt_convention": "upside-down"}, "tilt_convention"),
    ({"tilt_convention": "offset", "tilt_offset": 1000, "limits": {"tilt": [-2000, 100]}}, "limits.tilt"),
    ({"max_speed": -1}, "max_speed"),
    ({"replies": "sometimes"}, "replies"),
    ({"pan_direction": 0}, "pan_direction"),
    ({"tilt_direction": "-1"}, "tilt_direction"),
    ({"tilt_convention": "offset", "tilt_offset": 9000, "tilt_direction": -1, "limits": {"tilt": [0, 9001]}},
     "limits.tilt"),
    ({"acceleration": 0}, "acceleration"),
    ({"colour": "red"}, "colour"),
])
def test_bad_options_are_named(kwargs, key):
    with pytest.raises(ConfigError) as e:
        PelcoDUnit(Transport("socket://127.0.0.1:1"), **kwargs)
    assert e.value.key == key


def test_motion_reads_the_position_once_when_fresh(unit, pelco):
    # motion() gives the position its own check read: the service's poll costs no second read
    unit.move_to(pan=900)
    unit.position()
    before = len(tx_frames(unit))
    moving, pos = unit.motion()
    sent = tx_frames(unit)[before:]
    assert sent == [c.query_pan(1), c.query_tilt(1)], sent
    assert moving and pos[0] < 900
    assert unit.wait(5) == (900, 0)
    moving, pos = unit.motion()
    assert not moving and pos == (900, 0) and pelco.sim.head.steps()[0] == pytest.approx(900)
