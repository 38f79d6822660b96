"""One VISCA exchange on the wire: a packet out, its answer back, serial or VISCA over IP.

Serial replies carry no tag: they are matched by kind and socket (an inquiry takes
``z0 50 <data>``, a move its ACK, a drive its ACK and Completion, a cancel its socket's
``04``/``05``). Over IP each reply carries its command's sequence number; a command is
retransmitted under its own number (the camera runs each number once), an inquiry asked
again under a new one (a fresh answer). Replies to nothing in flight (an earlier move's
Completion, the camera restarting) go to ``on_async``; the unit decides what they mean.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable

from ..errors import CommandTimeout, ProtocolError
from . import codec as c


class Wire:
    """The exchanges of one camera on ``transport`` (the caller holds ``transport.exchange()``).

    ``busy`` is the unit's set of sockets holding its moves (a Completion on one of them is not
    a drive's answer); ``stats`` the unit's counters; ``reply_timeout()`` seconds per command.
    """

    def __init__(self, transport, address: int, *, ip: bool, retransmit_s: float, busy: set,
                 stats: dict, reply_timeout: Callable[[], float], on_async: Callable[[c.Reply], None]):
        self.transport, self.address, self.ip = transport, address, ip
        self.retransmit_s = retransmit_s
        self.busy, self.stats, self.reply_timeout, self.on_async = busy, stats, reply_timeout, on_async
        self.seq = random.randrange(1, 1 << 30)       # a new process never reuses an old session's numbers
        self.rxbuf = bytearray()

    def next_seq(self) -> int:
        self.seq = (self.seq + 1) % c.SEQ_MOD
        return self.seq

    # serial: replies are matched by kind and socket, in order
    def exchange_serial(self, packet: bytes, what: str, expect: str) -> c.Reply:
        t = self.transport
        self.absorb(t.reset_input())
        t.write(packet)
        end = time.monotonic() + self.reply_timeout()
        acked: int | None = None
        while True:
            while True:
                used, reply = c.decode_reply(self.rxbuf)
                if not used:
                    break
                del self.rxbuf[:used]
                if reply is None:
                    self.stats["noise"] += 1        # bytes no reply explains: the line is damaging them
                    continue
                answer = self.answer(reply, expect, packet, acked)
                if answer == "ack":
                    acked = reply.socket
                elif answer:
                    return reply if acked is None or reply.kind == "error" else c.Reply(reply.sender, "ack", acked)
                else:
                    self.on_async(reply)
            if acked is not None and expect == "move":
                return c.Reply(self.address, "ack", acked)
            left = end - time.monotonic()
            if left <= 0:
                got = f" (got {bytes(self.rxbuf).hex(' ')})" if self.rxbuf else t.silence_hint()
                raise CommandTimeout(f"VISCA camera {self.address} gave no reply to {what} within "
                                     f"{self.reply_timeout():.2f} s{got}")
            self.rxbuf += t.read(64, left)

    def answer(self, r: c.Reply, expect: str, packet: bytes, acked: int | None):
        """Whether ``r`` answers the command in flight: "ack" (more to come), True (the answer) or False."""
        if expect == "address_set":
            return r.kind == "address_set"
        if r.sender != self.address:
            return False
        if r.kind == "error":
            if expect == "cancel":
                return r.socket == packet[1] & 0x0F
            return r.socket == 0 or (expect in ("move", "drive") and r.code == c.ERR_NOT_EXECUTABLE)
        if expect == "inquiry":
            return r.kind == "completion" and r.socket == 0 and bool(r.data)
        if expect == "clear":
            return r.kind == "completion" and r.socket == 0 and not r.data
        if expect in ("move", "drive"):
            if r.kind == "ack" and acked is None:
                # (even on a socket thought busy: its Completion was lost, and the camera has freed it)
                return "ack" if expect == "drive" else True
            # a drive completes at once; some cameras skip its ACK (obs-ptz tolerates it)
            return expect == "drive" and r.kind == "completion" and r.socket in c.SOCKETS and \
                (r.socket == acked or (acked is None and r.socket not in self.busy))
        return False

    # VISCA over IP: replies carry the command's sequence number
    def exchange_ip(self, packet: bytes, what: str, expect: str, ip_type: int, retransmissions: int) -> c.Reply:
        t = self.transport
        end = time.monotonic() + self.reply_timeout()
        inquiry = expect == "inquiry"
        seq = self.next_seq()
        datagram = c.ip_packet(c.IP_INQUIRY if inquiry else ip_type, seq, packet)
        acked: int | None = None
        sent = 0
        while True:
            self.absorb_ip(t.reset_input())
            if sent:
                self.stats["retransmissions"] += 1
                if inquiry:          # asked again under a new number: a fresh answer, not a kept one
                    seq = self.next_seq()
                    datagram = c.ip_packet(c.IP_INQUIRY, seq, packet)
            t.write(datagram)
            sent += 1
            resend = min(end, time.monotonic() + self.retransmit_s)
            while True:
                msg = self.next_ip(resend)
                if msg is None:
                    break
                if msg.seq != seq:
                    if msg.type == c.IP_REPLY:
                        r = c.parse_reply(msg.payload)
                        if r is not None:
                            self.on_async(r)
                    self.stats["stale_replies"] += 1
                    continue
                if msg.type == c.IP_CONTROL_REPLY:
                    if msg.payload == c.IP_ERR_SEQUENCE:
                        # the camera lost our session (it restarted): nothing was executed
                        self.ip_reset()
                        seq = self.next_seq()
                        datagram = c.ip_packet(c.IP_INQUIRY if inquiry else ip_type, seq, packet)
                        sent = 0
                        break
                    raise ProtocolError(f"VISCA camera {self.address} refused the message for {what} "
                                        f"(control reply {msg.payload.hex(' ')})")
                r = c.parse_reply(msg.payload)
                if r is None:
                    continue
                answer = self.answer(r, expect, packet, acked)
                if answer == "ack":
                    acked = r.socket
                    continue
                if answer:
                    return r if acked is None or r.kind == "error" else c.Reply(r.sender, "ack", acked)
                self.on_async(r)
            if acked is not None:               # a drive's ACK came and its Completion was lost: enough
                return c.Reply(self.address, "ack", acked)
            if time.monotonic() >= end or sent > retransmissions:
                raise CommandTimeout(f"VISCA camera {self.address} gave no reply to {what} within "
                                     f"{self.reply_timeout():.2f} s ({sent} sends){t.silence_hint()}")

    def next_ip(self, until: float) -> c.IpPacket | None:
        while True:
            used, msg = c.decode_ip(self.rxbuf)
            if used:
                del self.rxbuf[:used]
                if msg is not None:
                    return msg
                continue
            left = until - time.monotonic()
            if left <= 0:
                return None
            self.rxbuf += self.transport.read(512, left)

    def ip_reset(self) -> None:
        """RESET the camera's sequence state for us (retransmitted until it is acknowledged)."""
        t = self.transport
        end = time.monotonic() + self.reply_timeout()
        seq = self.next_seq()
        datagram = c.ip_packet(c.IP_CONTROL, seq, c.IP_RESET)
        while time.monotonic() < end:
            self.absorb_ip(t.reset_input())
            t.write(datagram)
            resend = min(end, time.monotonic() + self.retransmit_s)
            while True:
                msg = self.next_ip(resend)
                if msg is None:
                    break
                if msg.type == c.IP_CONTROL_REPLY and msg.seq == seq and msg.payload == c.IP_RESET:
                    self.stats["resets"] += 1
                    return
        raise CommandTimeout(f"VISCA camera on {t.url} did not acknowledge the sequence RESET within "
                             f"{self.reply_timeout():.2f} s{t.silence_hint()}")

    def absorb(self, stale: bytes) -> None:
        buf = bytearray(stale)
        while True:
            used, reply = c.decode_reply(buf)
            if not used:
                return
            del buf[:used]
            if reply is not None:
                self.on_async(reply)

    def absorb_ip(self, stale: bytes) -> None:
        buf = bytearray(stale)
        while True:
            used, msg = c.decode_ip(buf)
            if not used:
                return
            del buf[:used]
            if msg is not None and msg.type == c.IP_REPLY:
                r = c.parse_reply(msg.payload)
                if r is not None:
                    self.on_async(r)
