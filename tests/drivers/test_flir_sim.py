"""Raw-byte conformance of the simulated FLIR PTU, over a real TCP socket and a pty.

Expected bytes are those of reference/protocols.md 1.4 and 5.1 (D46 manual
strings); the head is the rig ``ptu-d46.toml`` (limits pan +-3090, tilt
-907..604, 3000 steps/s, 6000 steps/s^2, 185.1428"), shrunk where a test
drives to the limits so that it stays quick.
"""

from __future__ import annotations

import os
import select
import socket
import time

import pytest

from drivers.flir_ptu import codec
from drivers.sim.flir_engine import BANNER


class Raw:
    """A raw client on a socket or a pty fd: send bytes, read up to a marker, check silence."""

    def __init__(self, sock=None, fd=None):
        self.sock, self.fd = sock, fd
        self.buf = bytearray()

    def send(self, data: bytes) -> None:
        if self.sock is not None:
            self.sock.sendall(data)
        else:
            os.write(self.fd, data)

    def _recv(self, timeout: float) -> bytes:
        src = self.sock if self.sock is not None else self.fd
        r, _, _ = select.select([src], [], [], max(0.0, timeout))
        if not r:
            return b""
        return self.sock.recv(4096) if self.sock is not None else os.read(self.fd, 4096)

    def until(self, marker: bytes = b"\r\n", timeout: float = 3.0) -> bytes:
        end = time.monotonic() + timeout
        while marker not in self.buf:
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {marker!r} within {timeout} s; got {bytes(self.buf)!r}")
            self.buf += self._recv(left)
        i = self.buf.index(marker) + len(marker)
        out, self.buf = bytes(self.buf[:i]), self.buf[i:]
        return out

    def ask(self, data: bytes, timeout: float = 3.0) -> bytes:
        self.send(data)
        return self.until(b"\r\n", timeout)

    def silent(self, seconds: float = 0.3) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.buf += self._recv(end - time.monotonic())
        return not self.buf

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        else:
            os.close(self.fd)


@pytest.fixture
def connect():
    opened = []

    def _connect(handle) -> Raw:
        if handle.transport == "tcp":
            host, port = handle.url.removeprefix("socket://").rsplit(":", 1)
            raw = Raw(sock=socket.create_connection((host, int(port)), timeout=2))
        else:
            import tty
            fd = os.open(handle.url, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(fd)
            raw = Raw(fd=fd)
        opened.append(raw)
        return raw

    yield _connect
    for raw in opened:
        raw.close()


@pytest.fixture(params=["tcp", "pty"])
def unit(request, start_sim, connect):
    """(client, sim handle) for the D46 rig, over TCP and over a pty."""
    handle = start_sim("flir-ptu", request.param)
    return connect(handle), handle


@pytest.fixture
def tcp_unit(start_sim, connect):
    handle = start_sim("flir-ptu", "tcp")
    return connect(handle), handle


def small_rig(start_sim, transport="tcp"):
    return start_sim("flir-ptu", transport, pan_limits=[-300, 300], tilt_limits=[-200, 150])


def true_steps(handle):
    return handle.sim.head.steps()


# --------------------------------------------------------------------------- defaults: echo on, verbose
def test_power_up_modes_are_echo_and_verbose(unit):
    raw, _ = unit
    assert raw.ask(b"PP ") == b"PP * Current Pan position is 0\r\n"
    assert raw.ask(b"E ") == b"E * Echoing ON\r\n"
    assert raw.ask(b"F ") == b"F * ASCII verbose mode\r\n"
    assert raw.ask(b"L ") == b"L * Limit bounds are ENABLED (soft limits enabled)\r\n"
    assert raw.ask(b"C ") == b"C * Independent speed control mode\r\n"


@pytest.mark.parametrize("cmd, reply", [
    (b"PR ", b"PR * 185.1428 seconds arc per Pan position\r\n"),
    (b"TR ", b"TR * 185.1428 seconds arc per Tilt position\r\n"),
    (b"PN ", b"PN * Minimum Pan position is -3090\r\n"),
    (b"PX ", b"PX * Maximum Pan position is 3090\r\n"),
    (b"TN ", b"TN * Minimum Tilt position is -907\r\n"),
    (b"TX ", b"TX * Maximum Tilt position is 604\r\n"),
    (b"PU ", b"PU * Maximum Pan speed is 3000 positions/sec\r\n"),
    (b"PL ", b"PL * Minimum Pan speed is 31 positions/sec\r\n"),
    (b"PB ", b"PB * Current Pan base speed is 1000 positions/sec\r\n"),
    (b"PA ", b"PA * Pan acceleration is 6000 positions/sec^2\r\n"),
    (b"TS ", b"TS * Target Tilt speed is 3000 positions/sec\r\n"),
    (b"TO ", b"TO * Target Tilt position is 0\r\n"),
    (b"U ", b"U * Unit ID is 0\r\n"),
])
def test_verbose_queries(tcp_unit, cmd, reply):
    raw, _ = tcp_unit
    assert raw.ask(cmd) == reply


def test_terse_and_echo_off(unit):
    raw, _ = unit
    assert raw.ask(b"ED ") == b"ED *\r\n"                # echoed: echo was on when it came in
    assert raw.ask(b"FT ") == b"*\r\n"
    assert raw.ask(b"PP ") == b"* 0\r\n"
    assert raw.ask(b"PR ") == b"* 185.1428\r\n"
    assert raw.ask(b"TN ") == b"* -907\r\n"
    assert raw.ask(b"PU ") == b"* 3000\r\n"
    assert raw.ask(b"E ") == b"* Echoing OFF\r\n"
    assert raw.ask(b"F ") == b"* ASCII terse mode\r\n"
    assert raw.ask(b"EE ") == b"*\r\n"
    assert raw.ask(b"PP ") == b"PP * 0\r\n"


def test_input_is_case_insensitive_and_cr_lf_delimit(tcp_unit):
    raw, _ = tcp_unit
    raw.send(b"ed\rft\n")
    assert raw.until() == b"ed\r*\r\n"
    assert raw.until() == b"*\r\n"
    assert raw.ask(b"tx\r") == b"* 604\r\n"
    assert raw.ask(b"  \r\n  Px   ") == b"* 3090\r\n"        # empty tokens are nothing


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize("cmd, reply", [
    (b"PP3200 ", b"PP3200 ! Maximum allowable Pan position is 3090\r\n"),
    (b"PP-3091 ", b"PP-3091 ! Minimum allowable Pan position is -3090\r\n"),
    (b"TP-1000 ", b"TP-1000 ! Minimum allowable Tilt position is -907\r\n"),
    (b"TP605 ", b"TP605 ! Maximum allowable Tilt position is 604\r\n"),
    (b"PO3091 ", b"PO3091 ! Maximum allowable Pan position is 3090\r\n"),
    (b"PS3300 ", b"PS3300 ! Pan speed cannot exceed 3000 positions/sec\r\n"),
    (b"TS10 ", b"TS10 ! Motor speed cannot be less than 31 pos/sec\r\n"),
    (b"PL20 ", b"PL20 ! Motor speed cannot be less than 31 pos/sec\r\n"),
    (b"PU5000 ", b"PU5000 ! Pan speed cannot exceed 3000 positions/sec\r\n"),
    (b"XYZ ", b"XYZ ! Illegal Command Entered\r\n"),
    (b"A5 ", b"A5 ! Illegal Command Entered\r\n"),
    (b"PPabc ", b"PPabc ! Illegal Position argument\r\n"),
])
def test_error_replies_and_nothing_moves(tcp_unit, cmd, reply):
    raw, handle = tcp_unit
    assert raw.ask(cmd) == reply
    assert raw.ask(b"PO ") == b"PO * Target Pan position is 0\r\n"
    assert raw.ask(b"TO ") == b"TO * Target Tilt position is 0\r\n"
    assert not handle.sim.head.moving()
    assert true_steps(handle) == (0.0, 0.0)


def test_refused_move_keeps_the_previous_target(unit):
    raw, handle = unit
    raw.ask(b"ED ")
    assert raw.ask(b"PP500 ") == b"*\r\n"
    assert raw.ask(b"PP4000 ") == b"! Maximum allowable Pan position is 3090\r\n"
    assert raw.ask(b"PO ") == b"* Target Pan position is 500\r\n"
    assert handle.sim.head.wait_idle(3)
    assert true_steps(handle)[0] == pytest.approx(500)


def test_user_limits(tcp_unit):
    raw, handle = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    assert raw.ask(b"PXU100 ") == b"*\r\n"
    assert raw.ask(b"PXU4000 ") == b"! Maximum allowable Pan position is 3090\r\n"
    assert raw.ask(b"PXU ") == b"* 100\r\n"
    assert raw.ask(b"PP200 ") == b"*\r\n"                   # factory limits still in force
    assert raw.ask(b"LU ") == b"*\r\n"
    assert raw.ask(b"L ") == b"* Limit bounds are USER DEFINED (user limits enabled)\r\n"
    assert raw.ask(b"PP150 ") == b"! Maximum allowable Pan position is 100\r\n"
    assert raw.ask(b"PO ") == b"* 200\r\n"


def test_limits_disabled_run_to_the_hard_stop_and_say_so(start_sim, connect):
    handle = small_rig(start_sim)
    raw = connect(handle)
    raw.ask(b"ED ")
    assert raw.ask(b"LD ") == b"*\r\n"
    assert raw.ask(b"PP1000 ") == b"*\r\n"                  # accepted with limits off...
    assert raw.until(b"!P", timeout=3) == b"!P"             # ...and the hard stop answers, unsolicited
    assert true_steps(handle)[0] == pytest.approx(300)


@pytest.mark.parametrize("transport", ["tcp", "pty"])
def test_limit_hit_code_comes_under_back_to_back_polling(start_sim, connect, transport):
    """A real unit sends ``!P`` when the axis hits its stop, before its next reply: a host that
    polls without pause (the line never idle) still gets it, once."""
    handle = small_rig(start_sim, transport)
    raw = connect(handle)
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"LD ")
    assert raw.ask(b"PP1000 ") == b"*\r\n"
    lines = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:                      # the move takes ~0.45 s; poll well past the stop
        lines.append(raw.ask(b"PP "))
    assert b"".join(lines).count(b"!P") == 1, lines
    hit = next(i for i, line in enumerate(lines) if line.startswith(b"!P"))
    values = [codec.decode(line.removeprefix(b"!P"))[1].int for line in lines]
    assert values[hit] == 300 and all(v == 300 for v in values[hit:])
    assert sum(v == 300 for v in values[:hit]) <= 2, values    # sent as it happens, not after a quiet spell
    assert b"T" not in b"".join(lines).replace(b"!P", b"")        # no tilt code: tilt never moved


def test_limit_hit_code_is_not_lost_to_a_command_that_arrives_first(start_sim, connect):
    """Commands queued back to back, the last (``LE``) arriving after the stop: the ``!P`` goes
    out before the reply to the command that follows the hit, and LE does not swallow it."""
    handle = small_rig(start_sim)
    raw = connect(handle)
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"LD ")
    raw.send(b"PP1000 " + b"PP " * 200 + b"LE ")
    out = bytearray()
    while out.count(b"\r\n") < 202:
        out += raw.until(b"\r\n", timeout=5)
    assert raw.silent(0.3)
    assert out.count(b"!P") == 1, bytes(out)
    assert out.endswith(b"*\r\n") and out.index(b"!P") < len(out) - 3
    assert true_steps(handle)[0] == pytest.approx(300)


# --------------------------------------------------------------------------- motion
def test_query_during_a_move_gives_the_intermediate_position(unit):
    raw, handle = unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    t0 = time.monotonic()
    assert raw.ask(b"PP3000 ") == b"*\r\n"
    mids = []
    while time.monotonic() - t0 < 0.6:
        mids.append(codec.decode(raw.ask(b"PP "))[1].int)
    assert len(mids) > 3 and 0 <= mids[0] < mids[-1] < 3000      # moving, monotonic
    assert mids == sorted(mids)
    assert raw.ask(b"PO ") == b"* 3000\r\n"                  # the PO query is the target
    raw.send(b"A ")
    assert raw.until(timeout=5) == b"*\r\n"
    took = time.monotonic() - t0
    expected = handle.sim.head.pan.duration(3000)            # 1.5 s at 3000 steps/s, 6000 steps/s^2
    assert expected - 0.05 < took < expected + 0.5
    assert not handle.sim.head.moving()
    assert raw.ask(b"PP ") == b"* 3000\r\n"


def test_await_blocks_the_line(tcp_unit):
    raw, _ = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"TP600 ")
    t0 = time.monotonic()
    raw.send(b"A PP TP ")
    assert raw.until() == b"*\r\n"
    t_await = time.monotonic() - t0
    assert raw.until() == b"* 0\r\n"                         # queued behind A
    assert raw.until() == b"* 600\r\n"                       # ...and answered only after the move
    assert t_await > 0.3


def test_commands_typed_ahead_are_answered_in_order_and_a_halt_behind_them_acts_on_arrival(tcp_unit):
    raw, handle = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"PP2500 ")
    link = handle.sim.links[-1]
    sent_at_halt = []
    real = handle.sim.head.pan.halt

    def halt():
        sent_at_halt.append(link.bytes_out)
        return real()
    handle.sim.head.pan.halt = halt
    before = link.bytes_out
    # eight queries then H in one write: at 9600 baud H is in after ~27 ms, the eight replies take ~70 ms
    raw.send(b"PO TO PR TR PN TN PX TX H ")
    replies = [raw.until() for _ in range(8)]
    assert replies == [b"* 2500\r\n", b"* 0\r\n", b"* 185.1428\r\n", b"* 185.1428\r\n", b"* -3090\r\n",
                       b"* -907\r\n", b"* 3090\r\n", b"* 604\r\n"]
    assert raw.until() == b"*\r\n"                           # the halt's, after theirs
    # the unit sends from a buffer: the halt ran while the queries' replies were still going out
    assert sent_at_halt and sent_at_halt[0] - before < sum(map(len, replies)), (sent_at_halt, before)


def test_offset_moves_add_to_the_target(tcp_unit):
    raw, handle = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"PP1000 ")
    assert raw.ask(b"PO-50 ") == b"*\r\n"
    assert raw.ask(b"PO-50 ") == b"*\r\n"
    assert raw.ask(b"PO ") == b"* 900\r\n"
    raw.send(b"A ")
    raw.until(timeout=5)
    assert true_steps(handle)[0] == pytest.approx(900)


def test_halt_stops_short_of_the_target(unit):
    raw, handle = unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"PP3000 ")
    raw.ask(b"TP-900 ")
    time.sleep(0.3)
    assert raw.ask(b"H ") == b"*\r\n"
    assert handle.sim.head.wait_idle(2)
    p, t = true_steps(handle)
    assert 0 < p < 2500 and -850 < t < 0
    assert raw.ask(b"PP ") == f"* {round(p)}\r\n".encode()
    time.sleep(0.2)
    assert true_steps(handle) == (p, t)


def test_per_axis_halt(tcp_unit):
    raw, handle = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"PP2000 ")
    raw.ask(b"TP500 ")
    time.sleep(0.1)
    raw.ask(b"HT ")
    assert handle.sim.head.wait_idle(3)
    p, t = true_steps(handle)
    assert p == pytest.approx(2000) and 0 < t < 500


def test_speed_and_acceleration_shape_the_move(tcp_unit):
    raw, handle = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    assert raw.ask(b"PS1000 ") == b"*\r\n"
    assert raw.ask(b"PA2000 ") == b"*\r\n"
    assert raw.ask(b"PS ") == b"* 1000\r\n"
    assert raw.ask(b"PA ") == b"* 2000\r\n"
    t0 = time.monotonic()
    raw.ask(b"PP1500 ")
    time.sleep(0.9)
    assert raw.ask(b"PD ") == b"* 1000\r\n"                  # cruising at the desired speed
    raw.send(b"A ")
    raw.until(timeout=5)
    took = time.monotonic() - t0
    assert 2.0 - 0.05 < took < 2.0 + 0.4                     # 1500/1000 + 1000/2000 s
    assert raw.ask(b"PS0 ") == b"! Motor speed cannot be less than 31 pos/sec\r\n"


def test_velocity_mode(tcp_unit):
    raw, handle = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    assert raw.ask(b"CV ") == b"*\r\n"
    assert raw.ask(b"C ") == b"* Pure Velocity speed control mode\r\n"
    assert raw.ask(b"PS-500 ") == b"*\r\n"
    time.sleep(0.4)
    assert raw.ask(b"PD ") == b"* -500\r\n"
    p1 = true_steps(handle)[0]
    assert p1 < -100
    assert raw.ask(b"PS0 ") == b"*\r\n"
    assert handle.sim.head.wait_idle(2)
    assert raw.ask(b"PS4000 ") == b"! Pan speed cannot exceed 3000 positions/sec\r\n"
    assert raw.ask(b"CI ") == b"*\r\n"
    assert raw.ask(b"PS ") == b"* 3000\r\n"


def test_slaved_mode_waits_for_await(tcp_unit):
    raw, handle = tcp_unit
    raw.ask(b"ED ")
    assert raw.ask(b"S ") == b"*\r\n"
    assert raw.ask(b"PP400 ") == b"*\r\n"
    assert raw.ask(b"TP-300 ") == b"*\r\n"
    time.sleep(0.2)
    assert true_steps(handle) == (0.0, 0.0)                  # nothing moves before A
    raw.send(b"A ")
    assert raw.until(timeout=5) == b"*\r\n"
    assert true_steps(handle) == (pytest.approx(400), pytest.approx(-300))
    raw.ask(b"I ")


# --------------------------------------------------------------------------- reset
@pytest.mark.parametrize("transport", ["tcp", "pty"])
def test_reset_hits_every_limit_then_homes(start_sim, connect, transport):
    handle = small_rig(start_sim, transport)
    raw = connect(handle)
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"PP200 ")
    raw.ask(b"TP100 ")
    time.sleep(0.2)
    raw.send(b"R ")
    assert raw.until(b"*\r\n", timeout=10) == b"!T!T!P!P*\r\n"
    assert true_steps(handle) == (0.0, 0.0)


def test_axis_reset_with_echo(start_sim, connect):
    handle = small_rig(start_sim)
    raw = connect(handle)
    raw.ask(b"FT ")
    raw.send(b"RT ")
    assert raw.until(b"*\r\n", timeout=10) == b"RT !T!T*\r\n"
    raw.send(b"RP ")
    assert raw.until(b"*\r\n", timeout=10) == b"RP !P!P*\r\n"


# --------------------------------------------------------------------------- the unit stays what it was
def test_modes_survive_a_reconnect(start_sim, connect):
    handle = start_sim("flir-ptu", "tcp")
    raw = connect(handle)
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    raw.ask(b"PP100 ")
    raw.close()
    raw = connect(handle)
    assert raw.ask(b"PO ", timeout=3) == b"* 100\r\n"


def test_banner_on_first_connect_only(start_sim, connect):
    handle = start_sim("flir-ptu", "tcp")
    handle.sim.engine.banner = True
    raw = connect(handle)
    assert raw.until(b"Initializing...\r\n") == BANNER
    assert raw.ask(b"PP ") == b"PP * Current Pan position is 0\r\n"
    raw.close()
    raw = connect(handle)
    assert raw.ask(b"TP ") == b"TP * Current Tilt position is 0\r\n"


def test_unit_id_selection(tcp_unit):
    raw, _ = tcp_unit
    raw.ask(b"ED ")
    raw.ask(b"FT ")
    assert raw.ask(b"U5 ") == b"*\r\n"
    assert raw.ask(b"U ") == b"* 5\r\n"
    raw.send(b"_3 PP ")
    assert raw.silent(0.3)                                    # another unit is selected
    assert raw.ask(b"_5 PP ") == b"* 0\r\n"
    raw.send(b"_0 PP300 ")                                    # broadcast: act, don't answer
    assert raw.silent(0.3)
    assert raw.ask(b"_5 PO ") == b"* 300\r\n"


def test_garbage_gets_an_error_then_the_line_works(tcp_unit):
    raw, _ = tcp_unit
    raw.ask(b"ED ")
    raw.send(b"\x00\xff\x13" + b"Q" * 500 + b" ")
    assert raw.until() == b"! Illegal Command Entered\r\n"
    assert raw.ask(b"PP ") == b"* Current Pan position is 0\r\n"


# --------------------------------------------------------------------------- the firmware never falls over
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_token_text = st.text(alphabet="PTONXURSDABLHMCEFIVWUL_@0123456789-+ .,()xyz\x00\xff", min_size=1, max_size=12)


class _RecordingLink:
    """Collects what the engine writes; used only to fuzz the engine's command handling."""

    def __init__(self):
        self.out = bytearray()
        self.closed = False

    def write(self, data):
        self.out += data

    def read(self, timeout):
        return b""


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(_token_text, min_size=1, max_size=8))
def test_any_token_gets_one_well_formed_reply(make_rig, tokens):
    from drivers.sim.flir_engine import FlirEngine
    from drivers.sim.motion import SimHead
    rig = make_rig("flir-ptu")
    engine = FlirEngine(SimHead(rig.head), rig)
    tk = codec.Tokenizer()
    for text in tokens:
        for tok in tk.feed(text.encode("latin-1") + b" "):
            cmd = codec.parse_command(tok.raw)
            if cmd is not None and cmd.name in ("A", "R", "RE", "RP", "RT", "_", "U"):
                continue                         # blocking, or silencing: covered over TCP above
            link = _RecordingLink()
            engine._handle(tok, link, tk, [])
            frames, rest = codec.decode_all(bytes(link.out))
            assert rest == b""
            replies = [f for f in frames if isinstance(f, (codec.Ok, codec.Error))]
            assert len(replies) == 1, (tok, bytes(link.out))
            if engine.limit_mode == "E":         # nothing gets past the soft limits while they're on
                for st_ in engine.axes.values():
                    lo, hi = st_.factory
                    assert lo <= engine._desired(st_) <= hi
