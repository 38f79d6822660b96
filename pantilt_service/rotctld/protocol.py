"""hamlib's rotator network protocol (``rotctld``), as a pure codec: a line in, a request; a reply out.

What Gpredict, ``rotctl -m 2`` (hamlib's NET rotctl backend) and other satellite, sun and antenna
trackers speak to a rotator daemon, one command a line:

========================  ====================  ===========================================
short / long              arguments             plain reply
========================  ====================  ===========================================
``p`` ``\\get_pos``       --                    ``AZ\\nEL\\n`` (degrees, two decimals)
``P`` ``\\set_pos``       az el (degrees)       ``RPRT 0\\n``
``S`` ``\\stop``          --                    ``RPRT 0\\n``
``K`` ``\\park``          --                    ``RPRT 0\\n``
``M`` ``\\move``          direction speed       ``RPRT 0\\n`` (direction 2 up, 4 down, 8 left,
                                                16 right; speed 1-100, -1 the default)
``_`` ``\\get_info``      --                    one line naming the rotator
``\\dump_state``          --                    protocol version, model, limits, ``done``
``q`` ``Q``               --                    (the connection ends)
========================  ====================  ===========================================

A refusal is ``RPRT -N`` with hamlib's error numbers (:data:`RPRT`). A command prefixed with ``+``
gets the extended reply (the command's name, ``Name: value`` lines, its ``RPRT``), and one prefixed
with ``;``, ``|`` or ``,`` the same with that character for the line breaks. These shapes were read
off hamlib 4.5's own ``rotctld`` (``rotctld -m 1``, its dummy rotator), which the tests hold ours
against, and its client ``rotctl -m 2``, which sends ``\\dump_state`` first to learn the limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: hamlib's error numbers (include/hamlib/rig.h), as rotctld sends them: ``RPRT -N``
RPRT = {"ok": 0, "invalid": -1, "config": -2, "not_implemented": -4, "timeout": -5, "io": -6,
        "internal": -7, "protocol": -8, "rejected": -9, "unavailable": -11, "busy": -14, "argument": -15,
        "domain": -17}

#: hamlib's ROT_MOVE_* directions of ``M``
DIRECTIONS = {2: (0, 1), 4: (0, -1), 8: (-1, 0), 16: (1, 0)}    # (right, up) of the view
MAX_LINE = 256       # a command is a few dozen bytes; more is no client of this protocol

EXTENDED = "+;|,"


@dataclass(frozen=True)
class Request:
    """One parsed command: its long name, its arguments, the extended reply's separator (None: plain)."""
    name: str
    args: tuple = ()
    separator: str | None = None
    raw_args: str = ""           # as the client wrote them (the extended reply of set_pos echoes them)


class Refused(Exception):
    """A line that is no command this daemon takes; ``code`` is its RPRT number."""

    def __init__(self, why: str, code: int = RPRT["invalid"], request: Request | None = None):
        super().__init__(why)
        self.code, self.request = code, request


# long name -> (short letter or None, argument parsers)
_COMMANDS: dict[str, tuple[str | None, tuple]] = {
    "get_pos": ("p", ()),
    "set_pos": ("P", (float, float)),
    "stop": ("S", ()),
    "park": ("K", ()),
    "move": ("M", (int, int)),
    "get_info": ("_", ()),
    "dump_state": (None, ()),
    "quit": ("q", ()),
}
_BY_SHORT = {short: name for name, (short, _) in _COMMANDS.items() if short}
_BY_SHORT["Q"] = "quit"
#: hamlib's other rotator commands, answered "not implemented" rather than "unknown"
_NOT_IMPLEMENTED = {"R": "reset", "C": "set_conf", "w": "send_cmd", "L": "set_level", "l": "get_level",
                    "U": "set_func", "u": "get_func", "X": "set_parm", "x": "get_parm", "s": "get_status",
                    "D": "dms2dec", "d": "dec2dms", "A": "set_position"}


def parse(line: str) -> Request:
    """The request of one line (without its newline); :class:`Refused` naming what is wrong."""
    text = line.strip()
    if not text:
        raise Refused("an empty line")
    sep = None
    if text[0] in EXTENDED:
        sep = "\n" if text[0] == "+" else text[0]
        text = text[1:].lstrip()
    if text.startswith("\\"):
        word, _, rest = text[1:].partition(" ")
        name = word
    else:
        word, rest = text[0], text[1:].strip()
        name = _BY_SHORT.get(word)
        if name is None:
            if word in _NOT_IMPLEMENTED:
                raise Refused(f"{_NOT_IMPLEMENTED[word]} is not implemented by pantilt's rotator door",
                              RPRT["not_implemented"])
            raise Refused(f"unknown command {word!r}")
    if name not in _COMMANDS:
        code = RPRT["not_implemented"] if name in _NOT_IMPLEMENTED.values() else RPRT["invalid"]
        raise Refused(f"unknown command {name!r}", code)
    parsers = _COMMANDS[name][1]
    words = rest.split()
    request = Request(name, (), sep, rest.strip())
    if len(words) != len(parsers):
        raise Refused(f"{name} takes {len(parsers)} argument(s), got {len(words)}", RPRT["invalid"], request)
    args = []
    for word, kind in zip(words, parsers):
        try:
            value = kind(word)
        except ValueError:
            raise Refused(f"{name}: {word!r} is not a number", RPRT["invalid"], request) from None
        if isinstance(value, float) and not math.isfinite(value):
            raise Refused(f"{name}: {word!r} is not a finite number", RPRT["invalid"], request)
        args.append(value)
    return Request(name, tuple(args), sep, rest.strip())


def reply(request: Request | None, values: list[tuple[str, str]] | None = None, code: int = 0) -> bytes:
    """The reply to ``request``: ``values`` (name, text) in plain or extended form, then the RPRT line
    where the protocol has one (a plain get_pos or get_info answers with its values alone)."""
    values = values or []
    if request is not None and request.separator is not None:
        sep = request.separator
        head = f"{request.name}:" + (f" {request.raw_args}" if request.raw_args else "")
        parts = [head, *(f"{k}: {v}" for k, v in values), f"RPRT {code}"]
        return (sep.join(parts) + "\n").encode()
    if code == 0 and values:
        return "".join(f"{v}\n" for _, v in values).encode()
    return f"RPRT {code}\n".encode()


def position_values(az: float, el: float) -> list[tuple[str, str]]:
    return [("Azimuth", f"{az:.2f}"), ("Elevation", f"{el:.2f}")]


def dump_state(min_az: float, max_az: float, min_el: float, max_el: float) -> bytes:
    """``\\dump_state``: what hamlib's NET rotctl reads at open (protocol 1, model 1, then the limits)."""
    return (f"1\n1\nmin_az={min_az:.6f}\nmax_az={max_az:.6f}\nmin_el={min_el:.6f}\nmax_el={max_el:.6f}\n"
            "south_zero=0\nrot_type=AzEl\ndone\n").encode()
