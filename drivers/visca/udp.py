"""``visca-udp://HOST:PORT`` for pyserial: VISCA over IP's UDP datagrams behind the serial-port API.

One ``write`` is one datagram (the driver writes whole messages); ``read``
returns the datagrams received, back to back, so the 8-byte headers keep them
apart (:func:`drivers.visca.codec.decode_ip`). A lost datagram is lost whole,
never half. ``drivers.visca`` registers the handler on import; pyserial finds
it as ``drivers.visca.protocol_visca-udp``. The port defaults to Sony's 52381.
"""

from __future__ import annotations

import select
import socket
import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, Timeout

DEFAULT_PORT = 52381


def parse_url(url: str) -> tuple[str, int]:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme.lower() != "visca-udp" or not parts.hostname:
        raise SerialException(f"expected visca-udp://HOST[:PORT], not {url!r}")
    try:
        port = parts.port or DEFAULT_PORT
    except ValueError:
        raise SerialException(f"bad port in {url!r}") from None
    return parts.hostname, port


class Serial(SerialBase):
    """A connected UDP socket that looks like a serial port (baud rate and line settings are ignored)."""

    def open(self):
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        host, port = parse_url(self.portstr)
        try:
            self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._socket.connect((host, port))
            self._socket.setblocking(False)
        except OSError as e:
            self._socket = None
            raise SerialException(f"could not open {self.portstr}: {e}") from e
        self._buffer = bytearray()
        self.is_open = True

    def _reconfigure_port(self):
        pass

    def from_url(self, url):
        return parse_url(url)

    def close(self):
        if self.is_open and self._socket is not None:
            try:
                self._socket.close()
            except OSError:
                pass
            self._socket = None
        self.is_open = False

    def _pull(self, wait: float) -> None:
        """Receive every datagram waiting (after at most ``wait`` s for the first) into the buffer."""
        try:
            ready, _, _ = select.select([self._socket], [], [], max(0.0, wait))
            while ready:
                try:
                    self._buffer += self._socket.recv(65535)
                except BlockingIOError:
                    return
                ready, _, _ = select.select([self._socket], [], [], 0)
        except ConnectionRefusedError as e:      # ICMP port unreachable: nobody listens there
            raise SerialException(f"{self.portstr}: {e}") from e
        except (OSError, ValueError) as e:
            raise SerialException(f"{self.portstr}: {e}") from e

    @property
    def in_waiting(self):
        if not self.is_open:
            raise PortNotOpenError()
        self._pull(0)
        return len(self._buffer)

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        timeout = Timeout(self._timeout)
        while not self._buffer:
            left = timeout.time_left()
            self._pull(0.05 if left is None else left)
            if timeout.expired():
                break
        out = bytes(self._buffer[:size])
        del self._buffer[:size]
        return out

    def write(self, data):
        if not self.is_open:
            raise PortNotOpenError()
        try:
            return self._socket.send(bytes(data))
        except OSError as e:
            raise SerialException(f"{self.portstr}: write failed: {e}") from e

    def reset_input_buffer(self):
        if not self.is_open:
            raise PortNotOpenError()
        self._pull(0)
        self._buffer.clear()

    def reset_output_buffer(self):
        pass

    def flush(self):
        pass

    @property
    def cts(self):
        return True

    @property
    def dsr(self):
        return True

    @property
    def ri(self):
        return False

    @property
    def cd(self):
        return True

    def _update_rts_state(self):
        pass

    def _update_dtr_state(self):
        pass

    def _update_break_state(self):
        pass


