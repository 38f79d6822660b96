"""The simulated unit's serial port: a paced, fault-injecting Link over a socket or pty, and its listeners.

A real unit's UART moves 10 bits a byte (start, 8 data, stop) at the baud
rate, in both directions. :class:`PacedLink` reproduces that over a socket or
a pty, which would otherwise deliver instantly: bytes the client sends reach
the engine no sooner than they would have arrived on the wire, and bytes the
engine sends leave at the wire's pace. The rig's ``[faults]`` act on what the
unit sends (drop, corrupt), on when it replies (latency) and on how long a
connection lives (disconnect_after_s).

Listeners: :class:`TcpServer` (what a serial device server gives; one client
at a time, further clients wait in the backlog as on a real port) and
:class:`PtyServer` (a pseudo-terminal that survives its client closing and
reopening it). Both hand each connection to a ``serve(link)`` callable, the
simulator's, which runs the protocol engine.
"""

from __future__ import annotations

import collections
import errno
import os
import random
import select
import socket
import sys
import threading
import time
import traceback
import tty

from .rig import Faults

BITS_PER_BYTE = 10          # start + 8 data + stop
_POLL_S = 0.05              # how often a blocked read looks at the closed flag


class PacedLink:
    """One client connection as the engine sees it (the :class:`~drivers.sim.link.Link` protocol).

    Parameters
    ----------
    fd : int
        A connected socket's or a pty master's file descriptor.
    baudrate : int
        The rig's baud rate; ``None`` or 0 disables pacing.
    faults : Faults, optional
        The rig's fault injection.
    rng : random.Random, optional
        Drives the faults (seed it for a reproducible run).
    sock : socket.socket, optional
        When ``fd`` is a socket's: closing the link shuts it down, so the client sees the hang-up.
    initial : bytes
        Bytes already read from ``fd`` before the link existed (pty: the ones that showed a client is there).
    """

    def __init__(self, fd: int, *, baudrate: int | None = 9600, faults: Faults | None = None,
                 rng: random.Random | None = None, sock: socket.socket | None = None, initial: bytes = b"",
                 name: str = "link"):
        self.fd, self.sock, self.name = fd, sock, name
        self.byte_time = BITS_PER_BYTE / baudrate if baudrate else 0.0
        self.faults = faults or Faults()
        self.rng = rng or random.Random(0)
        self.connected_at = time.monotonic()
        self.bytes_in = 0
        self.bytes_out = 0
        self.dropped = 0
        self.corrupted = 0
        self._rx: collections.deque[tuple[float, int]] = collections.deque()   # (time it has arrived, byte)
        self._rx_free = 0.0          # when the incoming wire is next idle
        self._tx_free = 0.0          # when the outgoing wire is next idle
        self._wlock = threading.Lock()
        self._closed = False         # we ended it (stop, fault)
        self._peer_gone = False      # the client hung up
        self._timer = None
        if initial:
            self._arrive(initial, time.monotonic())
        if self.faults.disconnect_after_s > 0:
            self._timer = threading.Timer(self.faults.disconnect_after_s, self.close)
            self._timer.daemon = True
            self._timer.start()

    # -- the Link protocol ---------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed or (self._peer_gone and not self._rx)

    def read(self, timeout: float) -> bytes:
        """Bytes that have arrived (at least one), b"" after ``timeout`` s, ``EOFError`` once the client is gone."""
        end = time.monotonic() + max(0.0, timeout)
        while True:
            if self._closed:
                raise EOFError(f"{self.name} closed")
            now = time.monotonic()
            if self._rx and self._rx[0][0] <= now:
                out = bytearray()
                while self._rx and self._rx[0][0] <= now:
                    out.append(self._rx.popleft()[1])
                return bytes(out)
            if self._peer_gone and not self._rx:
                raise EOFError(f"{self.name}: the client hung up")
            wait = end - now
            if wait <= 0:
                return b""
            if self._rx:
                wait = min(wait, self._rx[0][0] - now)
            if self._peer_gone:
                time.sleep(max(0.0, wait))
                continue
            self._pull(min(wait, _POLL_S))

    def write(self, data: bytes) -> None:
        """Send ``data`` at the wire's pace (blocks until the last byte is out), faults applied."""
        data = bytes(data)
        if not data:
            return
        with self._wlock:
            if self.closed:
                raise EOFError(f"{self.name} closed")
            if self.faults.latency_ms > 0 and time.monotonic() >= self._tx_free:
                self._sleep(self.faults.latency_ms / 1000.0)   # a new reply burst, not the rest of one
            out = self._apply_faults(data)
            start = max(time.monotonic(), self._tx_free)
            bt = self.byte_time
            self._tx_free = start + len(data) * bt
            i, n = 0, len(data)
            while i < n:
                now = time.monotonic()
                # every byte whose stop bit has passed is delivered; oversleeping catches up
                due = n if bt == 0 else min(n, int((now - start) / bt))
                if due > i:
                    chunk = bytes(b for b in out[i:due] if b is not None)
                    if chunk:
                        self._send(chunk)
                    i = due
                    continue
                self._sleep(start + (i + 1) * bt - now)
                if self._closed:
                    raise EOFError(f"{self.name} closed")
            self.bytes_out += n

    @property
    def cut_by_unit(self) -> bool:
        """True when the unit's side ended the connection (a fault, the simulator stopping), not the client."""
        return self._closed and not self._peer_gone

    def close(self) -> None:
        """End the connection (a fault's hang-up or the simulator stopping); the client sees it."""
        if self._closed:
            return
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
        if self.sock is not None:
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    # -- internals -----------------------------------------------------------------------
    def _apply_faults(self, data: bytes) -> list[int | None]:
        f, rng = self.faults, self.rng
        if not (f.drop_rate or f.corrupt_rate):
            return list(data)
        out: list[int | None] = []
        for b in data:
            if f.drop_rate and rng.random() < f.drop_rate:
                out.append(None)
                self.dropped += 1
            elif f.corrupt_rate and rng.random() < f.corrupt_rate:
                out.append((b + rng.randrange(1, 256)) % 256)    # never the byte it replaces
                self.corrupted += 1
            else:
                out.append(b)
        return out

    def _arrive(self, data: bytes, now: float) -> None:
        start = max(now, self._rx_free)
        bt = self.byte_time
        for k, b in enumerate(data):
            self._rx.append((start + (k + 1) * bt, b))
        self._rx_free = start + len(data) * bt
        self.bytes_in += len(data)

    def _pull(self, wait: float) -> None:
        try:
            ready, _, _ = select.select([self.fd], [], [], max(0.0, wait))
        except (OSError, ValueError):
            self._peer_gone = True
            return
        if not ready:
            return
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError:                 # EIO: the pty's last client closed it; ECONNRESET
            self._peer_gone = True
            return
        if not data:
            self._peer_gone = True
            return
        self._arrive(data, time.monotonic())

    def _send(self, chunk: bytes) -> None:
        try:
            while chunk:
                n = os.write(self.fd, chunk)
                chunk = chunk[n:]
        except OSError as e:
            self._peer_gone = True
            self._rx.clear()
            raise EOFError(f"{self.name}: {e}") from None

    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while not self._closed:
            left = end - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(left, _POLL_S))


def run_engine(engine, link, name: str = "link") -> None:
    """``engine.serve(link)``, treating the connection ending as the normal way out."""
    try:
        engine.serve(link)
    except (EOFError, BrokenPipeError, ConnectionError):
        pass
    except Exception:   # a bug in an engine must not kill the listener; say so loudly
        print(f"pantilt sim: engine failed on {name}:", file=sys.stderr)
        traceback.print_exc()
    finally:
        link.close()


class TcpServer:
    """A TCP listener that serves ONE client at a time (others wait in the backlog, as at a real port).

    ``serve(link)`` is called in the listener's thread for each connection and
    returns when it ends; ``make_link(fd, sock)`` builds the :class:`PacedLink`.
    """

    def __init__(self, serve, make_link, host: str = "127.0.0.1", port: int = 0):
        self._serve, self._make_link = serve, make_link
        self._sock = socket.create_server((host, port), backlog=1)
        self._sock.settimeout(_POLL_S * 2)
        self.address = self._sock.getsockname()[:2]
        self._stop = threading.Event()
        self._link: PacedLink | None = None
        self._thread = threading.Thread(target=self._run, name=f"sim-tcp-{self.address[1]}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"socket://{self.address[0]}:{self.address[1]}"

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                break
            conn.setblocking(True)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                link = self._make_link(conn.fileno(), conn)
                self._link = link
                if self._stop.is_set():
                    link.close()
                self._serve(link)
            finally:
                self._link = None
                try:
                    conn.close()
                except OSError:
                    pass

    def close(self, timeout: float = 1.0) -> None:
        self._stop.set()
        link = self._link
        if link is not None:
            link.close()
        try:
            self._sock.close()
        except OSError:
            pass
        self._thread.join(timeout)


class PtyServer:
    """A pseudo-terminal in raw mode; the client opens :attr:`path` like a serial device.

    Closing and reopening the pty is survived: the link ends when the last
    client closes it (the master then reads EIO) and a new one begins with the
    next bytes a client sends. A fault's disconnect is a short silence (a
    pulled cable): a pty can't be hung up from the unit's side.
    """

    GAP_S = 0.3

    def __init__(self, serve, make_link):
        self._serve, self._make_link = serve, make_link
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        self._stop = threading.Event()
        self._link: PacedLink | None = None
        self._thread = threading.Thread(target=self._run, name=f"sim-pty-{self.path}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            first = self._wait_for_client()
            if first is None:
                continue
            link = self._make_link(self.master, None, first)
            self._link = link
            try:
                self._serve(link)
            finally:
                self._link = None
            if link.cut_by_unit and not self._stop.is_set():
                self._discard(self.GAP_S)       # the cut: what the client sends now is lost

    def _wait_for_client(self) -> bytes | None:
        """The first bytes a client sends, or None after a poll interval without any."""
        try:
            ready, _, _ = select.select([self.master], [], [], _POLL_S * 2)
        except (OSError, ValueError):
            self._stop.wait(_POLL_S)
            return None
        if not ready:
            return None
        try:
            return os.read(self.master, 4096) or None
        except OSError as e:
            if e.errno != errno.EIO:
                raise
            self._stop.wait(_POLL_S)            # nobody has the pty open
            return None

    def _discard(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while not self._stop.is_set() and time.monotonic() < end:
            try:
                ready, _, _ = select.select([self.master], [], [], _POLL_S)
                if ready:
                    os.read(self.master, 4096)
            except OSError:
                self._stop.wait(_POLL_S)

    def close(self, timeout: float = 1.0) -> None:
        self._stop.set()
        link = self._link
        if link is not None:
            link.close()
        self._thread.join(timeout)
        try:
            os.close(self.master)
        except OSError:
            pass
