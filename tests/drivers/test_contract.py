"""ONE contract for every PanTiltUnit, run for each protocol over each transport.

Parametrised over (flir-ptu, pelco-d) x (tcp, pty) against the simulator, then
over TCP for the other ways a Pelco-D unit can count and answer (the rig's
``[head.options]`` and the configuration's ``[heads.options]`` saying the same:
tilt "offset" convention with both axes counted the other way, and a unit that
never answers), VISCA three ways (serial at 9600 baud on a pty, raw VISCA over
TCP, VISCA over IP on a link losing, duplicating and reordering 1 % of its
datagrams), and over a real port when ``PANTILT_HW_PORT`` and ``PANTILT_HW_PROTOCOL`` name one
(optional ``PANTILT_HW_BAUD``, ``PANTILT_HW_ADDRESS``; the real head must be free
to move within its limits). Units are built the way the service builds them,
through ``drivers.registry.open_unit``. With the simulator, every claim the
driver makes is checked against the simulated head's true position too.

A unit that never answers (``replies = false``) knows its position only from
the moves it was sent: tests that start by reading it first send it home
(:meth:`Env.known_start`), and where a speed move ended by a halt its
estimate is allowed a few steps (:attr:`Env.halt_tol`).
"""

from __future__ import annotations

import math
import os
import threading
import time

import pytest

from drivers.errors import CommandTimeout, LimitError, PanTiltError, ProtocolError
from drivers.registry import open_unit
from drivers.unit import Limits, PanTiltUnit

# What the protocol itself can't do (documented by each unit): Pelco-D has no speed for position moves.
SETS_SPEED = {"flir-ptu": True, "pelco-d": False, "visca": True}
# Pelco-D and VISCA can't report limits: the configuration gives them (here: the rig's).
LIMITS_FROM_CONFIG = {"flir-ptu": False, "pelco-d": True, "visca": True}

CASES = [("flir-ptu", "tcp"), ("flir-ptu", "pty"), ("pelco-d", "tcp"), ("pelco-d", "pty"),
         ("pelco-d-offset-reversed", "tcp"), ("pelco-d-silent", "tcp"),
         ("visca", "pty"), ("visca-over-tcp", "tcp"), ("visca-ip-lossy", "udp"), ("hardware", "hw")]
# How each Pelco-D variant counts and answers: the rig's [head.options] and the unit's [heads.options] alike,
# and the rig's own [head] overrides. Between them every value of every option is run (wrap and offset,
# directions +1 and -1, replies true and false) at the cost of two cases; each option alone is in
# test_pelco_unit / test_pelco_sim. A silent unit's first move lasts as long as the longest could: small limits.
PELCO_VARIANTS = {
    "pelco-d": ({}, {}),
    "pelco-d-offset-reversed": ({"tilt_convention": "offset", "tilt_offset": 4500, "pan_direction": -1,
                                 "tilt_direction": -1}, {}),
    "pelco-d-silent": ({"replies": False}, {"pan_limits": [-1500, 1500], "tilt_limits": [-1000, 1000]}),
}

# VISCA: serial at 9600 baud (a pty), raw VISCA over TCP (PTZOptics' port 5678: no UART behind it, so
# the link is paced far above one), and VISCA over IP on a link that loses, duplicates and reorders
# 1 % of its datagrams each way (the camera executes each sequence number once: no move twice).
VISCA_VARIANTS = {
    "visca": {},
    "visca-over-tcp": {"baudrate": 1_000_000},
    "visca-ip-lossy": {"faults": {"datagram_loss": 0.01, "datagram_duplicate": 0.01, "datagram_reorder": 0.01}},
}


class Env:
    """A unit under test, with the simulator behind it when there is one."""

    def __init__(self, unit: PanTiltUnit, protocol: str, sim=None, rig=None):
        self.unit, self.protocol, self.sim, self.rig = unit, protocol, sim, rig
        self.estimated = unit.position_source != "unit"       # a unit that never answers
        # a halted speed move: where an estimate may be off by the command's few milliseconds on the wire
        self.halt_tol = 20.0 if self.estimated else 0.5     # 50 ms at 400 steps/s: a loaded machine

    def known_start(self):
        """A unit that never answers has no position until it is sent somewhere: send it home."""
        if self.estimated:
            self.unit.move_to(0, 0)
            self.unit.wait(timeout=20)

    def true_steps(self) -> tuple[float, float] | None:
        return None if self.sim is None else self.sim.head.steps()

    def assert_true_position(self, pan, tilt, tol=0.5):
        if self.sim is not None:
            p, t = self.sim.head.steps()
            assert abs(p - pan) <= tol and abs(t - tilt) <= tol, f"the head is truly at {p:.1f}, {t:.1f}"

    def safe_box(self, margin: float = 0.25) -> tuple[tuple[int, int], tuple[int, int]]:
        """A box well inside the limits (near zero) for test moves."""
        lim = self.unit.limits()
        box = []
        for lo, hi in (lim.pan, lim.tilt):
            span = min(hi - lo, 2000)
            mid = 0 if lo < 0 < hi else (lo + hi) // 2
            box.append((max(lo, int(mid - span * margin)), min(hi, int(mid + span * margin))))
        return box[0], box[1]


def _unit_options(protocol: str, rig) -> dict:
    if protocol in ("pelco-d", "visca"):
        return {"limits": Limits(pan=tuple(rig.head.pan_limits), tilt=tuple(rig.head.tilt_limits)),
                "max_speed": rig.head.max_speed}
    return {}


def _config_options(variant: str, rig) -> dict:
    """The [heads.options] table a configuration gives this variant (a silent one: how fast it moves, too)."""
    options = dict(PELCO_VARIANTS.get(variant, ({}, {}))[0])
    if options.get("replies") is False:
        options["acceleration"] = rig.head.acceleration
    return options


@pytest.fixture(params=CASES, ids=[f"{p}-{t}" for p, t in CASES])
def env(request, start_sim):
    protocol, transport = request.param
    if transport == "hw":
        port, proto = os.environ.get("PANTILT_HW_PORT"), os.environ.get("PANTILT_HW_PROTOCOL")
        if not port or not proto:
            pytest.skip("no real unit: set PANTILT_HW_PORT and PANTILT_HW_PROTOCOL to run the contract on one")
        config = {"protocol": proto, "port": port, "baudrate": int(os.environ.get("PANTILT_HW_BAUD", "9600")),
                  "address": int(os.environ.get("PANTILT_HW_ADDRESS", "1")), "timeout": 1.0}
        unit = open_unit(config)
        unit.open()
        e = Env(unit, proto)
    else:
        variant = protocol
        if variant in VISCA_VARIANTS:
            protocol = "visca"
            h = start_sim(protocol, transport, **VISCA_VARIANTS[variant])
        elif variant in PELCO_VARIANTS:
            protocol = "pelco-d"
            rig_options, head = PELCO_VARIANTS[variant]
            h = start_sim(protocol, transport, **({"options": rig_options} if rig_options else {}), **head)
        else:
            h = start_sim(protocol, transport)
        config = {**h.head_config(timeout=0.5), "options": _config_options(variant, h.rig)}
        unit = open_unit(config, **_unit_options(protocol, h.rig))
        unit.open()
        e = Env(unit, protocol, h.sim, h.rig)
    yield e
    try:
        e.unit.halt()
    except PanTiltError:
        pass
    e.unit.close()


def test_open_reads_limits_and_resolution(env):
    u = env.unit
    assert u.health().connected
    lim, res = u.limits(), u.resolution()
    assert lim.pan[0] < 0 < lim.pan[1] or lim.pan[0] < lim.pan[1]
    assert lim.tilt[0] < lim.tilt[1]
    assert 0 < res.pan < 0.01 and 0 < res.tilt < 0.01           # radians per step
    if env.rig is not None:
        h = env.rig.head
        assert lim == Limits(pan=tuple(h.pan_limits), tilt=tuple(h.tilt_limits))
        nominal = math.radians(h.nominal_resolution_arcsec / 3600.0)
        assert res.pan == pytest.approx(nominal, rel=1e-4)
        assert res.tilt == pytest.approx(nominal, rel=1e-4)


def test_position_is_the_heads(env):
    if env.estimated:
        assert env.unit.position_source == "unknown"
        with pytest.raises(ProtocolError, match="unknown"):
            env.unit.position()                          # never made up
        env.known_start()
        assert env.unit.position_source == "estimated"
    pan, tilt = env.unit.position()
    assert isinstance(pan, int) and isinstance(tilt, int)
    env.assert_true_position(pan, tilt)


def test_absolute_move_ends_at_target(env):
    (plo, phi), (tlo, thi) = env.safe_box()
    for pan, tilt in ((phi, tlo), (plo // 2, thi // 2), (0, 0)):
        env.unit.move_to(pan, tilt)
        assert env.unit.wait(timeout=20) == (pan, tilt)
        assert env.unit.position() == (pan, tilt)
        env.assert_true_position(pan, tilt)


def test_move_to_one_axis_leaves_the_other(env):
    (plo, phi), (tlo, thi) = env.safe_box()
    env.unit.move_to(phi // 2, tlo // 2)
    env.unit.wait(timeout=20)
    env.unit.move_to(pan=plo // 2)
    assert env.unit.wait(timeout=20) == (plo // 2, tlo // 2)
    env.assert_true_position(plo // 2, tlo // 2)


def test_relative_move(env):
    env.unit.move_to(0, 0)
    env.unit.wait(timeout=20)
    env.unit.move_by(pan=150, tilt=-80)
    assert env.unit.wait(timeout=20) == (150, -80)
    env.unit.move_by(pan=-50)
    assert env.unit.wait(timeout=20) == (100, -80)
    env.assert_true_position(100, -80)


def test_move_to_angles_through_the_nominal_resolution(env):
    r = env.unit.resolution()
    env.unit.move_to_angles(pan=math.radians(5.0), tilt=math.radians(-3.0))
    pan, tilt = env.unit.wait(timeout=20)
    assert (pan, tilt) == (round(math.radians(5.0) / r.pan), round(math.radians(-3.0) / r.tilt))
    p_rad, t_rad = env.unit.position_angles()
    assert p_rad == pytest.approx(math.radians(5.0), abs=r.pan) and t_rad == pytest.approx(math.radians(-3.0),
                                                                                         abs=r.tilt)


def test_out_of_limit_move_is_refused_and_nothing_moves(env):
    u = env.unit
    env.known_start()
    lim = u.limits()
    start = u.position()
    before = len(u.frames.recent())
    tx_before = [f for f in u.frames.recent() if f.direction == "tx"]
    for kwargs, axis in (({"pan": lim.pan[1] + 1}, "pan"), ({"tilt": lim.tilt[0] - 1}, "tilt"),
                         ({"pan": 0, "tilt": lim.tilt[1] + 500}, "tilt")):
        with pytest.raises(LimitError) as e:
            u.move_to(**kwargs)
        assert e.value.axis == axis
        assert axis in str(e.value)
    with pytest.raises(LimitError) as e:
        u.move_by(pan=(lim.pan[1] - lim.pan[0]) + 10)
    assert e.value.axis == "pan"
    time.sleep(0.2)
    assert u.position() == start
    env.assert_true_position(*start)
    if env.sim is not None:
        assert not env.sim.head.moving()
    # nothing that could move the head went out: at most the position read of move_by
    tx_after = [f for f in u.frames.recent() if f.direction == "tx"]
    assert len(u.frames.recent()) >= before
    assert len(tx_after) - len(tx_before) <= 6


def test_velocity_then_halt(env):
    u = env.unit
    u.move_to(0, 0)
    u.wait(timeout=20)
    u.velocity(pan=400.0, tilt=-200.0)
    time.sleep(0.5)
    assert u.is_moving()
    pan, tilt = u.position()
    assert pan > 50 and tilt < -25, (pan, tilt, env.true_steps())
    if env.sim is not None:
        assert env.sim.head.moving()
    u.halt()
    stopped = u.wait(timeout=10)
    time.sleep(0.3)
    after = u.position()
    assert after == stopped, (stopped, after, env.true_steps())
    assert not u.is_moving(), (after, env.true_steps())
    env.assert_true_position(*stopped, tol=env.halt_tol)
    if env.sim is not None:
        assert not env.sim.head.moving()


def test_halt_is_not_queued_behind_other_commands(env):
    u = env.unit
    u.move_to(0, 0)
    u.wait(timeout=20)
    u.velocity(pan=300.0)
    stop = threading.Event()
    errors = []

    def poll():
        while not stop.is_set():
            try:
                u.position()
            except PanTiltError as e:     # pragma: no cover - reported below
                errors.append(e)

    pollers = [threading.Thread(target=poll) for _ in range(3)]
    for th in pollers:
        th.start()
    try:
        time.sleep(0.3)
        t0 = time.monotonic()
        u.halt()
        halt_s = time.monotonic() - t0
    finally:
        stop.set()
        for th in pollers:
            th.join(5)
    assert not errors
    # three busy pollers each hold the port for one query (~20 ms at 9600 baud):
    # halt waits for at most the one on the wire, not all the queued ones
    assert halt_s < 0.25, halt_s
    u.wait(timeout=10)
    if env.sim is not None:
        assert not env.sim.head.moving()


def test_set_speed_changes_move_duration(env):
    u = env.unit
    u.move_to(0, 0)
    u.wait(timeout=20)
    if not SETS_SPEED[env.protocol]:
        tx_before = sum(f.direction == "tx" for f in u.frames.recent())
        with pytest.raises(ProtocolError):
            u.set_speed(pan=500)
        assert sum(f.direction == "tx" for f in u.frames.recent()) == tx_before
        return
    durations = {}
    for speed in (400, 1600):
        u.set_speed(pan=speed, tilt=speed)
        t0 = time.monotonic()
        u.move_to(pan=400 if speed == 400 else 0)
        u.wait(timeout=20, poll=0.02)
        durations[speed] = time.monotonic() - t0
    # 400 steps at 400 steps/s take at least 1 s; at 1600 steps/s much less
    assert durations[400] > 0.95, durations
    assert durations[1600] < 0.8 * durations[400], durations


def test_wait_times_out_clearly(env):
    u = env.unit
    env.known_start()
    (plo, phi), _ = env.safe_box(0.2)
    u.move_to(pan=plo)
    u.wait(timeout=20)
    u.move_to(pan=phi)
    with pytest.raises(CommandTimeout, match="still moving"):
        u.wait(timeout=0.05, poll=0.01)
    assert u.wait(timeout=20)[0] == phi


def test_health_counters_and_frames(env):
    u = env.unit
    env.known_start()
    h0 = u.health()
    for _ in range(3):
        u.position()
    h1 = u.health()
    frames = u.frames.recent()
    assert h1.errors == h0.errors
    if env.estimated:
        # nothing to ask: an estimate costs no command, and nothing ever comes back
        assert h1.connected and h1.commands == h0.commands and h1.last_ok is None
        assert h1.extra["position_source"] == "estimated"
        assert any(f.direction == "tx" for f in frames) and not any(f.direction == "rx" for f in frames)
    else:
        assert h1.connected and h1.commands >= h0.commands + 3
        assert h1.last_ok is not None and h1.last_ok >= time.time() - 5
        assert any(f.direction == "tx" for f in frames) and any(f.direction == "rx" for f in frames)
    d = frames[-1].as_dict()
    assert set(d) == {"time", "dir", "hex", "text"}
    assert u.frames.recent(2) == frames[-2:]


def test_close_and_reopen(env):
    u = env.unit
    (plo, phi), (tlo, thi) = env.safe_box()
    u.move_to(phi // 3, thi // 3)
    target = u.wait(timeout=20)
    u.close()
    assert not u.health().connected
    with pytest.raises(PanTiltError):
        u.position()
    u.close()                                  # twice is fine
    u.open()
    assert u.health().connected
    assert u.position() == target
    env.assert_true_position(*target)


# -- the factory -----------------------------------------------------------------------------

def test_registry_names_every_protocol_and_refuses_unknown_ones():
    from drivers.errors import ConfigError
    from drivers.registry import PROTOCOLS
    assert set(PROTOCOLS) == {"flir-ptu", "pelco-d", "visca"}
    assert all(issubclass(PROTOCOLS[name], PanTiltUnit) and PROTOCOLS[name].protocol == name for name in PROTOCOLS)
    with pytest.raises(ConfigError, match="flir-ptu, pelco-d, visca") as e:
        open_unit({"protocol": "ptz-optics", "port": "socket://127.0.0.1:1"})
    assert e.value.key == "protocol"
    with pytest.raises(ConfigError) as e:
        open_unit({"protocol": "pelco-d", "port": ""})
    assert e.value.key == "port"


def test_pelco_units_on_one_bus_share_the_port(start_sim):
    h = start_sim("pelco-d", "tcp")
    limits = {"pan": tuple(h.rig.head.pan_limits), "tilt": tuple(h.rig.head.tilt_limits)}
    a = open_unit({**h.head_config(), "address": 1}, limits=limits)
    b = open_unit({**h.head_config(), "address": 2, "limits": {"pan_steps": [-9000, 9000]}})
    assert a.transport is b.transport
    assert b.limits().pan == (-9000, 9000)          # a unit that can't report limits takes the config's
    a.open()
    try:
        b.open()
    except PanTiltError:
        pass                                         # nobody answers at address 2 on this bus
    a.move_to(500, 100)
    assert a.wait(timeout=10) == (500, 100)
    h.sim.head.wait_idle(2)
    b.close()
    assert a.health().connected and a.position() == (500, 100)
    a.close()
    assert not a.transport.connected
