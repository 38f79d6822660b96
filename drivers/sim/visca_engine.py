"""The firmware of a simulated VISCA camera's pan-tilt (Sony EVI/SRG/BRC, PTZOptics...), byte for byte.

What it does, and where from (``reference/protocols.md`` 3 and 5.4):

- Packets ``8x ... FF`` split on ``FF`` (:func:`drivers.visca.codec.decode`);
  those for another address pass by unanswered, as on a daisy chain.
  Address set ``88 30 01 FF`` takes address 1 and answers ``88 30 02 FF``;
  the broadcast IF_Clear ``88 01 00 01 FF`` is echoed; IF_Clear to this camera
  answers ``z0 50 FF``. Both empty the command buffers and stop the head.
- Two sockets. A command that moves the head takes a free one and answers
  ``z0 4y FF`` (ACK); its Completion ``z0 5y FF`` follows when the move ends:
  at once for a drive (jog, stop), when the head comes to rest for absolute,
  relative, home and reset. Every move command still executing when the head
  comes to rest completes then (a later target takes over the axes on the fly).
  With both sockets busy a move command is refused ``z0 60 03 FF`` (buffer
  full) and not executed. Cancel ``8x 2y FF`` stops the head and answers
  ``z0 6y 04 FF`` (cancelled), or ``z0 6y 05 FF`` (no socket) when y is empty.
- Inquiries take no socket and get no ACK: ``z0 50 <data> FF``. Position:
  signed 16-bit counts in nibbles; max speed ``18 14``; version: vendor 0x0020
  (Sony), model 0x0500, ROM 0x0100, 2 sockets.
- Speeds 01..18 (pan) and 01..14 (tilt); 0 is a syntax error ``z0 60 02 FF``
  (the BRC-300 of obs-ptz #40), as is anything unknown or malformed; a packet
  longer than 16 bytes is a message length error ``z0 60 01 FF``. A speed byte
  means ``max_speed * byte / 0x18`` counts/s (linear; real cameras have
  their own tables), so 0x18 is the rig's ``max_speed`` and tilt tops out at
  0x14, 5/6 of it.
- A target outside the rig's limits is ``z0 6y 41 FF`` (not executable) with
  no motion; so is a move command during a reset.
- Counts are the rig's steps (``nominal_resolution_arcsec`` tells a driver
  how big; the EVI-D70 example rig has 0.075 degree a count).

VISCA over IP (:mod:`drivers.sim.visca_ip`) hands each payload to
:meth:`ViscaEngine.receive` with ``ip=True``: the camera is then address 1,
as Sony's VISCA over IP fixes it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from drivers.visca import codec as c

Send = Callable[[bytes], None]


class ViscaEngine:
    """One VISCA camera: ``serve(link)`` answers one serial connection; ``receive`` one packet from any port."""

    protocol = "visca"
    TICK_S = 0.005          # how often a serial link is looked at for motions that ended

    def __init__(self, head, rig):
        self.head = head
        hr = getattr(rig, "head", rig)
        self.address = int(hr.address)
        self.max_speed = float(hr.max_speed)
        self.pan_limits = tuple(hr.pan_limits)
        self.tilt_limits = tuple(hr.tilt_limits)
        self.sockets: dict[int, tuple[Send, int] | None] = {1: None, 2: None}   # (send, address answered as)
        self.resetting = False
        self.executed: list[c.Command] = []     # every move command acted on, in order (a retransmitted one twice)
        self._lock = threading.RLock()

    # -- serial -------------------------------------------------------------------------------
    def serve(self, link) -> None:
        buf = bytearray()
        while not link.closed:
            try:
                data = link.read(self.TICK_S)
            except (EOFError, OSError):
                return
            buf += data
            while True:
                used, packet = c.decode(buf)
                if not used:
                    break
                del buf[:used]
                if packet is not None:
                    self.receive(packet, link.write)
            if len(buf) > 64:       # no terminator for a long while: line noise
                buf.clear()
            self.tick()

    # -- one packet -----------------------------------------------------------------------------
    def receive(self, packet: bytes, send: Send, *, ip: bool = False) -> None:
        """Act on one packet from the controller; answers (and later Completions) go to ``send``."""
        if packet and packet[0] >= 0x90:
            return                  # another camera's reply passing along the chain
        me = 1 if ip else self.address
        with self._lock:
            try:
                cmd = c.parse_command(packet)
            except c.ViscaSyntaxError as e:
                if packet and (packet[0] == c.BROADCAST or packet[0] & 0x07 == me or len(packet) > c.MAX_PACKET):
                    send(c.error(me, 0, e.code))
                return
            if cmd.address is None:
                self._broadcast(cmd, packet, send)
                return
            if cmd.address != me:
                return
            self._handle(cmd, me, send)

    def _broadcast(self, cmd: c.Command, packet: bytes, send: Send) -> None:
        if cmd.kind == "address_set":
            self.address = 1
            send(c.address_set_reply(2))
        else:
            self._clear()
            send(packet)

    def _handle(self, cmd: c.Command, me: int, send: Send) -> None:
        if cmd.kind == "if_clear":
            self._clear()
            send(c.completion(me, 0))
        elif cmd.kind == "cancel":
            if self.sockets[cmd.socket] is None:
                send(c.error(me, cmd.socket, c.ERR_NO_SOCKET))
            else:
                self.sockets[cmd.socket] = None
                self._halt()
                send(c.error(me, cmd.socket, c.ERR_CANCELLED))
        elif cmd.is_inquiry:
            send(c.completion(me, 0, self._inquiry(cmd.kind)))
        else:
            self._move(cmd, me, send)

    def _inquiry(self, kind: str) -> bytes:
        if kind == "position_inquiry":
            p, t = self.head.steps()
            return c.position_data(round(p), round(t))
        if kind == "max_speed_inquiry":
            return bytes((c.PAN_SPEED_MAX, c.TILT_SPEED_MAX))
        return bytes((0x00, 0x20, 0x05, 0x00, 0x01, 0x00, 0x02))

    def _move(self, cmd: c.Command, me: int, send: Send) -> None:
        free = [y for y in c.SOCKETS if self.sockets[y] is None]
        if not free:
            send(c.error(me, 0, c.ERR_BUFFER_FULL))
            return
        y = free[0]
        if self.resetting or not self._start(cmd):
            send(c.error(me, y, c.ERR_NOT_EXECUTABLE))
            return
        self.executed.append(cmd)
        send(c.ack(me, y))
        if cmd.kind == "drive":
            send(c.completion(me, y))
        else:
            self.sockets[y] = (send, me)
            if cmd.kind == "reset":
                self.resetting = True

    def _speed(self, byte: int) -> float:
        return self.max_speed * byte / c.PAN_SPEED_MAX

    def _start(self, cmd: c.Command) -> bool:
        """Set the axes going for a move command; False when it can't be executed (a target past the limits)."""
        h = self.head
        with h.lock:
            if cmd.kind == "drive":
                for axis, sign, byte in ((h.pan, cmd.pan, cmd.pan_speed), (h.tilt, cmd.tilt, cmd.tilt_speed)):
                    if sign:
                        axis.speed = self._speed(byte)
                        axis.set_velocity(sign * axis.speed)
                    else:
                        axis.halt()
                return True
            if cmd.kind in ("home", "reset"):
                targets, speeds = (0, 0), (self.max_speed, self.max_speed)
            else:
                targets = (cmd.pan, cmd.tilt)
                if cmd.kind == "relative":
                    targets = (self._at(h.pan) + cmd.pan, self._at(h.tilt) + cmd.tilt)
                speeds = (self._speed(cmd.pan_speed), self._speed(cmd.tilt_speed))
            if not (self.pan_limits[0] <= targets[0] <= self.pan_limits[1]
                    and self.tilt_limits[0] <= targets[1] <= self.tilt_limits[1]):
                return False
            for axis, target, speed in ((h.pan, targets[0], speeds[0]), (h.tilt, targets[1], speeds[1])):
                axis.speed = speed
                axis.move_to(target)
            return True

    @staticmethod
    def _at(axis) -> int:
        """Where a relative move starts: the target of a move in progress, else where the axis is."""
        return round(axis.target) if axis.target is not None else round(axis.position())

    def _halt(self) -> None:
        with self.head.lock:
            self.head.pan.halt()
            self.head.tilt.halt()

    def _clear(self) -> None:
        for y in c.SOCKETS:
            self.sockets[y] = None
        self.resetting = False
        self._halt()

    # -- time -----------------------------------------------------------------------------------
    def tick(self) -> None:
        """Send the Completions of move commands whose motion has ended."""
        with self._lock:
            if not any(self.sockets.values()) or self.head.moving():
                return
            self.resetting = False
            for y in c.SOCKETS:
                held = self.sockets[y]
                if held is not None:
                    self.sockets[y] = None
                    send, me = held
                    try:
                        send(c.completion(me, y))
                    except (EOFError, OSError):
                        pass
