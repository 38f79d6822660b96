"""drivers.transport over real sockets and ptys: timeouts, lost links, backoff, port ownership, frame log."""

from __future__ import annotations

import os
import socket
import threading
import time
import tty

import pytest

from drivers.errors import CommandTimeout, ConfigError, PanTiltError, UnavailableError
from drivers.transport import BACKOFF_MAX_S, Transport, shared_transport


class EchoServer:
    """A TCP echo peer; ``drop()`` hangs up on the current client, ``mute`` stops replies."""

    def __init__(self, port: int = 0):
        self.sock = socket.create_server(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.url = f"socket://127.0.0.1:{self.port}"
        self.mute = False
        self.accepted = 0
        self.conn = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            self.accepted += 1
            self.conn = conn
            conn.settimeout(0.05)
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except (TimeoutError, socket.timeout):
                    continue
                except OSError:
                    break
                if not data:
                    break
                if not self.mute:
                    conn.sendall(data)
            conn.close()

    def wait_accepted(self, n: int, timeout: float = 2.0):
        end = time.monotonic() + timeout
        while self.accepted < n and time.monotonic() < end:
            time.sleep(0.005)
        assert self.accepted >= n

    def drop(self):
        conn = self.conn
        if conn is not None:
            conn.shutdown(socket.SHUT_RDWR)

    def close(self):
        self._stop.set()
        self.sock.close()
        self.thread.join(1)


@pytest.fixture
def echo():
    server = EchoServer()
    yield server
    server.close()


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_round_trip_and_frame_log(echo):
    t = Transport(echo.url, timeout=0.5)
    t.open()
    try:
        assert t.connected
        t.write(b"PP\r")
        got = b""
        while len(got) < 3:
            got += t.read(16, 0.5)
        assert got == b"PP\r"
        frames = t.frames.recent()
        assert frames[0].direction == "tx" and frames[0].data == b"PP\r"
        assert b"".join(f.data for f in frames if f.direction == "rx") == b"PP\r"
        assert frames[0].time <= frames[-1].time
        assert frames[0].as_dict()["hex"] == "50 50 0d"
    finally:
        t.close()
    assert not t.connected


def test_read_respects_max_bytes_and_times_out(echo):
    with_port = Transport(echo.url, timeout=0.5)
    with_port.open()
    try:
        with_port.write(b"abcdefgh")
        time.sleep(0.05)
        assert with_port.read(3, 0.5) == b"abc"
        assert with_port.read(100, 0.5) == b"defgh"
        echo.mute = True
        with_port.write(b"nothing comes back")
        t0 = time.monotonic()
        assert with_port.read(10, 0.2) == b""
        assert 0.18 < time.monotonic() - t0 < 0.5
        assert with_port.connected     # a timeout is not a lost link
    finally:
        with_port.close()


def test_reset_input_discards_stale_bytes_and_logs_them(echo):
    t = Transport(echo.url, timeout=0.5)
    t.open()
    try:
        t.write(b"stale")
        time.sleep(0.1)
        t.reset_input()
        assert t.read(10, 0.1) == b""
        assert b"".join(f.data for f in t.frames.recent() if f.direction == "rx") == b"stale"
    finally:
        t.close()


def test_lost_link_is_unavailable_then_reopened(echo):
    t = Transport(echo.url, timeout=0.5)
    t.open()
    try:
        echo.wait_accepted(1)
        echo.drop()
        with pytest.raises(UnavailableError):
            t.read(10, 1.0)
        assert not t.connected
        with pytest.raises(UnavailableError, match="not open"):
            t.write(b"x")
        assert t.ensure_open() is True
        assert t.reconnects == 1 and t.connected
        assert t.ensure_open() is False          # already up: nothing to re-read
        t.write(b"back")
        got = b""
        while len(got) < 4:
            got += t.read(10, 0.5)
        assert got == b"back"
        echo.wait_accepted(2)
    finally:
        t.close()


def test_refused_port_backs_off_without_blocking_callers():
    t = Transport(f"socket://127.0.0.1:{free_port()}", timeout=0.05)
    with pytest.raises(UnavailableError, match="can't open"):
        t.open()
    assert not t.connected
    delays = []
    for _ in range(4):
        t0 = time.monotonic()
        try:
            t.ensure_open(timeout=10.0)      # long enough to wait for each attempt
        except UnavailableError as e:
            assert "next attempt in" in str(e)
        delays.append(time.monotonic() - t0)
    # each wait is the previous backoff: 0.1, 0.2, 0.4, ... s (capped at 5 s). A wait is never
    # early; a loaded machine (CI, parallel workers) may make it late, never by a doubling.
    for delay, nominal in zip(delays, (0.1, 0.2, 0.4, 0.8)):
        assert nominal - 0.02 <= delay <= nominal + 0.3, delays
    # the doubling stops at the cap (skip the waits by making each attempt due now)
    for _ in range(10):
        t.retry_now()
        with pytest.raises(UnavailableError):
            t.ensure_open(timeout=0.0)
    assert t.next_attempt_in == pytest.approx(BACKOFF_MAX_S, abs=0.1)
    # a caller with a short timeout is told when the next attempt is, at once
    t0 = time.monotonic()
    with pytest.raises(UnavailableError, match=r"next reopen attempt in \d+\.\d s"):
        t.ensure_open(timeout=0.05)
    assert time.monotonic() - t0 < 0.5       # not the 5 s backoff


def test_ensure_open_finds_a_server_that_came_back():
    port = free_port()
    t = Transport(f"socket://127.0.0.1:{port}", timeout=1.0)
    with pytest.raises(UnavailableError):
        t.open()
    server = EchoServer(port)
    try:
        assert t.ensure_open(timeout=1.0) is True
        assert t.reconnects == 0                 # never was up: an open, not a reconnect
        t.write(b"hi")
        assert t.read(2, 0.5) + t.read(2, 0.1) == b"hi"
    finally:
        t.close()
        server.close()


def test_pty_whose_device_vanishes_is_unavailable():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    t = Transport(path, timeout=0.5)
    t.open()
    try:
        os.write(master, b"ok")
        assert t.read(2, 0.5) + t.read(2, 0.05) == b"ok"
        os.close(master)                         # the adapter is unplugged
        with pytest.raises(UnavailableError):
            t.read(10, 0.5)
        assert not t.connected
    finally:
        t.close()


def test_missing_device_and_bad_settings():
    with pytest.raises(UnavailableError, match="/dev/ttyDOESNOTEXIST"):
        Transport("/dev/ttyDOESNOTEXIST").open()
    with pytest.raises(UnavailableError):
        Transport("nonsense://what").open()
    with pytest.raises(ConfigError) as e:
        Transport("socket://127.0.0.1:1", parity="X")
    assert e.value.key == "parity"
    with pytest.raises(ConfigError) as e:
        Transport("socket://127.0.0.1:1", baudrate=-5)
    assert e.value.key == "baudrate"
    with pytest.raises(ConfigError):
        Transport("")
    assert issubclass(UnavailableError, PanTiltError)


def test_priority_waiter_goes_first_then_arrival_order(echo):
    t = Transport(echo.url, timeout=0.5)
    order: list[str] = []

    def user(name, priority):
        with t.exchange(priority=priority):
            order.append(name)

    with t.exchange():
        threads = []
        for name, prio in (("poll1", False), ("poll2", False), ("halt", True), ("poll3", False)):
            th = threading.Thread(target=user, args=(name, prio))
            th.start()
            threads.append(th)
            deadline = time.monotonic() + 2
            while t.waiting < len(threads) and time.monotonic() < deadline:
                time.sleep(0.005)
        assert t.waiting == 4
    for th in threads:
        th.join(2)
    assert order == ["halt", "poll1", "poll2", "poll3"]


def test_exchange_is_reentrant_and_times_out_when_busy(echo):
    t = Transport(echo.url, timeout=0.5)
    with t.exchange():
        with t.exchange(priority=True):          # the holder may nest (a command calling a query)
            pass
        result = {}

        def other():
            try:
                with t.exchange(timeout=0.1):
                    result["got"] = True
            except CommandTimeout as e:
                result["error"] = str(e)

        th = threading.Thread(target=other)
        th.start()
        th.join(2)
    assert "busy" in result["error"]
    with t.exchange(timeout=0.1):                # free again
        pass


def test_exchange_serialises_commands_on_the_wire(echo):
    t = Transport(echo.url, timeout=1.0)
    t.open()
    replies: dict[int, bytes] = {}

    def command(i):
        msg = f"<{i:02d}>".encode()
        with t.exchange():
            t.write(msg)
            got = b""
            while len(got) < len(msg):
                got += t.read(len(msg) - len(got), 1.0)
            replies[i] = got

    try:
        threads = [threading.Thread(target=command, args=(i,)) for i in range(20)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(5)
        assert replies == {i: f"<{i:02d}>".encode() for i in range(20)}
    finally:
        t.close()


def test_shared_transport_one_port_reference_counted(echo):
    a = shared_transport(echo.url, baudrate=9600)
    b = shared_transport(echo.url, baudrate=9600)
    assert a is b
    with pytest.raises(ConfigError) as e:
        shared_transport(echo.url, baudrate=4800)
    assert e.value.key == "baudrate"
    a.open()
    b.open()
    echo.wait_accepted(1)
    time.sleep(0.05)
    assert echo.accepted == 1                    # one connection for both units
    a.close()
    assert b.connected                           # the other unit on the bus still uses it
    b.close()
    assert not b.connected
    c = shared_transport(echo.url)
    assert c is not a                            # the last close released the port
    c.open()
    c.close()


def test_spy_url_wraps_a_real_port_and_logs_the_traffic(tmp_path):
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    log = tmp_path / "spy.txt"
    t = Transport(f"spy://{path}?file={log}", timeout=0.5)
    t.open()
    try:
        t.write(b"PP\r")
        assert os.read(master, 16) == b"PP\r"
        os.write(master, b"* 42\r\n")
        got = b""
        while len(got) < 6:
            chunk = t.read(16, 0.5)
            assert chunk
            got += chunk
        assert got == b"* 42\r\n"
    finally:
        t.close()
        os.close(master)
    text = log.read_text()
    assert "TX   0000  50 50 0D" in text                 # the spy's hex dump, per direction
    assert "RX" in text and "34 32 0D 0A" in text
