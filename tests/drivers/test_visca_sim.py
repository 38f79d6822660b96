"""The simulated VISCA camera byte for byte, over a real TCP socket and real UDP (reference 3 and 5.4).

One simulator for the module; each test starts from rest at home with empty sockets.
"""

import socket
import time

import pytest

from drivers.sim.simulator import Simulator
from drivers.visca import codec as c
from tests.drivers.conftest import build_rig


def h(s: str) -> bytes:
    return bytes.fromhex(s)


class Wire:
    """A raw client: send bytes, read whole reply packets."""

    def __init__(self, sock):
        self.sock, self.buf = sock, bytearray()

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def packets(self, n: int = 1, timeout: float = 2.0) -> list[bytes]:
        out, end = [], time.monotonic() + timeout
        while len(out) < n:
            used, packet = c.decode(self.buf)
            if used:
                del self.buf[:used]
                if packet is not None:
                    out.append(packet)
                continue
            left = end - time.monotonic()
            if left <= 0:
                break
            self.sock.settimeout(left)
            try:
                chunk = self.sock.recv(256)
            except TimeoutError:
                break
            if not chunk:
                break
            self.buf += chunk
        return out

    def quiet(self, seconds: float = 0.1) -> bool:
        return not self.packets(1, seconds)


@pytest.fixture(scope="module")
def sim():
    # a camera on the chain at address 1, its UART far faster than 9600 baud so the module takes little time
    s = Simulator(build_rig("visca", baudrate=1_000_000))
    host, port = s.start_tcp()
    s.tcp_address = (host, port)
    s.udp_address = s.start_udp()
    yield s
    s.close()


@pytest.fixture
def wire(sim):
    sim.head.pan.set_position(0)
    sim.head.tilt.set_position(0)
    sim.engine.address = 1
    with socket.create_connection(sim.tcp_address) as sock:
        w = Wire(sock)
        w.send(c.if_clear(1))
        assert w.packets() == [h("9050ff")]
        sim.engine.executed.clear()
        yield w


def test_position_inquiry_is_answered_without_ack_negative_positions_included(sim, wire):
    sim.head.pan.set_position(-2267)           # -170 deg on the EVI-D70: F725
    sim.head.tilt.set_position(-133)           # -10 deg: FF7B
    wire.send(c.position_inquiry(1))
    assert wire.packets() == [h("9050 0f070205 0f0f070b ff".replace(" ", ""))]
    wire.send(h("8109061 1ff".replace(" ", "")))
    assert wire.packets() == [h("90501814ff")]


def test_move_is_acked_at_once_and_completes_when_the_head_is_at_rest(sim, wire):
    t0 = time.monotonic()
    wire.send(c.absolute(1, 600, -300, 0x06, 0x05))           # 1200 counts/s pan, 1000 tilt
    assert wire.packets() == [h("9041ff")]
    assert sim.head.moving()
    assert wire.packets(1, 3.0) == [h("9051ff")]
    took = time.monotonic() - t0
    assert not sim.head.moving() and sim.head.steps() == (600.0, -300.0)
    assert took >= 0.5, took                                   # 600 counts at 1200 counts/s, not sooner
    wire.send(c.relative(1, -200, 100))
    assert wire.packets(2, 3.0) == [h("9041ff"), h("9051ff")]
    assert sim.head.steps() == (400.0, -200.0)


def test_two_sockets_then_buffer_full_and_nothing_executed(sim, wire):
    wire.send(c.absolute(1, 2000, 0, 1, 1))                   # slow: 200 counts/s
    wire.send(c.absolute(1, -2000, 0, 1, 1))
    assert wire.packets(2) == [h("9041ff"), h("9042ff")]
    wire.send(c.absolute(1, 500, 500))
    assert wire.packets() == [h("906003ff")]
    assert [cmd.pan for cmd in sim.engine.executed] == [2000, -2000]
    assert sim.head.pan.target == -2000                       # the later target took the axes over
    # cancel: the command in socket 1 ends and the head stops; socket 2 then holds nothing to cancel
    wire.send(c.cancel(1, 1))
    assert wire.packets() == [h("906104ff")]
    assert sim.head.wait_idle(2)
    assert wire.packets(1, 1.0) == [h("9052ff")]              # the other move ended with the head at rest
    wire.send(c.cancel(1, 2))
    assert wire.packets() == [h("906205ff")]


def test_drive_completes_at_once_and_stop_brakes(sim, wire):
    wire.send(c.drive(1, pan=4, tilt=-2))
    assert wire.packets(2) == [h("9041ff"), h("9051ff")]
    time.sleep(0.2)
    p, t = sim.head.steps()
    assert p > 60 and t < -30 and sim.head.moving()
    wire.send(c.stop(1))
    assert wire.packets(2) == [h("9041ff"), h("9051ff")]
    assert sim.head.wait_idle(1)


@pytest.mark.parametrize("packet, reply", [
    ("81010601130002 03ff", "906002ff"),                      # speed 0: the BRC-300's syntax error
    ("810106021814 00000000 000000 ff", "906002ff"),           # a tilt nibble missing
    ("81010407 02ff", "906002ff"),                            # a zoom command: no lens here
    ("81" + "01" * 16 + "ff", "906001ff"),                    # longer than 16 bytes
    ("810106021814 000a0000 00000000 ff", "906141ff"),        # pan 0x0A00 = 2560: past the limit
])
def test_errors(sim, wire, packet, reply):
    wire.send(h(packet.replace(" ", "")))
    assert wire.packets() == [h(reply)]
    assert not sim.engine.executed and not sim.head.moving()


def test_daisy_chain_addressing(sim, wire):
    wire.send(c.home(2))                                      # another camera's packet passes by
    assert wire.quiet()
    wire.send(c.address_set())
    assert wire.packets() == [h("883002ff")]
    wire.send(c.if_clear())
    assert wire.packets() == [h("88010001ff")]
    sim.engine.address = 3
    wire.send(c.position_inquiry(3))
    assert wire.packets() == [h("b050" + "00" * 8 + "ff")]


# -- VISCA over IP -----------------------------------------------------------------------------------

@pytest.fixture
def udp(sim):
    sim.head.pan.set_position(0)
    sim.head.tilt.set_position(0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.connect(sim.udp_address)
        sock.settimeout(1.0)

        def ask(kind, seq, payload, replies=1):
            sock.send(c.ip_packet(kind, seq, payload))
            return [c.decode_ip(sock.recv(64))[1] for _ in range(replies)]

        def quiet():
            sock.settimeout(0.1)
            try:
                return not sock.recv(64)
            except TimeoutError:
                return True
            finally:
                sock.settimeout(1.0)

        ask.quiet = quiet
        assert ask(c.IP_CONTROL, 7, c.IP_RESET) == [c.IpPacket(c.IP_CONTROL_REPLY, 7, c.IP_RESET)]
        sim.engine.executed.clear()
        yield ask


def test_ip_each_sequence_number_is_executed_once(sim, udp):
    ack = c.IpPacket(c.IP_REPLY, 8, h("9041ff"))
    done = c.IpPacket(c.IP_REPLY, 8, h("9051ff"))
    assert udp(c.IP_COMMAND, 8, c.relative(1, 50, 0), 2) == [ack, done]
    # the same number again (a retransmission, a duplicate): the kept replies, and no second move
    assert udp(c.IP_COMMAND, 8, c.relative(1, 50, 0), 2) == [ack, done]
    assert len(sim.engine.executed) == 1 and sim.head.steps() == (50.0, 0.0)
    # an older number arriving late: refused, not executed
    assert udp(c.IP_COMMAND, 6, c.relative(1, 50, 0)) == [c.IpPacket(c.IP_CONTROL_REPLY, 6, c.IP_ERR_SEQUENCE)]
    assert len(sim.engine.executed) == 1
    # a RESET repeated under the number already honoured clears nothing; a new one does
    assert udp(c.IP_CONTROL, 7, c.IP_RESET) == [c.IpPacket(c.IP_CONTROL_REPLY, 7, c.IP_RESET)]
    assert udp(c.IP_COMMAND, 8, c.relative(1, 50, 0), 2) == [ack, done]
    assert udp(c.IP_CONTROL, 1, c.IP_RESET) == [c.IpPacket(c.IP_CONTROL_REPLY, 1, c.IP_RESET)]
    assert udp(c.IP_INQUIRY, 2, c.position_inquiry(1)) == [
        c.IpPacket(c.IP_REPLY, 2, c.completion(1, 0, c.position_data(50, 0)))]
    assert len(sim.engine.executed) == 1


def test_ip_camera_is_address_one_and_refuses_unknown_types(udp):
    assert udp(c.IP_INQUIRY, 8, c.position_inquiry(1))[0].payload[:2] == h("9050")
    sent = c.ip_packet(c.IP_COMMAND, 9, c.home(1))
    bad = (0x0300).to_bytes(2, "big") + sent[2:]
    assert udp(c.IP_CONTROL, 10, b"\x07") == [c.IpPacket(c.IP_CONTROL_REPLY, 10, c.IP_ERR_MESSAGE)]
    assert c.decode_ip(bad)[1] is None


def test_pantilt_sim_serves_visca_over_ip():
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "sim", "--rig",
                             str(root / "drivers" / "sim" / "rigs" / "visca.toml"), "--serial", "udp://127.0.0.1:0",
                             "--camera", "none"], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline().strip()
        assert line.startswith("serial udp://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
        host, port = line[len("serial udp://"):].rsplit(":", 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(5)
            sock.sendto(c.ip_packet(c.IP_CONTROL, 1, c.IP_RESET), (host, int(port)))
            assert c.decode_ip(sock.recv(64))[1] == c.IpPacket(c.IP_CONTROL_REPLY, 1, c.IP_RESET)
    finally:
        proc.terminate()
        proc.wait(5)
        proc.stdout.close()
        proc.stderr.close()
