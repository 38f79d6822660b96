"""One RTSP session: a client's stream of one head, over UDP or interleaved on its RTSP connection.

A session starts at a keyframe (it drops whatever comes before the first one), numbers its packets,
and stamps them ``offset + frame time x 90 kHz`` with a random offset of its own (RFC 3550 5.1). Over
TCP a client that can't keep up never grows a backlog: while more than ``MAX_BACKLOG_BYTES`` wait to
be sent, frames are dropped until the next keyframe (asked for at once); a client stuck beyond
``STALL_S`` is closed.
"""

from __future__ import annotations

import secrets
import time

from . import rtp

MAX_BACKLOG_BYTES = 1 << 20
STALL_S = 10.0
SR_EVERY_S = 1.0


class Session:
    def __init__(self, head: str, encoder, *, transport, writer=None, udp=None, peer_ip: str | None = None):
        self.id = secrets.token_hex(8)
        self.head, self.encoder, self.transport = head, encoder, transport
        self.writer, self.udp, self.peer_ip = writer, udp, peer_ip
        self.ssrc = secrets.randbits(32)
        self.seq = secrets.randbits(16)
        self.offset = secrets.randbits(32)
        self.playing = False
        self.last_seen = time.monotonic()
        self.packets = self.octets = 0
        self.dropped = 0
        self._waiting_key = True
        self._stalled_since: float | None = None
        self._last_sr = 0.0
        self.closed = False

    def touch(self) -> None:
        self.last_seen = time.monotonic()

    def play(self) -> None:
        if not self.playing:
            self.playing = True
            self._waiting_key = True
            self.encoder.subscribe(self)

    def pause(self) -> None:
        if self.playing:
            self.playing = False
            self.encoder.unsubscribe(self)

    def close(self) -> None:
        self.pause()
        self.closed = True

    # -- what the encoder calls (on the door's loop) -------------------------------------------------
    def deliver(self, au) -> None:
        if self.closed:
            return
        if self.transport.tcp and self._backlogged():
            self._waiting_key = True
            self.dropped += 1
            self.encoder.request_keyframe()
            return
        if self._waiting_key:
            if not au.keyframe:
                return
            self._waiting_key = False
        ts = (self.offset + au.rtp_time) & 0xFFFFFFFF
        last = len(au.payloads) - 1
        tcp = self.transport.tcp
        if tcp and self.writer.transport.is_closing():   # gone meanwhile: the frame goes nowhere
            return
        out = []
        for i, payload in enumerate(au.payloads):
            head = rtp.header(seq=self.seq, timestamp=ts, ssrc=self.ssrc, marker=i == last)
            self.seq = (self.seq + 1) & 0xFFFF
            if tcp:
                out += (self._interleaved(0, rtp.HEADER_BYTES + len(payload)), head, payload)
            else:
                self.udp[0].sendto(head + payload, (self.peer_ip, self.transport.client_ports[0]))
            self.octets += len(payload)
        self.packets += len(au.payloads)
        if tcp:
            self.writer.writelines(out)   # one write for the frame's packets
        now = time.monotonic()
        if now - self._last_sr >= SR_EVERY_S:
            self._last_sr = now
            self._send(1, rtp.sender_report(ssrc=self.ssrc, ntp_s=time.time() - (now - au.started),
                                            timestamp=ts, packets=self.packets, octets=self.octets))

    def _interleaved(self, which: int, length: int) -> bytes:
        """The 4 bytes before a packet interleaved on the RTSP connection (RFC 2326 10.12)."""
        return b"$" + bytes((self.transport.interleaved[which],)) + length.to_bytes(2, "big")

    def _send(self, which: int, data: bytes) -> None:
        if self.transport.tcp:
            if self.writer.transport.is_closing():
                return
            self.writer.write(self._interleaved(which, len(data)) + data)
        else:
            port = self.transport.client_ports[which]
            self.udp[which].sendto(data, (self.peer_ip, port))

    def _backlogged(self) -> bool:
        transport = self.writer.transport
        if transport.is_closing():
            return True
        if transport.get_write_buffer_size() <= MAX_BACKLOG_BYTES:
            self._stalled_since = None
            return False
        now = time.monotonic()
        self._stalled_since = self._stalled_since or now
        if now - self._stalled_since > STALL_S:
            self.close()
            transport.abort()   # a client stuck this long has gone; its connection's handler ends with it
        return True
