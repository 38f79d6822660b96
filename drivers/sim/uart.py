"""A unit's transmit buffer: the firmware goes on reading and executing commands while its earlier
replies still leave at the wire's pace.

A controller's UART sends from a buffer (the D46 keeps ~100 bytes of output, its manual's RS-485
section says), so a halt typed behind four queries stops the head as soon as it arrives, not after
the four replies are out. Without this an engine would write each reply through the paced link
before reading its next command, and a host that types ahead would see its halt executed late.
"""

from __future__ import annotations

import collections
import threading


class TxBuffer:
    """A ``Link`` whose ``write`` queues (blocking only while ``capacity`` bytes are still unsent);
    one thread sends the chunks, in order and one ``write`` each, through the real link."""

    def __init__(self, link, capacity: int = 100):
        self.link = link
        self.capacity = capacity
        self._chunks: collections.deque[bytes] = collections.deque()
        self._unsent = 0
        self._cond = threading.Condition()
        self._stopping = False
        self._failed = False
        self._thread = threading.Thread(target=self._send, daemon=True, name="sim-uart-tx")
        self._thread.start()

    @property
    def closed(self) -> bool:
        return self._failed or self.link.closed

    def read(self, timeout: float) -> bytes:
        return self.link.read(timeout)

    def write(self, data: bytes) -> None:
        data = bytes(data)
        if not data:
            return
        with self._cond:
            # a full buffer holds the firmware up, as a real one does; a first chunk always goes in
            while self._unsent and self._unsent + len(data) > self.capacity and not self.closed:
                self._cond.wait(0.05)
            if self.closed:
                raise EOFError("the link closed")
            self._chunks.append(data)
            self._unsent += len(data)
            self._cond.notify_all()

    def close(self, timeout: float = 1.0) -> None:
        """Let what is queued go out (up to ``timeout``), then stop the sending thread."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(timeout)

    def _send(self) -> None:
        while True:
            with self._cond:
                while not self._chunks and not self._stopping:
                    self._cond.wait()
                if not self._chunks:
                    return
                data = self._chunks[0]
            try:
                self.link.write(data)
            except (EOFError, OSError):
                with self._cond:
                    self._failed = True
                    self._chunks.clear()
                    self._unsent = 0
                    self._cond.notify_all()
                return
            with self._cond:
                self._chunks.popleft()
                self._unsent -= len(data)
                self._cond.notify_all()
