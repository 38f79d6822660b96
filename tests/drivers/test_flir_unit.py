"""The FLIR PTU driver against the simulated unit over a real TCP socket (and a pty).

FLIR-specific behaviour; the cross-protocol contract is tests/drivers/test_contract.py.
Noise and lost replies are injected on the simulator's side of the socket
(wrapping the live link's ``write`` or the engine's token handler), so the
driver sees them exactly as it would from a real line.
"""

from __future__ import annotations

import threading
import time

import pytest

from drivers.errors import CommandTimeout, LimitError, PanTiltError, UnavailableError, UnitError
from drivers.flir_ptu.unit import FlirPtuUnit
from drivers.transport import Transport
from drivers.unit import Limits


@pytest.fixture
def units():
    made = []

    def make(handle, timeout=0.4, **options) -> FlirPtuUnit:
        u = FlirPtuUnit(Transport(handle.url, baudrate=handle.rig.head.baudrate, timeout=timeout), **options)
        made.append(u)
        return u

    yield make
    for u in made:
        u.close()


def tokens_seen(engine):
    """Record every token the engine handles (and let it handle them)."""
    seen = []
    original = engine._handle

    def handle(token, *a):
        seen.append(token.raw.upper())
        return original(token, *a)

    engine._handle = handle
    return seen


def tamper_next_reply(sim, fn):
    """Pass the next write of the unit through ``fn`` (bytes -> bytes), once."""
    link = sim.links[-1]
    original = link.write
    state = {"done": False}

    def write(data):
        if not state["done"] and data.strip():
            state["done"] = True
            data = fn(data)
            if not data:
                return
        original(data)

    link.write = write
    return state


# --------------------------------------------------------------------------- open
def test_open_reads_what_the_unit_reports(start_sim, units):
    h = start_sim("flir-ptu", "tcp", nominal_resolution_arcsec=92.5714, pan_limits=[-2000, 2500],
                  tilt_limits=[-900, 300], max_speed=1985)
    u = units(h)
    u.open()
    assert u.limits() == Limits(pan=(-2000, 2500), tilt=(-900, 300))
    assert u.resolution().pan == pytest.approx(92.5714 / 3600 * 3.141592653589793 / 180)
    assert u.speed_bounds() == {"pan": (31, 1985), "tilt": (31, 1985)}
    assert (h.sim.engine.echo, h.sim.engine.verbose) == (False, False)     # ED and FT sent
    assert u.position() == (0, 0)


@pytest.mark.parametrize("echo, verbose", [(True, True), (False, True), (True, False)])
def test_open_works_whatever_mode_the_unit_is_in(start_sim, units, echo, verbose):
    h = start_sim("flir-ptu", "tcp")
    h.sim.engine.echo, h.sim.engine.verbose = echo, verbose
    h.sim.head.pan.set_position(123)
    u = units(h)
    u.open()
    assert u.position() == (123, 0)
    assert u.limits().tilt == (-907, 604)


def test_open_drains_the_power_up_banner(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    h.sim.engine.banner = True
    u = units(h)
    u.open()
    assert u.health().extra["banners"] >= 1
    assert u.position() == (0, 0)


def test_open_over_a_pty(start_sim, units):
    h = start_sim("flir-ptu", "pty")
    u = units(h)
    u.open()
    u.move_to(300, -100)
    assert u.wait(10) == (300, -100)
    assert h.sim.head.steps() == (pytest.approx(300), pytest.approx(-100))


def test_open_fails_clearly_when_nothing_answers(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    h.sim.engine.unit_id, h.sim.engine.selected = 5, False     # a bus where another unit is selected
    u = units(h, timeout=0.2)
    t0 = time.monotonic()
    with pytest.raises(CommandTimeout, match="ED") as e:
        u.open()
    assert time.monotonic() - t0 < 5
    # silence, not garbage: the message says what to check, the baud rate and the port among it
    assert "nothing came back" in str(e.value) and "9600" in str(e.value) and h.url in str(e.value)
    assert not u.health().connected


# --------------------------------------------------------------------------- moves and limits
def test_limits_are_refused_before_anything_is_sent(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    seen = tokens_seen(h.sim.engine)
    for kwargs, axis, value in (({"pan": 3091}, "pan", 3091), ({"tilt": -908}, "tilt", -908),
                                ({"pan": 10, "tilt": 605}, "tilt", 605)):
        with pytest.raises(LimitError) as e:
            u.move_to(**kwargs)
        assert (e.value.axis, e.value.requested) == (axis, value)
        assert str(value) in str(e.value) and axis in str(e.value)
    with pytest.raises(LimitError, match=r"\[31, 3000\]"):
        u.set_speed(pan=5000)
    with pytest.raises(LimitError, match="speed bounds"):
        u.velocity(pan=10)                     # below PL, not zero
    with pytest.raises(LimitError):
        u.set_acceleration(tilt=0)
    with pytest.raises(LimitError, match="whole number"):
        u.move_to(pan="100")
    with pytest.raises(LimitError) as e:
        u.move_by(pan=3091)
    assert e.value.axis == "pan" and e.value.limits == (-3090, 3090)
    assert seen == [b"PO"]                     # only the target read that a relative move needs
    time.sleep(0.1)
    assert h.sim.head.steps() == (0.0, 0.0) and not h.sim.head.moving()


@pytest.mark.parametrize("call", [lambda u: u.move_to(pan=1000.7), lambda u: u.move_to(tilt=-0.5),
                                  lambda u: u.move_by(pan=12.25)])
def test_a_fractional_position_is_refused_naming_it_and_nothing_is_sent(start_sim, units, call):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    seen = tokens_seen(h.sim.engine)
    with pytest.raises(LimitError, match=r"whole number of steps.*(1000\.7|-0\.5|12\.25)") as e:
        call(u)
    assert e.value.axis in ("pan", "tilt")
    assert seen == []
    u.move_to(pan=1000.0)                      # a whole number held in a float is a whole number
    assert u.wait(5)[0] == 1000


def test_the_units_own_refusal_keeps_its_text(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    # user limits on the unit, narrower than the factory ones the driver knows
    h.sim.engine.axes["pan"].user = (-3090, 100)
    h.sim.engine.limit_mode = "U"
    with pytest.raises(LimitError, match="Maximum allowable Pan position is 100") as e:
        u.move_to(pan=500)
    assert e.value.axis == "pan" and e.value.requested == 500 and e.value.limits == (-3090, 100)
    assert not h.sim.head.moving()
    h.sim.engine.limit_mode = "E"
    with pytest.raises(UnitError, match="Illegal Command Entered"):
        u._run("QQ", retry=False)


def test_moves_relative_and_absolute(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    u.move_to(800, 200)
    assert u.is_moving()
    assert u.wait(10) == (800, 200)
    u.move_by(-300, -50)
    assert u.targets() == (500, 150)
    assert u.wait(10) == (500, 150)
    assert h.sim.head.steps() == (pytest.approx(500), pytest.approx(150))
    assert not u.is_moving()


def test_speed_and_acceleration_reach_the_unit(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    u.set_speed(pan=700, tilt=900)
    u.set_acceleration(pan=1400)
    assert u.speeds() == {"pan": 700, "tilt": 900}
    assert h.sim.head.pan.accel == 1400
    t0 = time.monotonic()
    u.move_to(pan=1400)
    u.wait(10, poll=0.02)
    assert 2.5 - 0.05 < time.monotonic() - t0 < 2.5 + 0.35      # 1400/700 + 700/1400 s


def test_velocity_mode_and_back(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    u.set_speed(pan=1200)
    u.velocity(pan=-500, tilt=0)
    time.sleep(0.4)
    assert u.is_moving() and h.sim.engine.ctrl_mode == "V"
    u.velocity(0, 0)
    stopped = u.wait(5)
    assert stopped[0] < -100 and not h.sim.head.moving()
    u.move_to(pan=0)                           # back to position mode, with the speed set before
    assert h.sim.engine.ctrl_mode == "I" and u.speeds()["pan"] == 1200
    assert u.wait(10) == (0, 0)


def test_reset_rehomes(start_sim, units):
    h = start_sim("flir-ptu", "tcp", pan_limits=[-300, 300], tilt_limits=[-200, 150])
    u = units(h)
    u.open()
    u.move_to(200, 100)
    u.wait(5)
    assert u.reset() == (0, 0)
    assert u.health().extra["async_codes"] == 4            # !T!T!P!P skipped, counted


# --------------------------------------------------------------------------- a bad line
def test_timeout_when_the_unit_goes_silent(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h, timeout=0.2)
    u.open()
    h.sim.engine.unit_id, h.sim.engine.selected = 5, False
    t0 = time.monotonic()
    with pytest.raises(CommandTimeout, match="PP"):
        u.position()
    took = time.monotonic() - t0
    assert 0.8 <= took < 3.0                               # 4 attempts of 0.2 s, resyncs between
    hl = u.health()
    # the round's one write (PP TP) first, then PP alone three times
    assert hl.timeouts == 4 and hl.extra["resyncs"] == 3 and "PP" in hl.last_error
    h.sim.engine.selected = True
    assert u.position() == (0, 0)                          # and it works again


def test_a_noise_line_before_the_reply_is_skipped(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    h.sim.head.pan.set_position(1234)
    tamper_next_reply(h.sim, lambda data: b"\x13\xfe junk \x00\r\n" + data)
    assert u.position() == (1234, 0)
    assert u.health().extra["noise_bytes"] > 0


def test_async_code_mid_reply_and_stale_echo(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    h.sim.head.tilt.set_position(-77)
    tamper_next_reply(h.sim, lambda data: b"!P" + data)
    assert u.position() == (0, -77)
    tamper_next_reply(h.sim, lambda data: b"TO * 999\r\n" + data)      # someone else's echoed reply
    assert u.position() == (0, -77)
    assert u.health().extra["async_codes"] >= 1


def test_a_corrupted_reply_is_retried_after_a_resync(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    h.sim.head.pan.set_position(2000)
    state = tamper_next_reply(h.sim, lambda data: data.replace(b"*", b"\x8a"))   # the star lost
    assert u.position() == (2000, 0)
    assert state["done"]
    hl = u.health()
    assert hl.extra["retries"] >= 1 and hl.extra["resyncs"] >= 1
    assert hl.extra["confirming"]                          # the line is suspect: reads are now confirmed
    assert u.position() == (2000, 0)
    assert u.health().extra["confirmed_reads"] > 0


def test_a_dropped_digit_is_caught_by_confirmation(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h, confirm=True)
    u.open()
    h.sim.head.pan.set_position(1500)
    tamper_next_reply(h.sim, lambda data: data.replace(b"1500", b"150"))
    assert u.position() == (1500, 0)


def test_absolute_move_is_resent_when_its_reply_is_lost(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h, timeout=0.25)
    u.open()
    seen = tokens_seen(h.sim.engine)
    tamper_next_reply(h.sim, lambda data: b"")              # the "*" never arrives
    u.move_to(pan=600)
    assert seen.count(b"PP600") == 2
    assert u.wait(10) == (600, 0)


def test_relative_move_is_never_resent(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h, timeout=0.25)
    u.open()
    seen = tokens_seen(h.sim.engine)
    # 1. the unit did it but its reply was lost: the driver reads the target back, doesn't resend
    link = h.sim.links[-1]
    original = link.write
    drop = {"armed": False}

    def write(data):
        if drop["armed"]:
            drop["armed"] = False
            return
        original(data)

    link.write = write
    original_handle = h.sim.engine._handle

    def handle(token, *a):
        if token.raw.upper() == b"PO100":
            drop["armed"] = True
        return original_handle(token, *a)

    h.sim.engine._handle = handle
    u.move_by(pan=100)
    assert seen.count(b"PO100") == 1
    assert u.health().extra["relative_verified"] == 1
    assert u.wait(10) == (100, 0)

    # 2. the unit never got it (swallowed): a clear timeout, still not resent, nothing moved
    def swallow(token, *a):
        seen.append(token.raw.upper())
        if token.raw.upper() == b"PO-40":
            return None
        return original_handle(token, *a)

    h.sim.engine._handle = swallow
    with pytest.raises(CommandTimeout, match="not resent") as e:
        u.move_by(pan=-40)
    assert "target is still 100" in str(e.value)
    assert seen.count(b"PO-40") == 1
    assert h.sim.head.steps()[0] == pytest.approx(100)


def test_reconnect_after_the_link_drops(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    u.set_speed(pan=1500)
    u.move_to(400, 0)
    u.wait(10)
    h.sim.engine.echo = True                   # as if the unit was power-cycled while away
    h.sim.links[-1].close()                    # the device server drops the connection
    time.sleep(0.1)
    assert u.position() == (400, 0)            # reopened, modes re-set, state re-read
    assert u.t.reconnects == 1
    assert h.sim.engine.echo is False
    u.move_to(-400, 0)
    assert u.wait(10) == (-400, 0)
    assert u.speeds()["pan"] == 1500


def test_halt_after_a_drop_goes_out_before_the_bring_up(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    u.move_to(pan=3000)
    h.sim.links[-1].close()
    time.sleep(0.05)
    seen = tokens_seen(h.sim.engine)
    u.halt()
    assert seen[0] == b"H"                     # stopping first; ED, FT and the re-reads after
    assert u.wait(5)[0] < 3000
    assert seen[1:3] == [b"ED", b"FT"]


def test_moves_complete_through_repeated_disconnects(start_sim, units):
    h = start_sim("flir-ptu", "tcp", faults={"disconnect_after_s": 0.7})
    u = units(h, timeout=0.3)
    u.open()
    done = 0
    end = time.monotonic() + 12
    for target in [300, -300, 150, -150, 0, 50]:
        while time.monotonic() < end:
            try:
                u.move_to(pan=target)
                if u.wait(5)[0] == target:
                    done += 1
                    break
            except (UnavailableError, CommandTimeout):
                continue
    assert done == 6
    assert u.t.reconnects >= 2
    assert h.sim.head.steps()[0] == pytest.approx(50)


def test_noisy_line_queries_answer_right_or_fail_clearly(start_sim, units):
    h = start_sim("flir-ptu", "tcp", faults={"drop_rate": 0.01, "corrupt_rate": 0.01}, seed=7)
    u = units(h, timeout=0.3)
    u.open()
    h.sim.head.pan.set_position(2345)
    h.sim.head.tilt.set_position(-456)
    right = 0
    for _ in range(40):
        try:
            pos = u.position()
        except PanTiltError:
            continue                           # a clear failure is allowed; a wrong answer is not
        assert pos == (2345, -456)
        right += 1
    assert right >= 36
    assert u.health().extra["confirming"]      # the corruption was noticed: reads are confirmed


def test_address_selects_the_unit(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    h.sim.engine.unit_id = 7
    u = units(h, address=7)
    u.open()
    assert u.position() == (0, 0)
    u.close()
    other = units(h, address=3, timeout=0.15, retries=0)
    with pytest.raises(CommandTimeout):
        other.open()


def test_halt_from_another_thread_stops_a_move(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    u.move_to(pan=3000)
    result = {}
    waiter = threading.Thread(target=lambda: result.setdefault("pos", u.wait(10)))
    waiter.start()
    time.sleep(0.3)
    u.halt()
    waiter.join(5)
    assert 0 < result["pos"][0] < 2900
    assert not h.sim.head.moving()


def test_closed_unit_refuses(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    u.close()
    with pytest.raises(UnavailableError, match="closed"):
        u.position()


def test_motion_reads_targets_before_positions_once(start_sim, units):
    # the service polls with motion(): one round of four queries, the positions last, so that
    # "stopped" always comes with the final position
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    seen = tokens_seen(h.sim.engine)
    u.move_to(600, 0)
    while True:
        del seen[:]
        moving, pos = u.motion()
        assert [t.strip() for t in seen] == [b"PO", b"TO", b"PP", b"TP"]
        if not moving:
            break
    assert pos == (600, 0) and h.sim.head.steps() == (pytest.approx(600), pytest.approx(0))
    u.velocity(400, 0)
    del seen[:]
    assert u.motion()[0] is True and [t.strip() for t in seen] == [b"PD", b"TD", b"PP", b"TP"]
    u.halt()
    while u.motion()[0]:
        pass
    assert u.motion()[1][0] == pytest.approx(h.sim.head.steps()[0], abs=0.5)   # the unit reports whole steps
