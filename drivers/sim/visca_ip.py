"""VISCA over IP for a simulated camera: UDP (Sony's port 52381), the 8-byte header, sequence numbers, faults.

Each datagram is one message: payload type, length, sequence number, payload
(:func:`drivers.visca.codec.ip_packet`). What the camera does with them:

- Control RESET (``02 00 00 01 <seq> 01``) clears the controller's sequence
  state and answers ``02 01 00 01 <seq> 01``. A RESET repeated with the
  sequence number of the last one honoured (a duplicate, a retransmission) is
  answered again without clearing anything.
- A command or inquiry is executed once per sequence number: the first time a
  number is seen its payload goes to the engine and every reply it causes
  (ACK, Completion, error, inquiry data; a Completion seconds later too) is
  sent with that number and kept. A message with a number already seen (the
  controller retransmitting, or the network duplicating) is answered with the
  replies kept so far and not executed. A number lower than the highest seen
  since the last RESET (a stale message overtaken by later ones) is refused
  with the control reply ``0F 01`` (abnormal sequence number) and not executed.
  So a lossy, duplicating, reordering link never moves the head twice.
  State is per controller (host, port).
- Faults, each way and per datagram (the rig's ``[faults]``): ``datagram_loss``
  drops it, ``datagram_duplicate`` delivers it twice, ``datagram_reorder``
  holds it back ``reorder_ms`` (random up to that) so later ones overtake it.
  ``latency_ms`` delays every reply.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import random
import select
import socket
import threading
import time

from drivers.visca import codec as c

DEFAULT_PORT = 52381
_KEPT = 256                 # sequence numbers whose replies a controller session keeps


class _Session:
    def __init__(self):
        self.reset_seq: int | None = None
        self.highest: int | None = None
        self.replies: collections.OrderedDict[int, list[bytes]] = collections.OrderedDict()


class UdpServer:
    """A VISCA-over-IP camera port on UDP ``host:port`` in front of ``engine`` (a :class:`ViscaEngine`)."""

    def __init__(self, engine, faults=None, rng: random.Random | None = None, host: str = "127.0.0.1",
                 port: int = 0):
        self.engine = engine
        self.faults = faults
        self.rng = rng or random.Random(0)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self.address = self._sock.getsockname()[:2]
        self.sessions: dict[tuple, _Session] = {}
        self.received = self.sent = self.dropped = self.duplicated = self.reordered = 0
        self.refused_stale = self.replayed = 0
        self._queue: list = []                  # (due, n, kind, data, peer): delayed deliveries both ways
        self._n = itertools.count()
        self._qlock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim-visca-udp-{self.address[1]}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"visca-udp://{self.address[0]}:{self.address[1]}"

    # -- faults -----------------------------------------------------------------------------------
    def _rate(self, key: str) -> float:
        return float(getattr(self.faults, key, 0.0) or 0.0) if self.faults is not None else 0.0

    def _schedule(self, kind: str, data: bytes, peer, delay: float = 0.0) -> None:
        """Pass one datagram (``kind`` "in" to the camera, "out" to the controller) through the faults."""
        rng = self.rng
        copies = 1
        if rng.random() < self._rate("datagram_loss"):
            self.dropped += 1
            return
        if rng.random() < self._rate("datagram_duplicate"):
            copies = 2
            self.duplicated += 1
        now = time.monotonic()
        with self._qlock:
            for k in range(copies):
                hold = delay + (0.002 * k)
                if rng.random() < self._rate("datagram_reorder"):
                    hold += rng.uniform(0.001, max(0.002, self._rate("reorder_ms") / 1000.0 or 0.03))
                    self.reordered += 1
                heapq.heappush(self._queue, (now + hold, next(self._n), kind, data, peer))

    def _latency(self) -> float:
        return self._rate("latency_ms") / 1000.0

    # -- the loop ---------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            with self._qlock:
                wait = self._queue[0][0] - time.monotonic() if self._queue else self.engine.TICK_S
            try:
                ready, _, _ = select.select([self._sock], [], [], max(0.0, min(wait, self.engine.TICK_S)))
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data, peer = self._sock.recvfrom(2048)
                except OSError:
                    continue
                self.received += 1
                self._schedule("in", data, peer)
            self._deliver_due()
            self.engine.tick()

    def _deliver_due(self) -> None:
        while True:
            with self._qlock:
                if not self._queue or self._queue[0][0] > time.monotonic():
                    return
                _, _, kind, data, peer = heapq.heappop(self._queue)
            if kind == "out":
                try:
                    self._sock.sendto(data, peer)
                    self.sent += 1
                except OSError:
                    pass
            else:
                self._message(data, peer)

    def _reply(self, peer, kind: int, seq: int, payload: bytes) -> None:
        self._schedule("out", c.ip_packet(kind, seq, payload), peer, self._latency())

    def _message(self, data: bytes, peer) -> None:
        used, msg = c.decode_ip(data)
        if msg is None or used != len(data):
            return                                   # not one whole message: what a camera drops
        s = self.sessions.setdefault(peer, _Session())
        if msg.type == c.IP_CONTROL:
            if msg.payload == c.IP_RESET:
                if msg.seq != s.reset_seq:
                    s.reset_seq, s.highest = msg.seq, None
                    s.replies.clear()
                self._reply(peer, c.IP_CONTROL_REPLY, msg.seq, c.IP_RESET)
            else:
                self._reply(peer, c.IP_CONTROL_REPLY, msg.seq, c.IP_ERR_MESSAGE)
            return
        if msg.type not in (c.IP_COMMAND, c.IP_INQUIRY, c.IP_SETTING):
            self._reply(peer, c.IP_CONTROL_REPLY, msg.seq, c.IP_ERR_MESSAGE)
            return
        kept = s.replies.get(msg.seq)
        if kept is not None:
            self.replayed += 1
            for payload in list(kept):
                self._reply(peer, c.IP_REPLY, msg.seq, payload)
            return
        if s.highest is not None and msg.seq < s.highest:
            self.refused_stale += 1
            self._reply(peer, c.IP_CONTROL_REPLY, msg.seq, c.IP_ERR_SEQUENCE)
            return
        s.highest = msg.seq
        kept = s.replies[msg.seq] = []
        while len(s.replies) > _KEPT:
            s.replies.popitem(last=False)

        def send(payload: bytes, seq=msg.seq, kept=kept) -> None:
            kept.append(bytes(payload))
            self._reply(peer, c.IP_REPLY, seq, payload)

        self.engine.receive(msg.payload, send, ip=True)

    def close(self, timeout: float = 1.0) -> None:
        self._stop.set()
        self._thread.join(timeout)
        try:
            self._sock.close()
        except OSError:
            pass
