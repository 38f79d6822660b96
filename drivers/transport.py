"""One serial link, opened from any pyserial URL, with the robustness a field link needs.

``Transport`` wraps ``serial.serial_for_url`` so that ``/dev/ttyUSB0``,
``socket://``, ``rfc2217://``, ``hwgrep://``, ``spy://`` and our in-process
``sim://`` all behave the same to a unit driver:

- every serial-library failure becomes :class:`~drivers.errors.UnavailableError`
  and marks the link down;
- :meth:`Transport.ensure_open` reopens a lost link with exponential backoff
  (0.1 s doubling to 5 s) without ever blocking a caller past its timeout;
- :meth:`Transport.exchange` gives one thread the port for one command, in
  arrival order, except that ``priority=True`` (halt) jumps the queue;
- every chunk written or read lands in a :class:`~drivers.unit.FrameLog`.

A unit calls ``open()`` once from its own ``open()`` and ``close()`` once from
its ``close()``; :func:`shared_transport` hands several units (Pelco-D
addresses on one RS-485 bus) the same object and closes the port when the
last of them closes.
"""

from __future__ import annotations

import collections
import contextlib
import socket
import threading
import time

import serial
from serial.urlhandler.protocol_socket import Serial as _SocketSerial

from .errors import CommandTimeout, ConfigError, UnavailableError
from .unit import FrameLog

# Our sim:// handler lives in drivers/sim/protocol_sim.py; pyserial looks up
# "<package>.protocol_<scheme>" in these packages.
if "drivers.sim" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("drivers.sim")

__all__ = ["Transport", "shared_transport", "BACKOFF_START_S", "BACKOFF_MAX_S"]

BACKOFF_START_S = 0.1
BACKOFF_MAX_S = 5.0

_PARITIES = {"N": serial.PARITY_NONE, "E": serial.PARITY_EVEN, "O": serial.PARITY_ODD,
             "M": serial.PARITY_MARK, "S": serial.PARITY_SPACE}
_STOPBITS = {1: serial.STOPBITS_ONE, 1.5: serial.STOPBITS_ONE_POINT_FIVE, 2: serial.STOPBITS_TWO}


class _FairLock:
    """A reentrant lock granted in arrival order, priority waiters first.

    ``threading.RLock`` makes no ordering promise, so a halt could starve behind
    a burst of polls; here each waiter takes a ticket and the owner hands over
    to the oldest priority ticket, else the oldest ordinary one.
    """

    def __init__(self):
        self._cond = threading.Condition(threading.Lock())
        self._owner: int | None = None
        self._depth = 0
        self._queues = (collections.deque(), collections.deque())   # (priority, normal)

    def acquire(self, priority: bool = False, timeout: float | None = None) -> bool:
        me = threading.get_ident()
        with self._cond:
            if self._owner == me:
                self._depth += 1
                return True
            if self._owner is None and not self._queues[0] and not self._queues[1]:
                self._owner, self._depth = me, 1
                return True
            ticket = object()
            queue = self._queues[0 if priority else 1]
            queue.append(ticket)
            end = None if timeout is None else time.monotonic() + timeout
            try:
                while not (self._owner is None and self._head() is ticket):
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        return False
                    self._cond.wait(left)
                self._owner, self._depth = me, 1
                return True
            finally:
                queue.remove(ticket) if ticket in queue else None
                self._cond.notify_all()

    def _head(self):
        return self._queues[0][0] if self._queues[0] else (self._queues[1][0] if self._queues[1] else None)

    def release(self) -> None:
        with self._cond:
            if self._owner != threading.get_ident():
                raise RuntimeError("release of a port lock this thread does not hold")
            self._depth -= 1
            if self._depth == 0:
                self._owner = None
                self._cond.notify_all()

    def held_by_me(self) -> bool:
        return self._owner == threading.get_ident()

    def yield_to_priority(self) -> bool:
        """Between two commands of a held exchange: when a priority waiter (a halt) is queued, hand it
        the lock, then take it back ahead of every ordinary waiter. True when it did."""
        me = threading.get_ident()
        with self._cond:
            if self._owner != me or not self._queues[0]:
                return False
            depth, ticket = self._depth, object()
            self._owner, self._depth = None, 0
            self._queues[1].appendleft(ticket)
            self._cond.notify_all()
            try:
                while not (self._owner is None and self._head() is ticket):
                    self._cond.wait()
                self._owner, self._depth = me, depth
            finally:
                self._queues[1].remove(ticket) if ticket in self._queues[1] else None
                self._cond.notify_all()
            return True

    def depth_is_one(self) -> bool:
        return self._owner == threading.get_ident() and self._depth == 1

    @property
    def waiting(self) -> int:
        with self._cond:
            return len(self._queues[0]) + len(self._queues[1])

    @property
    def priority_waiting(self) -> bool:
        return bool(self._queues[0])


class Transport:
    """A serial link from a pyserial URL (see the module docstring).

    Parameters
    ----------
    url : str
        Any pyserial URL or device path.
    baudrate, parity, bytesize, stopbits
        Line settings (ignored by ``socket://``, which is what a device server gives).
        ``parity`` is one of "N", "E", "O", "M", "S".
    timeout : float
        Default seconds for :meth:`read` and for how long :meth:`ensure_open` may wait.
    frames : FrameLog, optional
        Where raw tx/rx chunks are recorded (a new ring buffer by default).
    """

    def __init__(self, url: str, *, baudrate: int = 9600, parity: str = "N", bytesize: int = 8,
                 stopbits: float = 1, timeout: float = 1.0, frames: FrameLog | None = None):
        if not isinstance(url, str) or not url.strip():
            raise ConfigError(f"port must be a pyserial URL or device path, not {url!r}", "port")
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise ConfigError(f"baudrate must be a positive whole number, not {baudrate!r}", "baudrate")
        if str(parity).upper()[:1] not in _PARITIES:
            raise ConfigError(f"parity must be one of {', '.join(_PARITIES)}, not {parity!r}", "parity")
        if bytesize not in (5, 6, 7, 8):
            raise ConfigError(f"bytesize must be 5..8, not {bytesize!r}", "bytesize")
        if stopbits not in _STOPBITS:
            raise ConfigError(f"stopbits must be 1, 1.5 or 2, not {stopbits!r}", "stopbits")
        if not isinstance(timeout, (int, float)) or isinstance(timeout, bool) or not timeout > 0:
            raise ConfigError(f"timeout must be a positive number of seconds, not {timeout!r}", "timeout")
        self.url = url
        self.baudrate, self.parity, self.bytesize, self.stopbits = baudrate, str(parity).upper()[:1], bytesize, stopbits
        self.timeout = float(timeout)
        self.frames = frames if frames is not None else FrameLog()
        self.reconnects = 0
        self.last_error: str | None = None
        self._port = None                  # the pyserial object while connected
        self._port_timeout: float | None = None
        self._io = threading.RLock()       # guards _port against concurrent open/close/io
        self._lock = _FairLock()
        self._wanted = False               # open() called and not closed: a loss should be repaired
        self._lost = False                 # the link broke (as opposed to never opened / closed)
        self._backoff = BACKOFF_START_S
        self._next_attempt = 0.0           # time.monotonic() of the next reopen try
        self._refs = 0                     # shared_transport(): open() calls not yet closed
        self._shared = False
        self._rx_pending = bytearray()     # rx chunks of the current exchange, logged as one frame

    def __repr__(self) -> str:
        return f"Transport({self.url!r}, baudrate={self.baudrate}, {'up' if self.connected else 'down'})"

    # -- link ----------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open the port now (``UnavailableError`` when it can't be had). Opening an open port is a no-op."""
        with self._io:
            if self._shared:
                self._refs += 1
                _reregister(self)
            self._wanted = True
            if self._port is not None:
                return
            try:
                self._open_port()
            except UnavailableError:
                self._schedule_retry()
                if self._shared:
                    # a failed open is no user of the port: else the last close() never closes it
                    self._refs = max(0, self._refs - 1)
                    self._wanted = self._refs > 0
                raise

    def close(self) -> None:
        """Release the port; safe to call twice. A shared transport closes when its last user closes."""
        with self._io:
            if self._shared:
                self._refs = max(0, self._refs - 1)
                if self._refs > 0:
                    return
                _unregister(self)
            self._wanted = False
            self._lost = False
            self._flush_rx()
            self._drop_port()
            self._backoff, self._next_attempt = BACKOFF_START_S, 0.0

    def ensure_open(self, timeout: float | None = None) -> bool:
        """Make sure the link is up; True when it was (re)opened just now, so the unit must re-read state.

        A lost link is retried with exponential backoff (0.1 s doubling to 5 s).
        When the next attempt is further away than ``timeout`` (default: the
        transport's timeout), this raises ``UnavailableError`` saying when it is,
        instead of blocking the caller.
        """
        timeout = self.timeout if timeout is None else timeout
        with self._io:
            if self._port is not None:
                return False
            if not self._wanted:
                # closed by its users (maybe while another thread was mid-command): a retry
                # must not reopen it behind their back, leaking a port nobody will close
                raise UnavailableError(f"{self.url} is closed")
            wait = self._next_attempt - time.monotonic()
            if wait > timeout:
                raise UnavailableError(f"{self.url} is down ({self.last_error or 'not open'}); "
                                       f"next reopen attempt in {wait:.1f} s")
            if wait > 0:
                time.sleep(wait)
            was_lost = self._lost
            try:
                self._open_port()
            except UnavailableError as e:
                self._schedule_retry()
                raise UnavailableError(f"{e}; next attempt in {self._next_attempt - time.monotonic():.1f} s") from None
            self._wanted = True
            if was_lost:
                self.reconnects += 1
            return True

    def mark_down(self, reason: str) -> None:
        """Declare the link lost (e.g. a unit saw the peer vanish); the next ``ensure_open`` reopens it."""
        with self._io:
            self._lose(reason)

    # -- bytes ---------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Send ``data`` (recorded as one tx frame). ``UnavailableError`` when the link is down or breaks."""
        data = bytes(data)
        with self._io:
            port = self._require()
            try:
                port.write(data)
                port.flush()
            except (serial.SerialException, OSError, ValueError) as e:
                self._lose(f"write failed: {e}")
                raise UnavailableError(f"{self.url}: write failed: {e}") from e
            self._flush_rx()
        self.frames.add("tx", data)

    def read(self, max_bytes: int = 4096, timeout: float | None = None) -> bytes:
        """Up to ``max_bytes``: waits at most ``timeout`` s for the first byte, then takes what has arrived.

        Returns b"" on timeout. ``UnavailableError`` when the link is down or breaks.
        """
        timeout = self.timeout if timeout is None else max(0.0, float(timeout))
        with self._io:
            port = self._require()
            try:
                self._set_timeout(port, timeout)
                data = bytearray(port.read(1))
                if data and max_bytes > 1:
                    n = port.in_waiting
                    while n and len(data) < max_bytes:
                        more = port.read(min(n, max_bytes - len(data)))
                        if not more:
                            break
                        data += more
                        n = port.in_waiting
            except (serial.SerialException, OSError, ValueError) as e:
                # includes pyserial's "device reports readiness to read but returned no data"
                # (a USB adapter unplugged) and "socket disconnected"
                self._flush_rx()
                self._lose(f"read failed: {e}")
                raise UnavailableError(f"{self.url}: {e}") from e
            # a reply trickles in a byte or two per read at 9600 baud: log it as one rx frame,
            # closed by the next write, a read that times out, or the end of the exchange
            self._rx_pending += data
            if not data or not self._lock.held_by_me():
                self._flush_rx()
        return bytes(data)

    def silence_hint(self) -> str:
        """What to check when a unit sent nothing at all (appended to a timeout's message)."""
        return (f"; nothing came back: check the unit's power and cable, its baud rate (this port: {self.baudrate}) "
                f"and that no other program holds {self.url} (a device server or simulator serves one client at a time)")

    def reset_input(self) -> bytes:
        """Discard whatever has arrived and not been read (stale replies, line noise); logged as rx.

        Returns what was discarded, so a protocol with unsolicited messages can look for them."""
        with self._io:
            port = self._require()
            try:
                self._set_timeout(port, 0)
                stale = bytearray()
                while len(stale) < 65536:
                    n = port.in_waiting
                    if not n:
                        break
                    chunk = port.read(n)
                    if not chunk:
                        break
                    stale += chunk
                port.reset_input_buffer()
            except (serial.SerialException, OSError, ValueError) as e:
                self._lose(f"reset failed: {e}")
                raise UnavailableError(f"{self.url}: {e}") from e
            self._flush_rx()
        if stale:
            self.frames.add("rx", bytes(stale))
        return bytes(stale)

    @contextlib.contextmanager
    def exchange(self, priority: bool = False, timeout: float | None = None):
        """Exclusive use of the port for one command (reentrant for the holding thread).

        Waiters are served in arrival order; ``priority=True`` (halt) goes ahead
        of every ordinary waiter. With ``timeout`` set, ``CommandTimeout`` when the
        port is not free by then.
        """
        if not self._lock.acquire(priority, timeout):
            raise CommandTimeout(f"{self.url} stayed busy for {timeout:.1f} s")
        try:
            yield self
        finally:
            if self._lock.depth_is_one():
                with self._io:
                    self._flush_rx()
            self._lock.release()

    @property
    def waiting(self) -> int:
        """How many threads wait for :meth:`exchange` (diagnostics)."""
        return self._lock.waiting

    def yield_to_priority(self) -> bool:
        """Within an exchange, between two complete commands: let a waiting halt have the port now,
        and get it back before any ordinary waiter. True when a halt went meanwhile, so what was read
        before it may be stale. A poll of several queries holds the port for all of them (tens of
        milliseconds at 9600 baud), and a halt must not wait for the rest of it."""
        return self._lock.yield_to_priority()

    @property
    def priority_waiting(self) -> bool:
        """Whether a ``priority=True`` exchange (a halt) waits for the port: the holder should not retry."""
        return self._lock.priority_waiting

    # -- internals -----------------------------------------------------------------------
    def _require(self):
        if self._port is None:
            why = f" ({self.last_error})" if self.last_error and self._lost else ""
            raise UnavailableError(f"{self.url} is not open{why}")
        return self._port

    def _open_port(self) -> None:
        try:
            port = serial.serial_for_url(self.url, do_not_open=True)
            port.baudrate = self.baudrate
            port.parity = _PARITIES[self.parity]
            port.bytesize = self.bytesize
            port.stopbits = _STOPBITS[self.stopbits]
            port.timeout = self.timeout
            port.write_timeout = max(self.timeout, 1.0)
            port.open()
        except (serial.SerialException, OSError, ValueError) as e:
            self.last_error = f"can't open: {e}"
            raise UnavailableError(f"can't open {self.url}: {e}") from e
        self._port, self._port_timeout = port, self.timeout
        self._lost = False
        self._backoff, self._next_attempt = BACKOFF_START_S, 0.0

    def _set_timeout(self, port, timeout: float) -> None:
        # reconfiguring a real tty costs termios calls: only when it changes
        if self._port_timeout != timeout:
            port.timeout = timeout
            self._port_timeout = timeout

    def _flush_rx(self) -> None:
        if self._rx_pending:
            self.frames.add("rx", bytes(self._rx_pending))
            self._rx_pending.clear()

    @property
    def next_attempt_in(self) -> float:
        """Seconds until a lost or unopened port may be reopened (0: now)."""
        return max(0.0, self._next_attempt - time.monotonic())

    def retry_now(self) -> None:
        """Make the next reopen attempt due now (someone fixed the cable: don't sit out the backoff);
        the backoff itself grows on as before if that attempt fails."""
        self._next_attempt = 0.0

    def _schedule_retry(self) -> None:
        self._next_attempt = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2, BACKOFF_MAX_S)

    def _lose(self, reason: str) -> None:
        self.last_error = reason
        if self._port is not None:
            self._drop_port()
            self._lost = True
            # the first reopen may go at once; failures then back off
            self._next_attempt = time.monotonic()

    def _drop_port(self) -> None:
        port, self._port = self._port, None
        if port is None:
            return
        try:
            if type(port) is _SocketSerial and port._socket is not None:
                # pyserial's socket close sleeps 0.3 s "for quick reconnects"; a device server
                # (and our simulator) queues a reconnect in its backlog, so skip the wait
                sock, port._socket = port._socket, None
                port.is_open = False
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()
            else:
                port.close()
        except Exception:   # a broken port may fail to close; it is gone either way
            pass


# -- several units on one port (RS-485 multi-drop) -----------------------------------------

_shared: dict[str, Transport] = {}
_shared_lock = threading.Lock()


def shared_transport(url: str, **kw) -> Transport:
    """The one Transport for ``url`` in this process (created on first use).

    Each user calls ``open()`` once and ``close()`` once; the port really closes
    when the last user closes. Line settings must agree between users
    (``ConfigError`` naming the setting otherwise).
    """
    with _shared_lock:
        t = _shared.get(url)
        if t is None:
            t = Transport(url, **kw)
            t._shared = True
            _shared[url] = t
            return t
    probe = Transport(url, **kw)
    for key in ("baudrate", "parity", "bytesize", "stopbits"):
        if getattr(probe, key) != getattr(t, key):
            raise ConfigError(f"{url} is already open with {key}={getattr(t, key)!r}, not {getattr(probe, key)!r}; "
                              f"units sharing a bus must agree", key)
    return t


def _reregister(t: Transport) -> None:
    with _shared_lock:
        _shared.setdefault(t.url, t)


def _unregister(t: Transport) -> None:
    with _shared_lock:
        if _shared.get(t.url) is t:
            del _shared[t.url]
