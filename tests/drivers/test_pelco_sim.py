"""Raw-byte conformance of the simulated Pelco-D unit, over a real TCP socket (and a pty).

The bytes come from reference/protocols.md 5.2; the simulated head is the
rig ``drivers/sim/rigs/pelco-d.toml`` (address 1, pan [-17000, 17000],
tilt [-4500, 3000], 10000 steps/s, 20000 steps/s^2).
"""

from __future__ import annotations

import os
import select
import socket
import time

import pytest

from drivers.pelco_d import codec as c
from drivers.sim.rig import load_rig

from tests.conftest import RIGS

from drivers.sim.simulator import Simulator


def h(s: str) -> bytes:
    return bytes.fromhex(s)


class Sim:
    """The simulated unit under test: its head (truth), its engine and a TCP address."""

    def __init__(self, rig):
        self._sim = Simulator(rig)
        self.head, self.engine = self._sim.head, self._sim.engine
        self.address = self._sim.start_tcp("127.0.0.1", 0)

    def start_pty(self):
        return self._sim.start_pty()

    def close(self):
        self._sim.close()


class Raw:
    """A raw byte client: send frames, read exact replies, assert silence."""

    def __init__(self, sock=None, fd=None):
        self.sock, self.fd = sock, fd
        self.buf = bytearray()

    def send(self, data: bytes):
        if self.sock is not None:
            self.sock.sendall(data)
        else:
            os.write(self.fd, data)

    def _recv(self, timeout):
        src = self.sock if self.sock is not None else self.fd
        r, _, _ = select.select([src], [], [], timeout)
        if not r:
            return b""
        return self.sock.recv(4096) if self.sock is not None else os.read(self.fd, 4096)

    def recv(self, n: int, timeout: float = 2.0) -> bytes:
        end = time.monotonic() + timeout
        while len(self.buf) < n:
            left = end - time.monotonic()
            if left <= 0:
                break
            self.buf += self._recv(left)
        out, self.buf = bytes(self.buf[:n]), self.buf[n:]
        return out

    def silent(self, seconds: float = 0.3) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.buf += self._recv(max(0.0, end - time.monotonic()))
        return not self.buf

    def ask(self, frame: bytes, n: int) -> bytes:
        self.send(frame)
        return self.recv(n)

    def pan(self, address: int = 1) -> int:
        r = self.ask(c.query_pan(address), 7)
        used, f = c.decode_extended_reply(r, address, c.PAN_REPLY)
        assert f is not None, r.hex(" ")
        return c.pan_from_wire(f.value)

    def tilt(self, address: int = 1) -> int:
        r = self.ask(c.query_tilt(address), 7)
        used, f = c.decode_extended_reply(r, address, c.TILT_REPLY)
        assert f is not None, r.hex(" ")
        return c.AxisConvention().steps_from_wire(f.value)


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIGS / "pelco-d.toml")


@pytest.fixture
def sim(rig):
    s = Sim(rig)
    yield s
    s.close()


@pytest.fixture
def raw(sim):
    sock = socket.create_connection(sim.address, timeout=2)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    yield Raw(sock)
    sock.close()


def _wait_idle(sim, timeout=5.0):
    assert sim.head.wait_idle(timeout)


# -- the tests -----------------------------------------------------------------------------

def test_queries_at_rest_give_the_reference_bytes(raw):
    assert raw.ask(h("FF 01 00 51 00 00 52"), 7) == h("FF 01 00 59 00 00 5A")
    assert raw.ask(h("FF 01 00 53 00 00 54"), 7) == h("FF 01 00 5B 00 00 5C")


def test_absolute_pan_move_and_query(sim, raw):
    assert raw.ask(h("FF 01 00 4B 23 28 97"), 4) == h("FF 01 00 97")      # general reply, alarm 0
    _wait_idle(sim)
    assert raw.ask(h("FF 01 00 51 00 00 52"), 7) == h("FF 01 00 59 23 28 A5")
    assert sim.head.steps()[0] == pytest.approx(9000)


def test_tilt_wraps_negative_and_refuses_beyond_limits(sim, raw):
    # -15.00 degrees is 36000 - 1500 = 34500 = 0x86C4 on the wire
    assert raw.ask(c.set_tilt_position(1, 34500), 4) == c.general_reply(1, c.Command(1, 0, 0x4D, 0x86, 0xC4).checksum)
    _wait_idle(sim)
    assert sim.head.steps()[1] == pytest.approx(-1500)
    assert raw.ask(c.query_tilt(1), 7) == c.position_reply(1, c.TILT_REPLY, 34500)
    # 45.00 (the reference's example) is beyond this rig's +30.00: refused with alarm 0x01, no motion
    assert raw.ask(h("FF 01 00 4D 11 94 F3"), 4) == h("FF 01 01 F4")
    time.sleep(0.1)
    assert not sim.head.moving() and sim.head.steps()[1] == pytest.approx(-1500)


def test_pan_beyond_limits_refused(sim, raw):
    # 180.00 degrees: wire 18000 reads as +18000 or -18000, both beyond +-17000
    assert raw.ask(c.set_pan_position(1, 18000), 4)[2] == 0x01
    time.sleep(0.05)
    assert not sim.head.moving()
    # -90.00 = 27000 on the wire is inside: it goes negative
    assert raw.ask(c.set_pan_position(1, 27000), 4)[2] == 0x00
    _wait_idle(sim)
    assert sim.head.steps()[0] == pytest.approx(-9000)
    assert raw.pan() == -9000


def test_bad_checksum_is_ignored(sim, raw):
    bad = bytearray(h("FF 01 00 4B 23 28 97"))
    bad[6] ^= 0x01
    raw.send(bytes(bad))
    assert raw.silent(0.3)
    assert not sim.head.moving() and sim.head.steps() == (0.0, 0.0)
    # obs-ptz's sum % 100 checksum: down-right at 0x3F sent as ...2D, the unit must not move
    raw.send(h("FF 01 00 12 3F 3F 2D"))
    assert raw.silent(0.3)
    assert sim.head.steps() == (0.0, 0.0)
    assert raw.ask(c.query_pan(1), 7) == h("FF 01 00 59 00 00 5A")      # still in sync


def test_other_address_is_ignored(sim, raw):
    raw.send(c.set_pan_position(2, 9000))
    raw.send(c.query_pan(2))
    raw.send(c.right(2, 0x3F))
    assert raw.silent(0.3)
    assert sim.head.steps() == (0.0, 0.0) and not sim.head.moving()
    assert sim.engine.ignored == 3


def test_garbage_then_frame_resyncs(raw):
    raw.send(h("00 FF 13 FF 01 00 51") + c.query_pan(1))
    assert raw.recv(7) == h("FF 01 00 59 00 00 5A")
    assert raw.silent(0.2)


def test_queries_during_a_move_report_intermediate_positions(sim, raw):
    assert raw.ask(c.set_pan_position(1, 15000), 4) == c.general_reply(1, c.Command(1, 0, 0x4B, 0x3A, 0x98).checksum)
    seen = []
    t0 = time.monotonic()
    while sim.head.moving() and time.monotonic() - t0 < 5:
        seen.append(raw.pan())
    _wait_idle(sim)
    seen.append(raw.pan())
    inner = [p for p in seen if 0 < p < 15000]
    # 15000 steps at 10000 steps/s, 20000 steps/s^2 take 2.0 s; 14 bytes a query at 9600 baud
    assert len(inner) >= 10, seen
    assert seen == sorted(seen) and seen[-1] == 15000


def test_speed_move_and_stop(sim, raw):
    assert raw.ask(c.right(1, 0x20), 4) == h("FF 01 00 23")
    time.sleep(0.4)
    pan, tilt = sim.head.steps()
    v = sim.head.pan.state()[1]
    assert v == pytest.approx(5000)                 # 0x20 / 0x40 of 10000 steps/s
    assert pan > 1000 and tilt == 0
    assert raw.ask(c.down(1, 0x10), 4) == c.general_reply(1, c.Command(1, 0, 0x10, 0, 0x10).checksum)
    time.sleep(0.3)
    assert sim.head.pan.state()[1] == pytest.approx(0) and sim.head.tilt.state()[1] == pytest.approx(-2500)
    assert raw.ask(h("FF 01 00 00 00 00 01"), 4) == h("FF 01 00 01")
    _wait_idle(sim, 2)
    p1 = raw.pan()
    time.sleep(0.2)
    assert raw.pan() == p1


def test_presets(sim, raw):
    assert raw.ask(c.set_pan_position(1, 3000), 4)[2] == 0
    assert raw.ask(c.set_tilt_position(1, 2000), 4)[2] == 0
    _wait_idle(sim)
    assert raw.ask(h("FF 01 00 03 00 01 05"), 4) == h("FF 01 00 05")     # set preset 1
    assert raw.ask(c.set_pan_position(1, 0), 4)[2] == 0
    assert raw.ask(c.set_tilt_position(1, 0), 4)[2] == 0
    _wait_idle(sim)
    assert raw.ask(h("FF 01 00 07 00 01 09"), 4) == h("FF 01 00 09")     # go to preset 1
    time.sleep(0.05)
    assert sim.head.moving()
    _wait_idle(sim)
    assert (raw.pan(), raw.tilt()) == (3000, 2000)
    assert raw.ask(h("FF 01 00 05 00 01 07"), 4) == h("FF 01 00 07")     # clear preset 1
    assert raw.ask(c.set_pan_position(1, 0), 4)[2] == 0
    _wait_idle(sim)
    assert raw.ask(c.goto_preset(1, 1), 4)[2] == 0                        # forgotten: no motion
    time.sleep(0.1)
    assert not sim.head.moving() and raw.pan() == 0
    # 0x22: go to pan zero, from wherever
    raw.ask(c.set_pan_position(1, 1000), 4)
    _wait_idle(sim)
    assert raw.ask(h("FF 01 00 07 00 22 2A"), 4) == h("FF 01 00 2A")
    _wait_idle(sim)
    assert raw.pan() == 0


def test_set_zero_and_remote_reset(sim, raw):
    raw.ask(c.set_pan_position(1, 1000), 4)
    _wait_idle(sim)
    assert raw.ask(c.set_zero(1), 4) == h("FF 01 00 4A")
    assert raw.pan() == 0 and sim.head.steps()[0] == pytest.approx(1000)     # a coordinate shift only
    raw.ask(c.set_pan_position(1, c.wire_from_pan(-500)), 4)
    raw.ask(c.set_tilt_position(1, 1000), 4)
    _wait_idle(sim)
    assert sim.head.steps()[0] == pytest.approx(500) and raw.pan() == -500
    assert raw.ask(c.remote_reset(1), 4) == h("FF 01 00 10")
    _wait_idle(sim)
    assert (raw.pan(), raw.tilt()) == (0, 0)


def test_state_survives_reconnect(sim):
    for _ in range(2):
        with socket.create_connection(sim.address, timeout=2) as s:
            r = Raw(s)
            r.ask(c.set_preset(1, 7), 4)
            assert r.ask(c.query_pan(1), 7) == h("FF 01 00 59 00 00 5A")
    assert 7 in sim.engine.presets


def test_over_a_pty(sim):
    import termios
    import tty
    path = sim.start_pty()
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        tty.setraw(fd)
        termios.tcflush(fd, termios.TCIOFLUSH)
        r = Raw(fd=fd)
        assert r.ask(h("FF 01 00 4B 23 28 97"), 4) == h("FF 01 00 97")
        bad = bytearray(c.query_pan(1))
        bad[6] ^= 0xFF
        r.send(bytes(bad) + c.query_pan(9))
        assert r.silent(0.3)
        _wait_idle(sim)
        assert r.ask(h("FF 01 00 51 00 00 52"), 7) == h("FF 01 00 59 23 28 A5")
    finally:
        os.close(fd)


# -- how the unit counts and answers: the rig's [head.options] -------------------------------

def options_sim(**options):
    from tests.drivers.conftest import build_rig
    return Sim(build_rig("pelco-d", options=options))


def connect(s: Sim) -> Raw:
    sock = socket.create_connection(s.address, timeout=2)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return Raw(sock)


@pytest.mark.parametrize("options, pan_wire, tilt_wire", [
    ({}, 500, 36000 - 300),
    ({"pan_direction": -1}, 36000 - 500, 36000 - 300),
    ({"tilt_direction": -1}, 500, 300),               # "up" is negative on the wire: +10 deg sent as -10
    ({"tilt_convention": "offset"}, 500, 9000 - 300),
    ({"tilt_convention": "offset", "tilt_offset": 4500, "tilt_direction": -1}, 500, 4500 + 300),
])
def test_the_rigs_options_decide_the_wire_values(options, pan_wire, tilt_wire):
    s = options_sim(**options)
    raw = connect(s)
    try:
        # the head is truly at pan +500, tilt -300 (steps grow with right 0x02 / up 0x08)
        s.head.pan.set_position(500)
        s.head.tilt.set_position(-300)
        assert raw.ask(c.query_pan(1), 7) == c.position_reply(1, c.PAN_REPLY, pan_wire)
        assert raw.ask(c.query_tilt(1), 7) == c.position_reply(1, c.TILT_REPLY, tilt_wire)
        # and a position command in the same wire terms goes there: the wire's negation is pan -500
        raw.ask(c.set_pan_position(1, 36000 - pan_wire), 4)
        _wait_idle(s)
        assert s.head.steps()[0] == pytest.approx(-500)
        # speed bits keep their sense whatever the counting: right still grows the steps
        raw.ask(c.right(1, 0x10), 4)
        time.sleep(0.2)
        raw.ask(c.stop(1), 4)
        _wait_idle(s)
        assert s.head.steps()[0] > -500
    finally:
        raw.sock.close()
        s.close()


@pytest.mark.parametrize("replies, answers_query, answers_command", [
    (False, False, False), ("extended-only", True, False), (True, True, True)])
def test_a_unit_that_answers_less_still_acts(replies, answers_query, answers_command):
    s = options_sim(replies=replies)
    raw = connect(s)
    try:
        raw.send(c.set_pan_position(1, 1000))
        assert (raw.recv(4, timeout=0.3) == c.general_reply(1, c.set_pan_position(1, 1000)[6])) is answers_command
        _wait_idle(s)
        assert s.head.steps()[0] == pytest.approx(1000)        # it moved all the same
        raw.buf.clear()
        raw.send(c.query_pan(1))
        assert (raw.recv(7, timeout=0.3) == c.position_reply(1, c.PAN_REPLY, 1000)) is answers_query
    finally:
        raw.sock.close()
        s.close()
