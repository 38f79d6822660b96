"""The FLIR PTU driver follows the unit's limit mode (``L``: factory, user, disabled).

Against the simulated unit over a real TCP socket. The modes are set by raw
commands on the wire before the driver connects, as an operator's terminal (or
a previous program) would leave a real unit; the engine keeps them across
connections as a real unit does.
"""

from __future__ import annotations

import socket
import time

import pytest

from drivers.errors import LimitError
from drivers.flir_ptu.unit import FlirPtuUnit
from drivers.transport import Transport


def send_raw(handle, *commands: bytes) -> list[bytes]:
    """Send commands one at a time on a fresh connection (echo on, verbose: power-up modes) and
    return each reply line."""
    host, port = handle.url.removeprefix("socket://").rsplit(":", 1)
    replies = []
    with socket.create_connection((host, int(port)), timeout=2) as s:
        for c in commands:
            s.sendall(c + b" ")
            buf = b""
            while not buf.endswith(b"\r\n"):
                buf += s.recv(4096)
            replies.append(buf)
    time.sleep(0.05)          # the simulator notices the close before the driver connects
    return replies


@pytest.fixture
def units():
    made = []

    def make(handle, timeout=0.4) -> FlirPtuUnit:
        u = FlirPtuUnit(Transport(handle.url, baudrate=handle.rig.head.baudrate, timeout=timeout))
        made.append(u)
        return u

    yield make
    for u in made:
        u.close()


def test_user_limits_are_read_and_a_two_axis_move_outside_them_moves_nothing(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    replies = send_raw(h, b"PNU-1000", b"PXU1000", b"TNU-300", b"TXU200", b"LU", b"L")
    assert all(b"*" in r for r in replies), replies
    assert b"USER" in replies[-1]
    u = units(h)
    u.open()

    # pan inside, tilt outside the user limits (inside the factory ones): refused, nothing moves
    try:
        u.move_to(pan=800, tilt=400)
    except LimitError as e:
        refusal = e
    else:
        refusal = None
    time.sleep(0.3)
    assert h.sim.head.steps() == (0.0, 0.0), "the head moved although the move was refused"
    assert not h.sim.head.moving()
    assert refusal is not None
    assert "user limits [-300, 200]" in str(refusal) and "tilt" in str(refusal)
    assert refusal.axis == "tilt" and refusal.requested == 400 and refusal.limits == (-300, 200)
    assert u.limits().pan == (-1000, 1000) and u.limits().tilt == (-300, 200)
    assert u.health().extra["limit_mode"] == "U"

    # inside both: it goes
    u.move_to(pan=800, tilt=150)
    assert u.wait(10) == (800, 150)


def test_limit_mode_is_re_read_after_a_reconnect(start_sim, units):
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    assert u.limits().tilt == (-907, 604)
    # while the link is down someone puts the unit in user-limit mode
    for link in list(h.sim.links):
        link.close()
    time.sleep(0.1)
    send_raw(h, b"TNU-100", b"TXU100", b"LU")
    # the next commands find the link gone, reopen it and redo the bring-up before anything else
    deadline = time.monotonic() + 5
    while u.limits().tilt != (-100, 100) and time.monotonic() < deadline:
        try:
            u.position()
        except Exception:
            pass
        time.sleep(0.05)
    with pytest.raises(LimitError):
        u.move_to(pan=10, tilt=300)
    time.sleep(0.2)
    assert h.sim.head.steps() == (0.0, 0.0), "the head moved although the move was refused"
    assert u.limits().tilt == (-100, 100) and u.health().extra["limit_mode"] == "U"


def test_limits_disabled_keep_the_factory_range_and_refuse_velocity_past_it(start_sim, units):
    h = start_sim("flir-ptu", "tcp", pan_limits=[-300, 300], tilt_limits=[-200, 150])
    send_raw(h, b"LD")
    u = units(h)
    u.open()
    assert u.limits().pan == (-300, 300) and u.limits().tilt == (-200, 150)
    with pytest.raises(LimitError, match="factory range"):
        u.move_to(pan=400, tilt=0)
    time.sleep(0.2)
    assert h.sim.head.steps() == (0.0, 0.0)
    u.move_to(pan=300)
    assert u.wait(10)[0] == 300
    # at the factory limit: further out is refused (only the hard stop would end it), inward goes
    with pytest.raises(LimitError, match="factory pan limit 300") as e:
        u.velocity(pan=200)
    assert e.value.axis == "pan"
    time.sleep(0.2)
    assert h.sim.head.steps()[0] == pytest.approx(300)
    u.velocity(pan=-200)
    time.sleep(0.3)
    assert h.sim.head.steps()[0] < 290
    u.halt()
    assert u.health().extra["limit_mode"] == "D"


# --------------------------------------------------------------------------- the unit's own limit-hit codes
def test_a_limit_hit_under_back_to_back_polling_is_one_notice_with_axis_and_side(start_sim, units):
    h = start_sim("flir-ptu", "tcp", pan_limits=[-300, 300], tilt_limits=[-200, 150])
    send_raw(h, b"LD")
    u = units(h)
    heard = []
    u.on_notice = heard.append
    u.open()
    u.move_to(pan=300)                          # with limits off, the factory limit is the hard stop
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:          # poll without pause, as a host at full rate does
        u.position()
    got = u.notices()
    assert [(n.kind, n.axis, n.side, n.code) for n in got] == [("limit_hit", "pan", "max", "!P")]
    assert heard == got and 250 < got[0].position <= 300    # the last position read before the code
    assert u.notices() == []                    # handed over once
    u.move_to(tilt=-200)
    assert u.wait(5)[1] == -200
    time.sleep(0.1)
    u.position()
    assert [(n.axis, n.side, n.code) for n in u.notices()] == [("tilt", "min", "!T")]
    assert u.health().extra["limit_hits"] == 2


def test_a_limit_hit_waiting_in_the_input_is_not_flushed_away(start_sim, units):
    """The code comes while the host is quiet; the flush before the next command must not lose it."""
    h = start_sim("flir-ptu", "tcp", pan_limits=[-300, 300], tilt_limits=[-200, 150])
    send_raw(h, b"LD")
    u = units(h)
    u.open()
    u.velocity(pan=-1000)                       # velocity mode: on to the hard stop at -300
    assert h.sim.head.wait_idle(3)
    time.sleep(0.15)                            # the !P is sent now, and waits unread at the host
    u.halt()
    assert [(n.kind, n.axis, n.side) for n in u.notices()] == [("limit_hit", "pan", "min")]


def test_a_limit_hit_inside_a_reply_line_is_a_notice(start_sim, units):
    from tests.drivers.test_flir_unit import tamper_next_reply
    h = start_sim("flir-ptu", "tcp")
    u = units(h)
    u.open()
    h.sim.head.pan.set_position(3090)
    u.position()
    tamper_next_reply(h.sim, lambda data: data[:1] + b"!P" + data[1:])     # "*!P 3090\r\n"
    assert u.position() == (3090, 0)
    assert [(n.axis, n.side) for n in u.notices()] == [("pan", "max")]     # nearer limit: never sent either way


def test_a_resets_limit_search_is_no_notice(start_sim, units):
    h = start_sim("flir-ptu", "tcp", pan_limits=[-300, 300], tilt_limits=[-200, 150])
    u = units(h)
    u.open()
    assert u.reset() == (0, 0)
    assert u.notices() == [] and u.health().extra["limit_hits"] == 0
