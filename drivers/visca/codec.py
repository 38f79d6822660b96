"""VISCA on the wire, both sides, as pure functions: packets, replies, positions, and the VISCA-over-IP header.

Sources (``reference/protocols.md`` section 3 and 5.4): Sony SRG-300H technical
manual p.28 (the reply table), the Sony FCB command list (cancel, the error codes),
the HuddleCam HD manual (pan-tilt commands and speed ranges), the DVDO C7 manual
and glikely/obs-ptz ``VISCA_PanTilt_PosInq`` (the position reply), the EVI-D70 /
EVI-D80 manuals (signed 16-bit positions, 0.075 degree a count) and, for VISCA
over IP, Sony's 8-byte header as seen in obs-ptz issue #7 and misterhay issue #1.

A packet is ``8x ... FF`` from the controller (x = camera address 1-7, 8 =
broadcast) and ``z0 ... FF`` from a camera (z = address + 8). ``FF`` never
occurs inside a packet, and no data byte of the packets used here has bit 7
set, so a header byte inside a packet means the packet before it was cut short:
the decoders restart there (resync), and bytes before any header are skipped.

Positions travel as a 16-bit two's-complement value, one nibble per byte
(``0Y 0Y 0Y 0Y``): -10 degrees on an EVI-D70 is ``FF7B`` = ``0F 0F 07 0B``
(misterhay issue #15: clients got the sign wrong).
"""

from __future__ import annotations

import numbers
import struct
from dataclasses import dataclass

TERMINATOR = 0xFF
BROADCAST = 0x88
MAX_PACKET = 16                     # bytes, header and terminator included (FCB: longer is a length error)
ADDRESSES = range(1, 8)             # a daisy chain holds up to seven cameras
SOCKETS = (1, 2)                    # two command buffers per camera

# pan-tilt speed bytes (HuddleCam): speed 0 is refused (glikely/obs-ptz issue #40, BRC-300)
PAN_SPEED_MAX = 0x18
TILT_SPEED_MAX = 0x14

# drive direction bytes (reference 3.2): pan 01 left, 02 right, 03 stop; tilt 01 up, 02 down, 03 stop
LEFT, RIGHT, STOP = 0x01, 0x02, 0x03
UP, DOWN = 0x01, 0x02

# error codes in ``z0 6y EE FF``
ERR_LENGTH = 0x01
ERR_SYNTAX = 0x02
ERR_BUFFER_FULL = 0x03
ERR_CANCELLED = 0x04
ERR_NO_SOCKET = 0x05
ERR_NOT_EXECUTABLE = 0x41
ERROR_NAMES = {ERR_LENGTH: "message length error", ERR_SYNTAX: "syntax error",
               ERR_BUFFER_FULL: "command buffer full", ERR_CANCELLED: "command cancelled",
               ERR_NO_SOCKET: "no socket", ERR_NOT_EXECUTABLE: "command not executable"}

# VISCA over IP (UDP 52381): payload type, payload length, sequence number; big-endian
IP_COMMAND = 0x0100
IP_INQUIRY = 0x0110
IP_REPLY = 0x0111
IP_SETTING = 0x0120
IP_CONTROL = 0x0200
IP_CONTROL_REPLY = 0x0201
IP_TYPES = (IP_COMMAND, IP_INQUIRY, IP_REPLY, IP_SETTING, IP_CONTROL, IP_CONTROL_REPLY)
IP_HEADER = struct.Struct(">HHI")
IP_RESET = b"\x01"                    # control command RESET (of the sequence number), and its ACK
IP_ERR_SEQUENCE = b"\x0f\x01"         # control reply: abnormality in the sequence number
IP_ERR_MESSAGE = b"\x0f\x02"          # control reply: abnormality in the message (type)
SEQ_MOD = 1 << 32


class ViscaSyntaxError(ValueError):
    """A packet the camera can't parse; ``code`` is the error it answers (syntax or message length)."""

    def __init__(self, message: str, code: int = ERR_SYNTAX):
        super().__init__(message)
        self.code = code


def _int(v, name: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= v <= hi:
        raise ValueError(f"VISCA {name} must be a whole number in {lo}..{hi}, not {v!r}")
    return int(v)


def header(address: int) -> int:
    return 0x80 | _int(address, "camera address", 1, 7)


def reply_header(address: int) -> int:
    return (_int(address, "camera address", 1, 7) + 8) << 4


def _packet(first: int, body: bytes) -> bytes:
    return bytes((first, *body, TERMINATOR))


# -- positions -------------------------------------------------------------------------------

def nibbles(value: int) -> bytes:
    """A signed 16-bit value as four ``0Y`` bytes, most significant first."""
    w = _int(value, "position", -0x8000, 0x7FFF) & 0xFFFF
    return bytes(((w >> 12) & 0xF, (w >> 8) & 0xF, (w >> 4) & 0xF, w & 0xF))


def from_nibbles(data) -> int:
    """Four ``0Y`` bytes back to the signed value (``ValueError`` when a byte is not a nibble)."""
    if len(data) != 4 or any(b > 0x0F for b in data):
        raise ValueError(f"a VISCA position is four bytes 00..0F, not {bytes(data).hex(' ')}")
    w = data[0] << 12 | data[1] << 8 | data[2] << 4 | data[3]
    return w - 0x10000 if w & 0x8000 else w


# -- controller -> camera ----------------------------------------------------------------------

def address_set() -> bytes:
    """``88 30 01 FF``: number the chain from 1; the last camera returns ``88 30 0n FF`` (n = cameras + 1)."""
    return bytes((BROADCAST, 0x30, 0x01, TERMINATOR))


def if_clear(address: int | None = None) -> bytes:
    """IF_Clear: ``88 01 00 01 FF`` (broadcast, echoed back) or ``8x 01 00 01 FF`` (answered ``z0 50 FF``)."""
    first = BROADCAST if address is None else header(address)
    return _packet(first, b"\x01\x00\x01")


def cancel(address: int, socket: int) -> bytes:
    """``8x 2y FF``: cancel the command in socket y (answered ``z0 6y 04 FF``, or ``z0 6y 05 FF`` if empty)."""
    return _packet(header(address), bytes((0x20 | _int(socket, "socket", 1, 2),)))


def _speeds(pan_speed: int, tilt_speed: int) -> bytes:
    return bytes((_int(pan_speed, "pan speed", 1, PAN_SPEED_MAX), _int(tilt_speed, "tilt speed", 1, TILT_SPEED_MAX)))


def drive(address: int, pan: int = 0, tilt: int = 0) -> bytes:
    """Pan-tiltDrive ``8x 01 06 01 VV WW XX YY FF`` from signed speed bytes: pan > 0 right, < 0 left,
    tilt > 0 up, < 0 down, 0 stops that axis (its speed byte is then 1: 0 is refused even for a stopped
    axis, obs-ptz issue #40)."""
    xx = RIGHT if pan > 0 else LEFT if pan < 0 else STOP
    yy = UP if tilt > 0 else DOWN if tilt < 0 else STOP
    return _packet(header(address), b"\x01\x06\x01" + _speeds(abs(pan) or 1, abs(tilt) or 1) + bytes((xx, yy)))


def stop(address: int) -> bytes:
    """``8x 01 06 01 18 14 03 03 FF``: both axes stop."""
    return _packet(header(address), b"\x01\x06\x01" + _speeds(PAN_SPEED_MAX, TILT_SPEED_MAX) + b"\x03\x03")


def absolute(address: int, pan: int, tilt: int, pan_speed: int = PAN_SPEED_MAX,
             tilt_speed: int = TILT_SPEED_MAX) -> bytes:
    """``8x 01 06 02 VV WW 0Y0Y0Y0Y 0Z0Z0Z0Z FF``: move to (pan, tilt) counts."""
    return _packet(header(address), b"\x01\x06\x02" + _speeds(pan_speed, tilt_speed) + nibbles(pan) + nibbles(tilt))


def relative(address: int, pan: int, tilt: int, pan_speed: int = PAN_SPEED_MAX,
             tilt_speed: int = TILT_SPEED_MAX) -> bytes:
    """``8x 01 06 03 VV WW 0Y0Y0Y0Y 0Z0Z0Z0Z FF``: move by (pan, tilt) counts."""
    return _packet(header(address), b"\x01\x06\x03" + _speeds(pan_speed, tilt_speed) + nibbles(pan) + nibbles(tilt))


def home(address: int) -> bytes:
    return _packet(header(address), b"\x01\x06\x04")


def reset(address: int) -> bytes:
    return _packet(header(address), b"\x01\x06\x05")


def position_inquiry(address: int) -> bytes:
    """Pan-tiltPosInq ``8x 09 06 12 FF`` -> ``y0 50 0p0p0p0p 0t0t0t0t FF``."""
    return _packet(header(address), b"\x09\x06\x12")


def max_speed_inquiry(address: int) -> bytes:
    """Pan-tiltMaxSpeedInq ``8x 09 06 11 FF`` -> ``y0 50 ww zz FF``."""
    return _packet(header(address), b"\x09\x06\x11")


def version_inquiry(address: int) -> bytes:
    """CAM_VersionInq ``8x 09 00 02 FF`` -> ``y0 50 GG GG HH HH JJ JJ KK FF`` (vendor, model, ROM, sockets)."""
    return _packet(header(address), b"\x09\x00\x02")


# -- camera -> controller ----------------------------------------------------------------------

def ack(address: int, socket: int) -> bytes:
    return bytes((reply_header(address), 0x40 | _int(socket, "socket", 1, 2), TERMINATOR))


def completion(address: int, socket: int, data: bytes = b"") -> bytes:
    """``z0 5y FF``; an inquiry's answer is socket 0 with data, ``z0 50 ... FF``."""
    return bytes((reply_header(address), 0x50 | _int(socket, "socket", 0, 2), *data, TERMINATOR))


def error(address: int, socket: int, code: int) -> bytes:
    return bytes((reply_header(address), 0x60 | _int(socket, "socket", 0, 2), _int(code, "error code", 0, 0x7F),
                  TERMINATOR))


def network_change(address: int) -> bytes:
    return bytes((reply_header(address), 0x38, TERMINATOR))


def address_set_reply(next_address: int) -> bytes:
    return bytes((BROADCAST, 0x30, _int(next_address, "next address", 1, 8), TERMINATOR))


def position_data(pan: int, tilt: int) -> bytes:
    return nibbles(pan) + nibbles(tilt)


# -- splitting a byte stream into packets --------------------------------------------------------

def decode(buf) -> tuple[int, bytes | None]:
    """The next whole packet in ``buf``: ``(used, packet | None)``.

    ``used == 0`` means "need more bytes"; ``(n, None)`` means n bytes of noise
    were skipped. A packet starts at a byte 0x80..0xFE and ends at the first
    ``FF``; a header byte inside it restarts the packet there (the one before was
    cut short on the line).
    """
    n = len(buf)
    i = 0
    while i < n and not 0x80 <= buf[i] < 0xFF:
        i += 1
    if i:
        return i, None
    j = 1
    while j < n:
        b = buf[j]
        if b == TERMINATOR:
            return j + 1, bytes(buf[:j + 1])
        if b >= 0x80:
            return j, None
        j += 1
    return 0, None


# -- camera side: what a packet asks for ----------------------------------------------------------

@dataclass(frozen=True)
class Command:
    """A parsed controller packet. ``address`` is None for a broadcast (``88``).

    ``kind``: "address_set", "if_clear", "cancel", "drive", "absolute", "relative", "home", "reset",
    "position_inquiry", "max_speed_inquiry", "version_inquiry".
    """
    address: int | None
    kind: str
    socket: int = 0
    pan_speed: int = 0
    tilt_speed: int = 0
    pan: int = 0                # drive: -1 left, 0 stop, 1 right; absolute/relative: counts
    tilt: int = 0               # drive: -1 down, 0 stop, 1 up

    @property
    def is_inquiry(self) -> bool:
        return self.kind.endswith("_inquiry")

    @property
    def moves(self) -> bool:
        return self.kind in ("drive", "absolute", "relative", "home", "reset")


_FIXED = {b"\x01\x00\x01": "if_clear", b"\x01\x06\x04": "home", b"\x01\x06\x05": "reset",
          b"\x09\x06\x12": "position_inquiry", b"\x09\x06\x11": "max_speed_inquiry",
          b"\x09\x00\x02": "version_inquiry"}


def _speed_bytes(vv: int, ww: int) -> tuple[int, int]:
    if not 1 <= vv <= PAN_SPEED_MAX:
        raise ViscaSyntaxError(f"pan speed 0x{vv:02X} is outside 01..{PAN_SPEED_MAX:02X}")
    if not 1 <= ww <= TILT_SPEED_MAX:
        raise ViscaSyntaxError(f"tilt speed 0x{ww:02X} is outside 01..{TILT_SPEED_MAX:02X}")
    return vv, ww


def parse_command(packet: bytes) -> Command:
    """What a controller packet asks (``ViscaSyntaxError`` with the code the camera answers otherwise)."""
    p = bytes(packet)
    if len(p) > MAX_PACKET:
        raise ViscaSyntaxError(f"a VISCA packet is at most {MAX_PACKET} bytes, not {len(p)}", ERR_LENGTH)
    if len(p) < 3 or p[-1] != TERMINATOR or not 0x80 <= p[0] <= 0x88 or p[0] == 0x80:
        raise ViscaSyntaxError(f"not a VISCA command packet: {p.hex(' ')}")
    address = None if p[0] == BROADCAST else p[0] & 0x07
    body = p[1:-1]
    if address is None:
        if body == b"\x30\x01":
            return Command(None, "address_set")
        if body == b"\x01\x00\x01":
            return Command(None, "if_clear")
        raise ViscaSyntaxError(f"broadcast packet {p.hex(' ')} is neither address set nor IF_Clear")
    if len(body) == 1 and body[0] >> 4 == 2 and body[0] & 0x0F in SOCKETS:
        return Command(address, "cancel", socket=body[0] & 0x0F)
    if body in _FIXED:
        return Command(address, _FIXED[body])
    if body[:3] == b"\x01\x06\x01" and len(body) == 7:
        vv, ww = _speed_bytes(body[3], body[4])
        xx, yy = body[5], body[6]
        if xx not in (LEFT, RIGHT, STOP) or yy not in (UP, DOWN, STOP):
            raise ViscaSyntaxError(f"drive directions {xx:02X} {yy:02X} are not 01/02/03")
        pan = {LEFT: -1, RIGHT: 1, STOP: 0}[xx]
        tilt = {UP: 1, DOWN: -1, STOP: 0}[yy]
        return Command(address, "drive", pan_speed=vv, tilt_speed=ww, pan=pan, tilt=tilt)
    if body[:3] in (b"\x01\x06\x02", b"\x01\x06\x03") and len(body) == 13:
        vv, ww = _speed_bytes(body[3], body[4])
        try:
            pan, tilt = from_nibbles(body[5:9]), from_nibbles(body[9:13])
        except ValueError as e:
            raise ViscaSyntaxError(str(e)) from None
        kind = "absolute" if body[2] == 0x02 else "relative"
        return Command(address, kind, pan_speed=vv, tilt_speed=ww, pan=pan, tilt=tilt)
    raise ViscaSyntaxError(f"unknown VISCA command {p.hex(' ')}")


# -- controller side: what a reply says --------------------------------------------------------

@dataclass(frozen=True)
class Reply:
    """A parsed camera packet.

    ``kind``: "ack", "completion" (an inquiry's answer is socket 0 with ``data``), "error" (``code``),
    "network_change", "address_set" (``data`` = the next address), "if_clear" (the broadcast echoed).
    ``sender`` is the camera's address (None for broadcast packets).
    """
    sender: int | None
    kind: str
    socket: int = 0
    data: bytes = b""
    code: int = 0

    @property
    def error_name(self) -> str:
        return ERROR_NAMES.get(self.code, f"error 0x{self.code:02X}")


def parse_reply(packet: bytes) -> Reply | None:
    """A camera packet's meaning, or None for anything that is not a reply (a controller's packet echoed,
    a malformed one)."""
    p = bytes(packet)
    if len(p) < 3 or p[-1] != TERMINATOR:
        return None
    body = p[1:-1]
    if p[0] == BROADCAST:
        if len(body) == 2 and body[0] == 0x30 and 1 <= body[1] <= 8:
            return Reply(None, "address_set", data=bytes(body[1:]))
        if body == b"\x01\x00\x01":
            return Reply(None, "if_clear")
        return None
    if p[0] & 0x0F or not 9 <= p[0] >> 4 <= 15:
        return None
    sender = (p[0] >> 4) - 8
    kind_nibble, socket = body[0] >> 4, body[0] & 0x0F
    if body == b"\x38":
        return Reply(sender, "network_change")
    if kind_nibble == 4 and len(body) == 1 and socket in SOCKETS:
        return Reply(sender, "ack", socket)
    if kind_nibble == 5 and socket in (0, 1, 2) and (socket == 0 or len(body) == 1):
        return Reply(sender, "completion", socket, bytes(body[1:]))
    if kind_nibble == 6 and len(body) == 2 and socket in (0, 1, 2):
        return Reply(sender, "error", socket, code=body[1])
    return None


def decode_reply(buf) -> tuple[int, Reply | None]:
    """Controller side: ``(used, reply | None)`` over a byte stream; packets that are not replies are skipped."""
    used, packet = decode(buf)
    if packet is None:
        return used, None
    reply = parse_reply(packet)
    return used, reply


def position_from(reply: Reply) -> tuple[int, int]:
    """(pan, tilt) counts from a Pan-tiltPosInq answer ``y0 50 0p0p0p0p 0t0t0t0t FF``."""
    d = reply.data
    if reply.kind != "completion" or len(d) != 8:
        raise ValueError(f"not a position reply: {reply}")
    return from_nibbles(d[:4]), from_nibbles(d[4:])


# -- VISCA over IP -------------------------------------------------------------------------------

@dataclass(frozen=True)
class IpPacket:
    type: int
    seq: int
    payload: bytes

    def to_bytes(self) -> bytes:
        return ip_packet(self.type, self.seq, self.payload)


def ip_packet(kind: int, seq: int, payload: bytes) -> bytes:
    """The 8-byte header (type, length, sequence) and the payload."""
    if kind not in IP_TYPES:
        raise ValueError(f"unknown VISCA-over-IP payload type 0x{kind:04X}")
    payload = bytes(payload)
    if not 1 <= len(payload) <= MAX_PACKET:
        raise ValueError(f"a VISCA-over-IP payload is 1..{MAX_PACKET} bytes, not {len(payload)}")
    return IP_HEADER.pack(kind, len(payload), _int(seq, "sequence number", 0, SEQ_MOD - 1)) + payload


def decode_ip(buf) -> tuple[int, IpPacket | None]:
    """The next VISCA-over-IP message in ``buf`` (datagrams read back to back): ``(used, packet | None)``.

    A header with an unknown type or an impossible length is skipped a byte at a time.
    """
    if len(buf) < IP_HEADER.size:
        return 0, None
    kind, length, seq = IP_HEADER.unpack_from(bytes(buf[:IP_HEADER.size]))
    if kind not in IP_TYPES or not 1 <= length <= MAX_PACKET:
        return 1, None
    end = IP_HEADER.size + length
    if len(buf) < end:
        return 0, None
    return end, IpPacket(kind, seq, bytes(buf[IP_HEADER.size:end]))
