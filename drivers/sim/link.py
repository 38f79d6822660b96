"""What a protocol engine talks through: one client connection's byte stream.

The servers (TCP, pty, the in-process ``sim://`` handler) implement this and
apply baud pacing and the rig's faults; engines only read and write bytes.
"""

from __future__ import annotations

from typing import Protocol


class Link(Protocol):
    def read(self, timeout: float) -> bytes:
        """Bytes the client sent (at least one), or b"" when ``timeout`` passes with none.

        Raises ``EOFError`` once the client is gone.
        """

    def write(self, data: bytes) -> None:
        """Send bytes to the client, paced at the rig's baud rate, faults applied."""

    @property
    def closed(self) -> bool:
        """True once the connection has ended (client left, or a fault cut it)."""


class Engine(Protocol):
    """A unit's firmware: serves one connection at a time until it ends."""

    def serve(self, link: Link) -> None:
        """Read commands from ``link`` and answer them as the real unit would; return when it closes."""
