"""Pelco-D, bytes in and frames out: no I/O.

Frame (``reference/protocols.md`` 2.1)::

    FF | ADDR | CMD1 | CMD2 | DATA1 | DATA2 | CKSUM      CKSUM = (ADDR+CMD1+CMD2+DATA1+DATA2) & 0xFF

Replies (2.3): the general response ``FF ADDR ALARM CK`` with
``CK = (command checksum + ALARM) & 0xFF`` and the 7-byte extended responses
``FF ADDR 00 59|5B MSB LSB CK`` to the pan/tilt position queries 0x51/0x53.

Decoders follow python-can / pymodbus: ``decode(buf) -> (used, frame | None)``:
``used`` bytes of ``buf`` are consumed (skipped garbage plus the frame), and
``frame`` is None when ``buf`` holds no complete frame yet. Resync is the
sliding window of node-ptz-decoder: accept only 0xFF followed by a valid
checksum, otherwise shift by one byte.

Positions are hundredths of a degree on the wire, 0..35999 for pan. The
drivers and the simulator speak *signed steps* (one step = 0.01 degree) and
convert here:

- pan: ``wire = steps % 36000``; back, the wire value is read as the one of
  ``wire`` and ``wire - 36000`` that lies within the head's limits (the one
  nearest a hint when both do), or without limits as the value in
  (-18000, 18000].
- tilt, convention ``"wrap"`` (default; outof-memory/pelco_control: negative
  tilt is sent as 36000 - x): the same rule as pan. Convention ``"offset"``:
  ``wire = steps + tilt_offset`` (default offset 9000, so -90.00..+90.00
  degrees is 0..18000 on the wire), for units that count tilt from one end.
- either axis may count the other way (``direction = -1``): its wire value is
  then that of ``-steps``, under the same rules (:class:`AxisConvention`).
  Steps keep the sense of the speed commands: + is right (0x02) and up (0x08).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from ..errors import ConfigError

SYNC = 0xFF
FRAME_LEN = 7
GENERAL_LEN = 4
WIRE_TURN = 36000            # hundredths of a degree in a full turn

# CMD2 bits of a standard command (2.1)
RIGHT, LEFT, UP, DOWN = 0x02, 0x04, 0x08, 0x10
ZOOM_TELE, ZOOM_WIDE, FOCUS_FAR = 0x20, 0x40, 0x80
EXTENDED = 0x01              # bit 0 of CMD2 marks an extended command
MAX_SPEED = 0x3F
TURBO = 0x40                 # pan only

# extended opcodes (CMD2 with CMD1 = 0), 2.2
SET_PRESET, CLEAR_PRESET, GOTO_PRESET = 0x03, 0x05, 0x07
SET_AUX, CLEAR_AUX = 0x09, 0x0B
REMOTE_RESET = 0x0F
SET_ZERO = 0x49
SET_PAN, SET_TILT, SET_ZOOM = 0x4B, 0x4D, 0x4F
QUERY_PAN, QUERY_TILT, QUERY_ZOOM = 0x51, 0x53, 0x55
PAN_REPLY, TILT_REPLY, ZOOM_REPLY = 0x59, 0x5B, 0x5D
REPLY_TO = {QUERY_PAN: PAN_REPLY, QUERY_TILT: TILT_REPLY, QUERY_ZOOM: ZOOM_REPLY}
PRESET_FLIP, PRESET_ZERO_PAN = 0x21, 0x22    # "go to preset" specials

_NAMES = {SET_PRESET: "set_preset", CLEAR_PRESET: "clear_preset", GOTO_PRESET: "goto_preset",
          SET_AUX: "set_aux", CLEAR_AUX: "clear_aux", REMOTE_RESET: "remote_reset", SET_ZERO: "set_zero",
          SET_PAN: "set_pan", SET_TILT: "set_tilt", SET_ZOOM: "set_zoom", QUERY_PAN: "query_pan",
          QUERY_TILT: "query_tilt", QUERY_ZOOM: "query_zoom", PAN_REPLY: "pan_reply",
          TILT_REPLY: "tilt_reply", ZOOM_REPLY: "zoom_reply"}


def checksum(body) -> int:
    """Pelco-D checksum of the five bytes after the sync (ADDR..DATA2)."""
    return sum(body) & 0xFF


# -- frames --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Command:
    """A 7-byte Pelco-D frame (a command, or an extended reply, which has the same shape)."""
    address: int
    cmd1: int
    cmd2: int
    data1: int
    data2: int

    def __post_init__(self):
        for name in ("address", "cmd1", "cmd2", "data1", "data2"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 0 <= v <= 0xFF:
                raise ValueError(f"Pelco-D {name} must be a byte 0..255, not {v!r}")

    @property
    def checksum(self) -> int:
        return checksum((self.address, self.cmd1, self.cmd2, self.data1, self.data2))

    @property
    def value(self) -> int:
        """DATA1:DATA2 as one 16-bit number (positions, MSB first)."""
        return self.data1 << 8 | self.data2

    @property
    def extended(self) -> bool:
        return bool(self.cmd2 & EXTENDED)

    @property
    def kind(self) -> str:
        """"stop", "move" (a standard pan/tilt/lens command) or the extended opcode's name."""
        if self.extended:
            return _NAMES.get(self.cmd2, f"extended_{self.cmd2:02x}")
        if self.cmd2 & (RIGHT | LEFT | UP | DOWN | ZOOM_TELE | ZOOM_WIDE | FOCUS_FAR) or self.cmd1 & 0x07:
            return "move"
        return "stop"

    def to_bytes(self) -> bytes:
        return bytes((SYNC, self.address, self.cmd1, self.cmd2, self.data1, self.data2, self.checksum))

    def __bytes__(self) -> bytes:
        return self.to_bytes()


@dataclass(frozen=True)
class GeneralReply:
    """The 4-byte general response: ``FF ADDR ALARM CK``."""
    address: int
    alarm: int

    def to_bytes(self, command_checksum: int) -> bytes:
        return bytes((SYNC, self.address, self.alarm, (command_checksum + self.alarm) & 0xFF))


def _addr(address: int) -> int:
    if isinstance(address, bool) or not isinstance(address, int) or not 1 <= address <= 0xFF:
        raise ValueError(f"Pelco-D address must be 1..255, not {address!r}")
    return address


def _byte(v: int, name: str, hi: int = 0xFF, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"Pelco-D {name} must be {lo}..{hi}, not {v!r}")
    return v


def _word(v: int, name: str) -> tuple[int, int]:
    _byte(v, name, 0xFFFF)
    return v >> 8, v & 0xFF


# -- encoders ------------------------------------------------------------------------------

def stop(address: int) -> bytes:
    """``FF addr 00 00 00 00 ck``: both axes (and the lens) stop."""
    return Command(_addr(address), 0, 0, 0, 0).to_bytes()


def pan_tilt(address: int, pan: int = 0, tilt: int = 0) -> bytes:
    """A speed move: signed speed bytes, pan > 0 right, < 0 left; tilt > 0 up, < 0 down.

    ``|pan|`` is 0..0x3F or 0x40 (turbo); ``|tilt|`` 0..0x3F. A zero speed sets no
    direction bit, so that axis stops. Diagonals combine bits (up-left 0x0C ...).
    """
    _byte(abs(pan), "pan speed", TURBO)
    _byte(abs(tilt), "tilt speed", MAX_SPEED)
    cmd2 = (RIGHT if pan > 0 else LEFT if pan < 0 else 0) | (UP if tilt > 0 else DOWN if tilt < 0 else 0)
    return Command(_addr(address), 0, cmd2, abs(pan), abs(tilt)).to_bytes()


def right(address: int, speed: int) -> bytes:
    return pan_tilt(address, pan=_byte(speed, "pan speed", TURBO))


def left(address: int, speed: int) -> bytes:
    return pan_tilt(address, pan=-_byte(speed, "pan speed", TURBO))


def up(address: int, speed: int) -> bytes:
    return pan_tilt(address, tilt=_byte(speed, "tilt speed", MAX_SPEED))


def down(address: int, speed: int) -> bytes:
    return pan_tilt(address, tilt=-_byte(speed, "tilt speed", MAX_SPEED))


def extended(address: int, opcode: int, data1: int = 0, data2: int = 0) -> bytes:
    """Any extended command ``FF addr 00 opcode d1 d2 ck``."""
    if not _byte(opcode, "opcode") & EXTENDED:
        raise ValueError(f"extended opcodes are odd (bit 0 set); 0x{opcode:02X} is not")
    return Command(_addr(address), 0, opcode, _byte(data1, "data1"), _byte(data2, "data2")).to_bytes()


def _preset_id(preset: int) -> int:
    return _byte(preset, "preset id", 0xFF, 1)


def set_preset(address: int, preset: int) -> bytes:
    return extended(address, SET_PRESET, 0, _preset_id(preset))


def clear_preset(address: int, preset: int) -> bytes:
    return extended(address, CLEAR_PRESET, 0, _preset_id(preset))


def goto_preset(address: int, preset: int) -> bytes:
    return extended(address, GOTO_PRESET, 0, _preset_id(preset))


def set_pan_position(address: int, wire: int) -> bytes:
    """Absolute pan, ``wire`` in hundredths of a degree 0..35999 (see ``wire_from_pan``)."""
    _byte(wire, "pan position (hundredths of a degree)", WIRE_TURN - 1)
    return extended(address, SET_PAN, *_word(wire, "pan position"))


def set_tilt_position(address: int, wire: int) -> bytes:
    """Absolute tilt, ``wire`` in hundredths of a degree 0..35999 (see ``AxisConvention``)."""
    _byte(wire, "tilt position (hundredths of a degree)", WIRE_TURN - 1)
    return extended(address, SET_TILT, *_word(wire, "tilt position"))


def query_pan(address: int) -> bytes:
    return extended(address, QUERY_PAN)


def query_tilt(address: int) -> bytes:
    return extended(address, QUERY_TILT)


def set_zero(address: int) -> bytes:
    return extended(address, SET_ZERO)


def remote_reset(address: int) -> bytes:
    return extended(address, REMOTE_RESET)


def position_reply(address: int, opcode: int, wire: int) -> bytes:
    """An extended reply ``FF addr 00 59|5B|5D MSB LSB ck`` (what the unit sends)."""
    if opcode not in (PAN_REPLY, TILT_REPLY, ZOOM_REPLY):
        raise ValueError(f"0x{opcode:02X} is not a position reply opcode")
    return Command(_addr(address), 0, opcode, *_word(wire, "position")).to_bytes()


def general_reply(address: int, command_checksum: int, alarm: int = 0) -> bytes:
    """``FF addr alarm (command checksum + alarm) & 0xFF`` (what the unit sends)."""
    return GeneralReply(_addr(address), _byte(alarm, "alarm")).to_bytes(command_checksum)


# -- decoders ------------------------------------------------------------------------------

def _tail(buf, i: int) -> int:
    """Bytes to drop when no full frame starts before ``i``: keep from the next sync on."""
    j = bytes(buf).find(b"\xff", i)
    return len(buf) if j < 0 else j


def _valid7(buf, i: int) -> bool:
    return buf[i] == SYNC and checksum(buf[i + 1:i + 6]) == buf[i + 6]


def decode_command(buf) -> tuple[int, Command | None]:
    """Receiving side (the unit): the next valid 7-byte frame in ``buf``, any address."""
    i, n = 0, len(buf)
    while n - i >= FRAME_LEN:
        if _valid7(buf, i):
            return i + FRAME_LEN, Command(*buf[i + 1:i + 6])
        i = _tail(buf, i + 1)
    return _tail(buf, i), None


def decode_extended_reply(buf, address: int | None = None, opcode: int | None = None
                          ) -> tuple[int, Command | None]:
    """Host side: the next valid 7-byte reply, for ``address`` with ``opcode`` when given.

    Valid frames for another address or opcode (another head's reply on a
    shared bus, our own command echoed by a half-duplex adapter) are consumed
    whole and skipped.
    """
    i, n = 0, len(buf)
    while n - i >= FRAME_LEN:
        if _valid7(buf, i):
            f = Command(*buf[i + 1:i + 6])
            if (address is None or f.address == address) and (opcode is None or f.cmd2 == opcode):
                return i + FRAME_LEN, f
            i += FRAME_LEN
            continue
        i = _tail(buf, i + 1)
    return _tail(buf, i), None


_REPLY_OPCODES = frozenset(REPLY_TO.values())


def _extended_reply_start(buf, i: int) -> bool:
    """``FF addr 00 59|5B|5D`` at ``i``: how a (late) extended position reply begins."""
    return buf[i] == SYNC and buf[i + 2] == 0 and buf[i + 3] in _REPLY_OPCODES


def decode_general_reply(buf, command: bytes | Command, final: bool = False) -> tuple[int, GeneralReply | None]:
    """Host side: the general reply to ``command`` (its address and checksum).

    A complete echo of the command itself is skipped whole, and so is a whole
    extended position reply (a late answer to an earlier query). A 4-byte frame
    has only its checksum relation to our command to go by, so a mismatch shifts
    by one byte (so does a reply for another address: its checksum relation is
    to a command we can't know). When our command's checksum is a reply opcode
    (0x59/0x5B/0x5D), ``FF addr 00 ck`` is also how a late position reply
    begins: it is held back until three more bytes tell which it is, or until
    ``final`` (no more bytes came) says it was the general reply.
    """
    cmd = command.to_bytes() if isinstance(command, Command) else bytes(command)
    address, ck = cmd[1], cmd[6]
    i, n = 0, len(buf)
    while n - i >= GENERAL_LEN:
        if bytes(buf[i:i + FRAME_LEN]) == cmd:
            i += FRAME_LEN
            continue
        if n - i >= FRAME_LEN and _extended_reply_start(buf, i) and _valid7(buf, i):
            i += FRAME_LEN
            continue
        if buf[i] == SYNC and buf[i + 1] == address and buf[i + 3] == (ck + buf[i + 2]) & 0xFF:
            if _extended_reply_start(buf, i) and n - i < FRAME_LEN and not final:
                return i, None                 # ambiguous so far: wait for more bytes
            return i + GENERAL_LEN, GeneralReply(address, buf[i + 2])
        i = _tail(buf, i + 1)
    return _tail(buf, i), None


def decode_reply(buf, command: bytes | Command, final: bool = False) -> tuple[int, Command | GeneralReply | None]:
    """Host side, told the command it sent: position queries expect their extended reply, the rest the general one.

    ``final=True`` says no more bytes are coming (see :func:`decode_general_reply`).
    """
    cmd = command.to_bytes() if isinstance(command, Command) else bytes(command)
    if len(cmd) != FRAME_LEN or not _valid7(cmd, 0):
        raise ValueError(f"not a valid Pelco-D command: {cmd.hex(' ')}")
    if cmd[3] in REPLY_TO and cmd[2] == 0:
        return decode_extended_reply(buf, cmd[1], REPLY_TO[cmd[3]])
    return decode_general_reply(buf, cmd, final)


# -- positions -----------------------------------------------------------------------------

def _whole(steps) -> int:
    """Steps as an int; a fraction is refused, not truncated (1000.7 would go out as 1000)."""
    if isinstance(steps, bool) or not isinstance(steps, numbers.Real):
        raise ConfigError(f"a Pelco-D position is a whole number of steps (0.01 degree), not {steps!r}", "steps")
    if not isinstance(steps, numbers.Integral) and not (math.isfinite(steps) and float(steps).is_integer()):
        raise ConfigError(f"a Pelco-D position is a whole number of steps (0.01 degree); {steps!r} is not one",
                          "steps")
    return int(steps)


def wire_from_pan(steps: int) -> int:
    """Signed pan steps (0.01 degree) to the wire's 0..35999."""
    return _whole(steps) % WIRE_TURN


def _unwrap(wire: int, limits: tuple[int, int] | None, near: float | None) -> int:
    default = wire - WIRE_TURN if wire > WIRE_TURN // 2 else wire        # in (-18000, 18000]
    if limits is None:
        return default
    cands = [c for c in (wire - WIRE_TURN, wire, wire + WIRE_TURN) if limits[0] <= c <= limits[1]]
    if not cands:
        return default          # the unit is outside the limits we were told: say where, plainly
    if len(cands) == 1:
        return cands[0]
    if near is not None:
        return min(cands, key=lambda c: (abs(c - near), c))
    return default if default in cands else cands[0]


def pan_from_wire(wire: int, limits: tuple[int, int] | None = None, near: float | None = None) -> int:
    """The wire's pan (0..35999) as signed steps.

    Of ``wire`` and ``wire - 36000`` the one within ``limits``; when both are
    (a head with a full turn or more), the one nearest ``near`` or else the one
    in (-18000, 18000]; without limits, the value in (-18000, 18000].
    """
    return _unwrap(int(wire) % WIRE_TURN, limits, near)


@dataclass(frozen=True)
class AxisConvention:
    """How one axis's signed steps appear on the wire.

    ``direction`` first (-1: the unit counts this axis the other way, so its wire value
    is that of ``-steps``), then ``kind``: ``"wrap"`` (negative values are 36000 - x;
    pan always, tilt by default) or ``"offset"`` (``wire = value + offset``, tilt only).
    """
    kind: str = "wrap"
    offset: int = 9000
    direction: int = 1

    def __post_init__(self):
        if self.kind not in ("wrap", "offset"):
            raise ValueError(f"tilt convention must be 'wrap' or 'offset', not {self.kind!r}")
        if isinstance(self.offset, bool) or not isinstance(self.offset, int) or \
                (self.kind == "offset" and not 0 <= self.offset < WIRE_TURN):
            raise ValueError(f"tilt offset must be 0..35999 hundredths of a degree, not {self.offset!r}")
        if isinstance(self.direction, bool) or self.direction not in (1, -1):
            raise ValueError(f"direction must be 1 or -1, not {self.direction!r}")

    def sendable(self) -> tuple[int, int] | None:
        """The steps the "offset" convention can send (None for "wrap": any)."""
        if self.kind == "wrap":
            return None
        lo, hi = -self.offset, WIRE_TURN - 1 - self.offset
        return (lo, hi) if self.direction == 1 else (-hi, -lo)

    def wire_from_steps(self, steps: int) -> int:
        u = self.direction * _whole(steps)
        if self.kind == "wrap":
            return u % WIRE_TURN
        w = u + self.offset
        if not 0 <= w < WIRE_TURN:
            lo, hi = self.sendable()
            raise ValueError(f"tilt {steps} steps is outside what the 'offset' convention can send ({lo}..{hi})")
        return w

    def steps_from_wire(self, wire: int, limits: tuple[int, int] | None = None, near: float | None = None) -> int:
        d = self.direction
        if self.kind == "offset":
            return d * (int(wire) - self.offset)
        if limits is not None and d == -1:
            limits = (-limits[1], -limits[0])
        return d * _unwrap(int(wire) % WIRE_TURN, limits, None if near is None else d * near)


def axis_convention(value, direction: int = 1) -> AxisConvention:
    """An ``AxisConvention`` from itself, a name ("wrap"/"offset"), or a mapping ``{"kind", "offset", "direction"}``."""
    if isinstance(value, AxisConvention):
        return value
    if isinstance(value, str):
        return AxisConvention(value, direction=direction)
    if isinstance(value, dict):
        return AxisConvention(**{"direction": direction, **value})
    raise ValueError(f"tilt convention must be 'wrap' or 'offset', not {value!r}")


# -- speeds --------------------------------------------------------------------------------
# Pelco-D leaves the speed curve to the device. Ours (simulator and driver agree): linear,
# steps/s = max_speed * byte / 64, so 0x40 (turbo, pan only) is the head's top speed and 0x3F
# just under it.

def speed_from_byte(byte: int, max_speed: float) -> float:
    """Steps/s for a speed byte 0..0x40."""
    return float(max_speed) * min(max(int(byte), 0), TURBO) / TURBO


def byte_from_speed(speed: float, max_speed: float, *, turbo: bool = True) -> int:
    """The speed byte nearest ``|speed|`` steps/s; at least 1 for any nonzero speed (a move asked for is a move)."""
    s = abs(float(speed))
    if s == 0:
        return 0
    b = round(s / float(max_speed) * TURBO)
    return max(1, min(b, TURBO if turbo else MAX_SPEED))
