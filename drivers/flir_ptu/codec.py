"""The FLIR / Directed Perception PTU ASCII protocol as bytes: no I/O here.

Both sides of the wire live in this module so that they agree by construction:

- host side: :func:`encode` builds a command exactly as the unit expects
  (``PP1000 ``, ``TP ``, ``PO-50 ``: upper case, one space as delimiter), and
  :func:`decode` turns the unit's byte stream back into frames, leniently;
- unit side (the simulator's firmware): :class:`Tokenizer` splits what a host
  sends into tokens and :func:`parse_command` names them; the reply phrases and
  error texts (:func:`max_position_error` ...) are what :func:`decode` classifies.

Sources are ``shared/reference/protocols.md`` sections 1 and 5.1 (D46 manual,
E-series notes, the ROS, Panthyr, hmorris94 and MRPT drivers); see
``docs/protocols.md`` ("FLIR PTU") for the choices where they disagree.

Decoding contract (python-can / pymodbus style)::

    used, frame = decode(buf)
    used == 0            -> need more bytes (frame is None)
    used > 0, None       -> ``used`` bytes of noise skipped (garbage, a stray line end)
    used > 0, frame      -> one frame (``Ok``, ``Error``, ``Async`` or ``Banner``)
"""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass

from ..errors import ConfigError

DELIM = b" "
AXES = ("pan", "tilt")
LINE_END = b"\r\n"

#: Async codes the unit sends unsolicited, anywhere in the stream, even mid-line:
#: limit hit (pan, tilt), cable disconnect, position trigger, speed trigger (opcodes.h).
ASYNC_CODES = ("!P", "!T", "!D", "#P", "#T", "$P", "$T")
_ASYNC_RE = re.compile(rb"!P|!T|!D|#P|#T|\$P|\$T")
_ASYNC_STARTS = b"!#$"
_FRAME_STARTS = b"*!#$"

#: Longest line we wait for before calling it garbage (a V reply is ~110 chars).
MAX_LINE = 512

#: The last signed number standing as a word on a line: ``-500`` in
#: "Current Pan position is -500", ``2902`` (not the 2 of ``sec^2``) in
#: "Pan acceleration is 2902 positions/sec^2", nothing in "v2.12.1d1(C14/E)".
_NUMBER_RE = re.compile(rb"(?<![\w.^])[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?(?![\w^]|\.\d)")

#: Phrases that mark a power-up / TCP-connect banner line.
_BANNER_MARKS = (b"initializing", b"pan-tilt", b"directed perception", b"flir", b"ptu")


# ----------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class Ok:
    """``*`` or ``* <result>``: ``value`` is the text after the star (None when bare),
    ``number`` the last signed number on it (None when there is none)."""
    value: str | None
    number: float | None
    text: str                                   # the whole line as received, async codes removed
    echo: str = ""                              # echoed command text seen before the star
    asyncs: tuple[str, ...] = ()                # async codes found inside the line

    @property
    def int(self) -> int | None:
        return None if self.number is None else int(round(self.number))


@dataclass(frozen=True)
class Error:
    """``! <message>``: the unit refused. ``kind`` is one of :data:`ERROR_KINDS`;
    ``axis`` ("pan"/"tilt"/None) and ``limit`` (the number in the message) when stated."""
    message: str
    kind: str
    axis: str | None = None
    limit: float | None = None
    echo: str = ""
    asyncs: tuple[str, ...] = ()


@dataclass(frozen=True)
class Async:
    """An unsolicited code: ``!P``/``!T`` limit hit, ``!D`` cable disconnect, ``#P``... triggers."""
    code: str

    @property
    def axis(self) -> str | None:
        return {"P": "pan", "T": "tilt"}.get(self.code[1:])


@dataclass(frozen=True)
class Banner:
    """A line without ``*``/``!`` that looks like the power-up banner (``... Initializing...``)."""
    text: str


ERROR_KINDS = ("max_position", "min_position", "speed", "illegal_command", "illegal_argument", "other")


def classify_error(message: str) -> tuple[str, str | None, float | None]:
    """(kind, axis, limit) of an error text such as "Maximum allowable Pan position is 3090"."""
    low = message.lower()
    axis = "pan" if re.search(r"\bpan\b", low) else "tilt" if re.search(r"\btilt\b", low) else None
    m = list(_NUMBER_RE.finditer(message.encode("latin-1", "replace")))
    limit = float(m[-1].group()) if m else None
    if "position" in low and low.startswith("max"):
        kind = "max_position"
    elif "position" in low and low.startswith("min"):
        kind = "min_position"
    elif "speed" in low or "pos/sec" in low or "positions/sec" in low:
        kind = "speed"
    elif "illegal command" in low:
        kind = "illegal_command"
    elif "illegal" in low or low.startswith("value"):
        kind = "illegal_argument"
    else:
        kind = "other"
    return kind, axis, limit


_WHOLE_NUMBER_RE = re.compile(r"^[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?$")


def is_number(text: str) -> bool:
    """Whether ``text`` is one number and nothing else (a terse reply's value)."""
    return bool(_WHOLE_NUMBER_RE.match(text.strip()))


def last_number(text: bytes | str) -> float | None:
    """The last signed number standing as a word in ``text``, or None."""
    if isinstance(text, str):
        text = text.encode("latin-1", "replace")
    m = None
    for m in _NUMBER_RE.finditer(text):
        pass
    return None if m is None else float(m.group())


# ----------------------------------------------------------------------------- host side: encode
def _argument(name: str, value) -> str:
    """A command's argument as the unit reads it. Every FLIR argument is a whole number (positions,
    speeds, accelerations in steps) or a mode letter; ``PP1000.7`` would be refused by the unit."""
    if isinstance(value, bool):
        raise TypeError("a FLIR argument is a number, not a bool")
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        if not math.isfinite(value):
            raise ConfigError(f"{name}: a FLIR argument must be finite, not {value!r}", name)
        if not float(value).is_integer():
            raise ConfigError(f"{name}: FLIR arguments are whole numbers (steps, steps/s, steps/s^2); "
                              f"{value!r} is not one", name)
        return str(int(value))
    if isinstance(value, str):
        return value.upper()
    raise TypeError(f"can't send {value!r} as a FLIR argument")


def _fmt(value) -> str:
    if isinstance(value, bool):
        raise TypeError("a FLIR argument is a number, not a bool")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError(f"a FLIR argument must be finite, not {value}")
        if value.is_integer():
            return str(int(value))
        return format(value, ".10g")
    if isinstance(value, str):
        return value.upper()
    raise TypeError(f"can't send {value!r} as a FLIR argument")


def format_number(value) -> str:
    """A number as the unit writes it: ``1000``, ``-50``, ``185.1428``."""
    return _fmt(float(value) if not isinstance(value, int) else value)


def encode(command: str, argument=None) -> bytes:
    """One command as the unit expects it: upper case, argument glued on, one space after.

    >>> encode("pp", 1000), encode("TP"), encode("PO", -50)
    (b'PP1000 ', b'TP ', b'PO-50 ')

    A fractional number (``PP1000.7``, which the unit refuses) raises ``ConfigError`` naming it.
    """
    name = command.strip().upper()
    if not name or any(c in name for c in " \r\n"):
        raise ValueError(f"not a FLIR command: {command!r}")
    arg = "" if argument is None else _argument(name, argument)
    if any(c in arg for c in " \r\n"):
        raise ValueError(f"a FLIR argument can't contain a delimiter: {argument!r}")
    return (name + arg).encode("ascii") + DELIM


def axis_letter(axis: str) -> str:
    """"pan" -> "P", "tilt" -> "T"."""
    try:
        return {"pan": "P", "tilt": "T"}[axis]
    except KeyError:
        raise ValueError(f"axis must be 'pan' or 'tilt', not {axis!r}") from None


# ----------------------------------------------------------------------------- host side: decode
def _strip_async(line: bytes) -> tuple[bytes, tuple[str, ...]]:
    codes = tuple(m.group().decode() for m in _ASYNC_RE.finditer(line))
    return (_ASYNC_RE.sub(b"", line), codes) if codes else (line, ())


def _text(b: bytes) -> str:
    return b.decode("ascii", "replace")


def _line_end(buf: bytes, start: int) -> int:
    """Index of the first CR or LF at or after ``start``, or -1."""
    cr, lf = buf.find(b"\r", start), buf.find(b"\n", start)
    if cr < 0:
        return lf
    return cr if lf < 0 else min(cr, lf)


def _after_line_end(buf: bytes, end: int) -> int:
    """Index just past the line end at ``end`` (CR, LF or CRLF)."""
    if buf[end:end + 1] == b"\r" and buf[end + 1:end + 2] == b"\n":
        return end + 2
    return end + 1


def _find_frame_start(buf: bytes) -> int:
    """First byte that can start a frame: ``*``, ``!``, or an async ``#P``-style code."""
    for i, c in enumerate(buf):
        if c == 0x2A or c == 0x21:          # * !
            return i
        if c in b"#$":
            nxt = buf[i + 1:i + 2]
            if not nxt or nxt in b"PT":
                return i
    return -1


def decode(buf: bytes, final: bool = False) -> tuple[int, Ok | Error | Async | Banner | None]:
    """Decode the first frame in ``buf``; see the module docstring for the contract.

    ``final=True`` says no more bytes will come (the command's deadline passed):
    a reply missing only its line end (e.g. the bare ``*`` after ``!T!T!P!P``)
    is then accepted, and a trailing partial line is dropped as noise.
    """
    buf = bytes(buf)
    n = len(buf)
    if n == 0:
        return 0, None
    # Leading line ends and spaces are the tail of an earlier line (CRLF split, Panthyr's LF).
    i = 0
    while i < n and buf[i] in b"\r\n \t\x00":
        i += 1
    if i:
        return i, None
    start = _find_frame_start(buf)
    if start < 0:
        end = _line_end(buf, 0)
        if end >= 0:
            return _after_line_end(buf, end), _noise_line(buf[:end])
        if final or n > MAX_LINE:
            return n, None
        return 0, None
    prefix = buf[:start]
    end_in_prefix = _line_end(prefix, 0)
    if end_in_prefix >= 0:
        # A whole line without a frame in it (banner, unsolicited text, stale echo).
        return _after_line_end(buf, end_in_prefix), _noise_line(buf[:end_in_prefix])
    echo = _text(prefix).strip()
    c = buf[start]
    if c in _ASYNC_STARTS:
        nxt = buf[start + 1:start + 2]
        if not nxt:
            return (n, None) if final else (0, None)
        code = bytes((c,)) + nxt
        if code.decode("latin-1") in ASYNC_CODES:
            return start + 2, Async(code.decode())
        if c != 0x21:                        # '#' or '$' not followed by P/T: noise
            return start + 1, None
    end = _line_end(buf, start)
    if end < 0:
        if not final and n - start <= MAX_LINE:
            return 0, None
        if n - start > MAX_LINE:
            return n, None
        end, used = n, n
    else:
        used = _after_line_end(buf, end)
    line, codes = _strip_async(buf[start:end])
    if c == 0x2A:                             # '*'
        body = line[1:].strip()
        value = _text(body) if body else None
        return used, Ok(value, last_number(body) if body else None, _text(line), echo, codes)
    message = _text(line[1:].strip())
    if not message and codes:
        # "!P!T\r\n": only async codes on the line; report the first, drop the rest with the line.
        return start + 2, Async(codes[0])
    kind, axis, limit = classify_error(message)
    return used, Error(message, kind, axis, limit, echo, codes)


def _noise_line(line: bytes) -> Banner | None:
    low = line.lower()
    if any(mark in low for mark in _BANNER_MARKS):
        return Banner(_text(line).strip())
    return None


def decode_all(buf: bytes, final: bool = False) -> tuple[list, bytes]:
    """All frames in ``buf`` and the undecoded rest (for tests and logs)."""
    frames = []
    while buf:
        used, frame = decode(buf, final)
        if used == 0:
            break
        buf = buf[used:]
        if frame is not None:
            frames.append(frame)
    return frames, buf


# ----------------------------------------------------------------------------- unit side: tokenize, parse
@dataclass(frozen=True)
class Token:
    """One command as the host typed it: ``raw`` without the delimiter, and the delimiter."""
    raw: bytes
    delim: bytes


class Tokenizer:
    """Split a host's byte stream into tokens on space / CR / LF; empty tokens vanish.

    Holds an unfinished token across :meth:`feed` calls; a token longer than
    ``max_len`` keeps only its start (so garbage can't grow memory) and parses
    as an illegal command.
    """

    def __init__(self, max_len: int = 64):
        self.max_len = max_len
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[Token]:
        tokens = []
        for b in data:
            if b in b" \r\n":
                if self._buf or self._overflow:
                    raw = bytes(self._buf) + (b"\xff" if self._overflow else b"")
                    tokens.append(Token(raw, bytes((b,))))
                self._buf.clear()
                self._overflow = False
            elif len(self._buf) < self.max_len:
                self._buf.append(b)
            else:
                self._overflow = True
        return tokens

    @property
    def pending(self) -> bytes:
        return bytes(self._buf)


@dataclass(frozen=True)
class Command:
    """A parsed token: ``name`` the canonical upper-case command ("PP", "PNU", "A"),
    ``axis`` "pan"/"tilt" for per-axis commands (None otherwise), ``argument``
    the text after the name (None for a query)."""
    name: str
    axis: str | None
    argument: str | None
    raw: str = ""

    @property
    def is_query(self) -> bool:
        return self.argument is None


#: Per-axis commands: the axis letter then the operation.
AXIS_OPS = ("P", "O", "R", "N", "X", "NU", "XU", "S", "D", "A", "B", "U", "L", "H", "M")
#: Commands that take no axis letter. Longest names first so "LE" wins over "L".
GLOBAL_COMMANDS = ("PCE", "PCD", "CEC", "RPS", "RTS", "LE", "LD", "LU", "L", "CI", "CV", "C", "I", "S", "A",
                   "HP", "HT", "H", "RE", "RP", "RT", "RD", "RQ", "R", "EE", "ED", "E", "FV", "FT", "F",
                   "VV", "VM", "VS", "V", "O", "U", "_", "DS", "DR", "DF", "NI", "@", "W", "B", "M", "X")

#: What may follow a command name as its argument.
_ARG_RE = re.compile(r"^[-+]?\d+$")


def parse_command(token: bytes | str) -> Command | None:
    """Name a token, case-insensitively; None when no command matches (``! Illegal Command``).

    Numeric arguments are left as text (the firmware decides what a bad one means).
    """
    raw = token.decode("latin-1") if isinstance(token, bytes) else token
    t = raw.upper()
    if not t:
        return None
    # Axis commands win over global ones that share a first letter (PS is pan speed, not P+S).
    if t[0] in "PT" and len(t) >= 2:
        axis = "pan" if t[0] == "P" else "tilt"
        rest = t[1:]
        for op in sorted(AXIS_OPS, key=len, reverse=True):
            if rest.startswith(op):
                arg = rest[len(op):]
                # "PH"/"PM" take a letter (hold/move power); the others a number.
                if op in ("H", "M") and arg and arg not in ("O", "L", "R", "H"):
                    break
                if op not in ("H", "M") and arg and not _ARG_RE.match(arg):
                    return Command(t[0] + op, axis, arg, raw)
                return Command(t[0] + op, axis, arg or None, raw)
    for name in sorted(GLOBAL_COMMANDS, key=len, reverse=True):
        if t.startswith(name):
            arg = t[len(name):]
            return Command(name, None, arg or None, raw)
    return None


def parse_int(argument: str | None) -> int | None:
    """A command's integer argument, or None when it isn't one."""
    if argument is None or not _ARG_RE.match(argument):
        return None
    return int(argument)


def answers_bare(name: str) -> bool:
    """Whether the unit answers ``name`` with a bare ``*``: a halt, or a command given a number
    (``PP1000 *``, ``@(38400,0,F) *`` in the D46 examples). A reply carrying a value is then some
    query's, not this command's."""
    cmd = parse_command(name)
    return cmd is not None and (cmd.name in ("H", "HP", "HT") or parse_int(cmd.argument) is not None)


# ----------------------------------------------------------------------------- shared texts
def axis_word(axis: str) -> str:
    return "Pan" if axis == "pan" else "Tilt"


def max_position_error(axis: str, limit: int) -> str:
    return f"Maximum allowable {axis_word(axis)} position is {limit}"


def min_position_error(axis: str, limit: int) -> str:
    return f"Minimum allowable {axis_word(axis)} position is {limit}"


def max_speed_error(axis: str, limit: int) -> str:
    return f"{axis_word(axis)} speed cannot exceed {limit} positions/sec"


def min_speed_error(limit: int) -> str:
    return f"Motor speed cannot be less than {limit} pos/sec"


ILLEGAL_COMMAND = "Illegal Command Entered"


def illegal_argument_error(what: str) -> str:
    """No source gives this text; the name follows opcodes.h ``ILLEGAL_*_ARGUMENT``."""
    return f"Illegal {what} argument"


def reply_line(body: str | None = None) -> bytes:
    """``*\\r\\n`` or ``* <body>\\r\\n``."""
    return (b"*" if not body else b"* " + body.encode("ascii", "replace")) + LINE_END


def error_line(message: str) -> bytes:
    return b"! " + message.encode("ascii", "replace") + LINE_END
