"""The simulator's serial port: baud pacing, faults, one client at a time, pty survival, ``pantilt sim``.

The wire-level tests run a small test engine on the real servers (``TcpServer``,
``PtyServer`` and ``PacedLink`` over real sockets and ptys), so that what is
measured is the port, not a protocol; the end-to-end ones run the real
Pelco-D engine behind ``pantilt sim`` and ``sim://``.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from drivers.pelco_d import codec as pelco
from drivers.sim.rig import Faults
from drivers.sim.server import PacedLink, PtyServer, TcpServer, run_engine
from drivers.transport import Transport

ROOT = Path(__file__).resolve().parents[2]


class Blaster:
    """A test engine: echoes what it reads, and answers b"!N" with N bytes 0x55."""

    def __init__(self):
        self.arrivals: list[tuple[float, int]] = []    # (time, bytes in that read)

    def serve(self, link):
        buf = b""
        while not link.closed:
            data = link.read(0.1)
            if not data:
                continue
            self.arrivals.append((time.monotonic(), len(data)))
            buf += data
            if buf.startswith(b"!") and buf.endswith(b"\n"):
                link.write(b"\x55" * int(buf[1:-1]))
                buf = b""
            elif not buf.startswith(b"!"):
                link.write(buf)
                buf = b""


def serve_on_tcp(engine, baudrate=9600, faults=None, seed=1):
    import random
    links = []

    def make_link(fd, sock):
        link = PacedLink(fd, baudrate=baudrate, faults=faults or Faults(), rng=random.Random(seed), sock=sock)
        links.append(link)
        return link

    server = TcpServer(lambda link: run_engine(engine, link), make_link, "127.0.0.1", 0)
    return server, links


def connect(server) -> socket.socket:
    s = socket.create_connection(tuple(server.address), timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def recv_exactly(s: socket.socket, n: int, timeout: float = 5.0) -> bytes:
    out = b""
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        s.settimeout(max(0.01, end - time.monotonic()))
        try:
            chunk = s.recv(n - len(out))
        except socket.timeout:
            break
        if not chunk:
            break
        out += chunk
    return out


@pytest.fixture
def tcp_blaster():
    made = []

    def make(**kw):
        engine = Blaster()
        server, links = serve_on_tcp(engine, **kw)
        made.append(server)
        return engine, server, links

    yield make
    for server in made:
        server.close()


def test_replies_leave_at_the_baud_rate(tcp_blaster):
    _, server, _ = tcp_blaster(baudrate=9600)
    with connect(server) as s:
        s.sendall(b"!1000\n")
        t0 = time.monotonic()
        first = recv_exactly(s, 1)
        t_first = time.monotonic() - t0
        half = recv_exactly(s, 499)
        t_half = time.monotonic() - t0
        rest = recv_exactly(s, 500)
        elapsed = time.monotonic() - t0
    assert len(first + half + rest) == 1000
    # 1000 bytes x 10 bits / 9600 baud = 1.042 s (plus the 6-byte command coming in: 6 ms); the lower
    # bounds are the physics, the upper ones leave a loaded 2-core CI machine ~0.2 s of scheduling stalls
    assert 1.03 < elapsed < 1.25, elapsed
    assert 0.5 < t_half < 0.65, t_half            # spread over the time, not one burst at the end
    assert t_first < 0.06


def test_commands_arrive_at_the_baud_rate(tcp_blaster):
    engine, server, _ = tcp_blaster(baudrate=9600)
    with connect(server) as s:
        t0 = time.monotonic()
        s.sendall(b"x" * 192)                     # 0.2 s of wire time, sent at once over TCP
        got = recv_exactly(s, 192)
        elapsed = time.monotonic() - t0
    assert got == b"x" * 192
    assert sum(n for _, n in engine.arrivals) == 192
    # trickled in, as from a UART: never a byte before its time on the wire (960 bytes/s from the send), and
    # in several reads (a loaded machine's engine thread wakes late and reads what waited: 8 reads once,
    # some 20 on a quiet machine), not the one burst TCP delivered
    arrived = 0
    for t, n in engine.arrivals:
        arrived += n
        assert arrived <= (t - t0) * 9600 / 10 + 2, (arrived, t - t0, engine.arrivals)
    assert len(engine.arrivals) >= 4, engine.arrivals
    assert 0.19 < elapsed < 0.3, elapsed


def test_faults_drop_and_corrupt_bytes_at_their_rates(tcp_blaster):
    n = 20000
    faults = Faults(drop_rate=0.05, corrupt_rate=0.02)
    _, server, links = tcp_blaster(baudrate=2_000_000, faults=faults)
    with connect(server) as s:
        s.sendall(f"!{n}\n".encode())
        time.sleep(0.3)
        got = recv_exactly(s, n, timeout=1.0)
    link = links[0]
    kept = n * (1 - faults.drop_rate)
    sigma = (n * faults.drop_rate * (1 - faults.drop_rate)) ** 0.5
    assert abs(len(got) - kept) < 5 * sigma
    assert n - len(got) == link.dropped
    changed = sum(1 for b in got if b != 0x55)
    assert changed == link.corrupted
    expected = len(got) * faults.corrupt_rate
    assert abs(changed - expected) < 5 * expected ** 0.5


def test_faults_are_reproducible_with_a_seed(tcp_blaster):
    outs = []
    for _ in range(2):
        _, server, _ = tcp_blaster(baudrate=1_000_000, faults=Faults(drop_rate=0.1, corrupt_rate=0.1), seed=7)
        with connect(server) as s:
            s.sendall(b"!2000\n")
            time.sleep(0.2)
            outs.append(recv_exactly(s, 2000, timeout=0.5))
    assert outs[0] == outs[1] and len(outs[0]) < 2000


def test_latency_delays_each_reply(tcp_blaster):
    _, server, _ = tcp_blaster(baudrate=115200, faults=Faults(latency_ms=150))
    with connect(server) as s:
        for _ in range(2):
            t0 = time.monotonic()
            s.sendall(b"!4\n")                     # one reply burst of 4 bytes
            assert recv_exactly(s, 4) == b"\x55" * 4
            assert 0.15 <= time.monotonic() - t0 < 0.3


def test_disconnect_after_closes_each_connection(tcp_blaster):
    _, server, _ = tcp_blaster(baudrate=115200, faults=Faults(disconnect_after_s=0.4))
    for _ in range(2):                             # and the port takes the next client
        with connect(server) as s:
            t0 = time.monotonic()
            s.sendall(b"hi")
            assert recv_exactly(s, 2) == b"hi"
            s.settimeout(2)
            assert s.recv(10) == b""               # the unit hung up
            assert 0.35 < time.monotonic() - t0 < 0.6


def test_one_client_at_a_time(tcp_blaster):
    _, server, _ = tcp_blaster(baudrate=115200)
    a = connect(server)
    a.sendall(b"a")
    assert recv_exactly(a, 1) == b"a"
    b = connect(server)                            # waits, like a second program on a busy port
    b.sendall(b"b")
    assert recv_exactly(b, 1, timeout=0.3) == b""
    a.sendall(b"a2")
    assert recv_exactly(a, 2) == b"a2"
    a.close()
    assert recv_exactly(b, 1, timeout=2) == b"b"
    b.close()


def test_link_read_raises_eof_when_client_leaves():
    a, b = socket.socketpair()
    link = PacedLink(b.fileno(), baudrate=9600, sock=b)
    a.sendall(b"xy")
    a.close()
    got = b""
    with pytest.raises(EOFError):
        while True:
            got += link.read(0.5)
    assert got == b"xy"                           # what came before the hang-up is still delivered
    assert link.closed
    b.close()


def test_pty_survives_client_reopening():
    engine = Blaster()
    server = PtyServer(lambda link: run_engine(engine, link), lambda fd, sock, initial: PacedLink(
        fd, baudrate=115200, initial=initial))
    try:
        assert server.path.startswith("/dev/")
        for word in (b"first", b"second"):
            t = Transport(server.path, baudrate=115200, timeout=1.0)
            t.open()
            try:
                t.write(word)
                got = b""
                while len(got) < len(word):
                    chunk = t.read(64, 1.0)
                    assert chunk, f"no echo of {word!r}"
                    got += chunk
                assert got == word
            finally:
                t.close()
    finally:
        t0 = time.monotonic()
        server.close()
        assert time.monotonic() - t0 < 1.5


def test_simulator_close_stops_a_served_connection(start_sim):
    h = start_sim("pelco-d", "tcp")
    port = int(h.url.rsplit(":", 1)[1])
    s = socket.create_connection(("127.0.0.1", port), timeout=2)
    s.sendall(pelco.query_pan(1))
    assert len(recv_exactly(s, 7)) == 7
    t0 = time.monotonic()
    h.sim.close()
    assert time.monotonic() - t0 < 1.2
    s.settimeout(2)
    assert s.recv(10) == b""
    s.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("sim-tcp") and t.is_alive()]


def test_sim_url_runs_the_engine_in_process(tmp_path):
    from drivers.sim import protocol_sim
    rig = ROOT / "drivers" / "sim" / "rigs" / "pelco-d.toml"
    t = Transport(f"sim://?rig={rig}&id=test-inproc", timeout=1.0)
    t.open()
    try:
        sim = protocol_sim.get_simulator("test-inproc")
        sim.head.pan.set_position(1234)
        t0 = time.monotonic()
        t.write(pelco.query_pan(1))
        got = b""
        while len(got) < 7:
            got += t.read(7 - len(got), 1.0)
        elapsed = time.monotonic() - t0
        _, reply = pelco.decode_extended_reply(got, 1)
        assert reply is not None and pelco.pan_from_wire(reply.value) == 1234
        assert elapsed > 14 * 10 / 9600            # paced like the wire: 7 bytes out, 7 back
        t.close()
        t.open()                                    # same simulator, state kept
        assert protocol_sim.get_simulator("test-inproc") is sim
    finally:
        t.close()
        protocol_sim.close_all()
    with pytest.raises(Exception, match="names no simulator"):
        Transport("sim://", timeout=0.2).open()


# -- pantilt sim as a program ----------------------------------------------------------------

def _read_lines(proc, n, timeout=20.0) -> list[str]:
    lines, end = [], time.monotonic() + timeout
    while len(lines) < n and time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, end - time.monotonic()))
        if not ready:
            break
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.strip())
    return lines


def test_pantilt_sim_command_serves_and_stops_on_sigterm():
    rig = ROOT / "drivers" / "sim" / "rigs" / "pelco-d.toml"
    proc = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "sim", "--rig", str(rig),
                             "--serial", "tcp://127.0.0.1:0", "--camera", "127.0.0.1:0", "--pty"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = _read_lines(proc, 3)
        assert len(lines) == 3, (lines, proc.poll(), proc.stderr.read() if proc.poll() is not None else "")
        kinds = dict(line.split(" ", 1) for line in lines)
        assert kinds["serial"].startswith("tcp://127.0.0.1:")
        assert os.path.exists(kinds["pty"])
        assert kinds["camera"].startswith("http://127.0.0.1:") and kinds["camera"].endswith("/snapshot.png")
        host, port = kinds["serial"][len("tcp://"):].rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=5) as s:
            s.sendall(pelco.query_tilt(1))
            _, reply = pelco.decode_extended_reply(recv_exactly(s, 7), 1)
            assert reply is not None
        import urllib.request
        with urllib.request.urlopen(kinds["camera"], timeout=20) as r:
            assert r.read(8) == b"\x89PNG\r\n\x1a\n"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_pantilt_sim_refuses_a_bad_rig_naming_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "drivers" / "sim" / "rigs" / "pelco-d.toml").read_text()
                   .replace("max_speed = 10000", "max_speed = 10000\nmax_sped = 3"))
    r = subprocess.run([sys.executable, "-m", "pantilt_service.cli", "sim", "--rig", str(bad),
                        "--serial", "tcp://127.0.0.1:0", "--camera", "none"],
                       cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode != 0
    assert "head.max_sped" in r.stderr
    assert r.stdout == ""
