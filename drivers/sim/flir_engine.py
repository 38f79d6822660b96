"""The firmware of a simulated FLIR / DP PTU (D46-style ASCII protocol) over a ``Link``.

One engine per simulator: modes (echo, feedback, limits, speeds) survive a
reconnect as they do on a real unit. Motion is the shared ``SimHead``; this
module only decides what each command does to it and what the unit answers.
Behaviour and texts follow ``shared/reference/protocols.md`` §1 and §5.1;
``docs/protocols.md`` ("FLIR PTU") lists the choices where sources are silent.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

from drivers.flir_ptu import codec
from drivers.flir_ptu.codec import Command, Token
from drivers.flir_ptu.settings import COUNTS_PER_HALF_STEP     # the rig's resolution is the half step's

from .uart import TxBuffer

#: The lowest non-zero lower speed bound a D46 accepts (``PL20 ! Motor speed cannot be less than 31 pos/sec``).
HW_MIN_SPEED = 31
VERSION = "Pan-Tilt Controller v2.12.1d1(C14/E), pantilt simulator of a Directed Perception PTU"
BANNER = (b"PAN-TILT CONTROLLER v2.12.1d1(C14/E), (C)2003 Directed Perception, Inc., "
          b"All Rights Reserved\r\nInitializing...\r\n")

_LIMIT_TEXT = {"E": "Limit bounds are ENABLED (soft limits enabled)",
               "D": "Limit bounds are DISABLED (hard limits only: use care)",
               "U": "Limit bounds are USER DEFINED (user limits enabled)"}
_POWER_WORD = {"O": "OFF", "L": "LOW", "R": "REGULAR", "H": "HIGH"}
_MODE_WORD = {"F": "FULL", "H": "HALF", "Q": "QUARTER", "E": "EIGHTH", "A": "AUTO"}


@dataclass
class _AxisState:
    name: str                    # "pan" / "tilt"
    res_arcsec: float
    factory: tuple[int, int]     # PN/PX (TN/TX): found at reset, read-only
    user: tuple[int, int]        # PNU/PXU
    desired_speed: int           # PS (signed in velocity mode)
    base: int                    # PB
    upper: int                   # PU
    lower: int                   # PL
    accel: int                   # PA
    hw_max: int                  # the fastest the motor goes, in this step mode's counts
    hold_power: str = "R"
    move_power: str = "R"
    step_mode: str = "H"
    pending: int | None = None   # slaved-mode target waiting for A
    velocity: float = 0.0        # commanded velocity while the axis runs a velocity segment
    saved_speed: int = 0         # the position-mode PS while in velocity mode
    beyond: bool = False         # commanded past the hard stop with limits disabled
    reported: bool = False       # the !P/!T for this stay at the stop went out

    @property
    def letter(self) -> str:
        return "P" if self.name == "pan" else "T"

    @property
    def word(self) -> str:
        return codec.axis_word(self.name)


class FlirEngine:
    """The unit's firmware. ``serve(link)`` answers one connection until it closes.

    ``banner=True`` sends the power-up banner on the first connection (off by
    default: a raw-byte client then sees exactly its replies).
    """

    def __init__(self, head, rig, *, banner: bool = False):
        self.head = head
        self.rig = rig
        h = rig.head
        self.banner = banner
        self._banner_sent = False
        top = int(round(h.max_speed))
        self.axes = {name: _AxisState(
            name=name, res_arcsec=float(h.nominal_resolution_arcsec),
            factory=tuple(getattr(h, f"{name}_limits")), user=tuple(getattr(h, f"{name}_limits")),
            desired_speed=top, base=min(1000, top), upper=top, lower=min(HW_MIN_SPEED, top),
            accel=int(round(h.acceleration)), hw_max=top) for name in ("pan", "tilt")}
        self.echo = True
        self.verbose = True
        self.limit_mode = "E"          # E factory, U user, D disabled
        self.exec_mode = "I"           # I immediate, S slaved (moves start on A)
        self.ctrl_mode = "I"           # I independent (position), V pure velocity
        self.unit_id = 0
        self.continuous_pan = False    # PCE: a slip ring, pan turns on without limits; positions wrap
        self.selected = True           # RS-485: the host selected this unit (or broadcast)
        self.silent = False            # broadcast: act but don't answer
        self.commands = 0
        for name, st in self.axes.items():
            ax = head.axis(name)
            with head.lock:
                ax.speed, ax.accel = float(st.desired_speed), float(st.accel)

    # ------------------------------------------------------------------ connection loop
    def serve(self, link) -> None:
        tokenizer = codec.Tokenizer()
        queue: collections.deque[Token] = collections.deque()
        link = TxBuffer(link)        # commands execute while earlier replies still leave at the wire's pace
        if self.banner and not self._banner_sent:
            self._banner_sent = True
            link.write(BANNER)
        try:
            while not link.closed:
                # a limit hit goes out when it happens: before the reply to whatever comes next,
                # and within a read's timeout on an idle line, never only after a quiet spell
                self._tick(link)
                if not queue:
                    data = link.read(0.02)
                    if data:
                        queue.extend(tokenizer.feed(data))
                    continue
                self._handle(queue.popleft(), link, tokenizer, queue)
        except EOFError:
            return
        finally:
            link.close()

    def _pump(self, link, tokenizer, queue, timeout: float = 0.01) -> None:
        """While the line blocks (A, reset): keep reading so we notice the host leaving; queue what it sends."""
        if link.closed:
            raise EOFError
        data = link.read(timeout)
        if data:
            queue.extend(tokenizer.feed(data))

    def _wait_axes(self, names, link, tokenizer, queue) -> None:
        while any(self.head.axis(n).target is not None and self.head.axis(n).moving() for n in names):
            self._tick(link)
            self._pump(link, tokenizer, queue)
        self._tick(link)                 # (a hit that ended the wait goes out before its reply)

    def _tick(self, link) -> None:
        """The unsolicited limit-hit code of an axis driven onto its hard stop, once per stay there."""
        for st in self.axes.values():
            if not st.beyond:
                continue
            ax = self.head.axis(st.name)
            lo, hi = ax.limits
            p = ax.position()
            at_stop = p <= lo + 1e-6 or p >= hi - 1e-6
            if at_stop and not st.reported and not ax.moving():
                st.reported = True
                if self.selected and not self.silent:
                    link.write(("!" + st.letter).encode())
            elif not at_stop:
                st.reported = False

    # ------------------------------------------------------------------ one token
    def _handle(self, token: Token, link, tokenizer, queue) -> None:
        cmd = codec.parse_command(token.raw)
        if cmd is not None and cmd.name == "_":
            self._select(cmd)
            return
        if not self.selected:
            return
        self.commands += 1
        echo = token.raw + token.delim if self.echo else b""
        quiet = self.silent
        if cmd is None:
            reply = codec.error_line(codec.ILLEGAL_COMMAND)
        elif cmd.name in ("A", "R", "RE", "RP", "RT") and cmd.argument is None:
            if echo and not quiet:
                link.write(echo)
            echo = b""
            reply = self._blocking(cmd, link, tokenizer, queue)
        else:
            try:
                reply = self._execute(cmd)
            except _Refused as e:
                reply = codec.error_line(str(e))
        if not quiet:
            link.write(echo + reply)

    def _select(self, cmd: Command) -> None:
        n = codec.parse_int(cmd.argument)
        if n is None or self.unit_id == 0:
            return                       # not networked: every unit answers
        self.selected = n in (0, self.unit_id)
        self.silent = n == 0

    # ------------------------------------------------------------------ replies
    def _ok(self) -> bytes:
        return codec.reply_line()

    def _value(self, verbose: str, terse) -> bytes:
        return codec.reply_line(verbose if self.verbose else str(terse))

    def _text(self, text: str) -> bytes:
        # Mode and state texts are the same in terse mode (D46 p.20: "F * ASCII terse mode").
        return codec.reply_line(text)

    # ------------------------------------------------------------------ commands
    def _execute(self, cmd: Command) -> bytes:
        if cmd.axis is not None:
            return self._axis_command(cmd, self.axes[cmd.axis])
        name, arg = cmd.name, cmd.argument
        takes_arg = name in ("U", "W", "@")
        if arg is not None and not takes_arg:
            raise _Refused(codec.ILLEGAL_COMMAND)
        if name == "L":
            return self._text(_LIMIT_TEXT[self.limit_mode])
        if name in ("PCE", "PCD"):
            self._set_continuous(name == "PCE")
            return self._ok()
        if name in ("LE", "LD", "LU"):
            self.limit_mode = name[1]
            for st in self.axes.values():
                st.beyond = False
            return self._ok()
        if name in ("I", "S"):
            self.exec_mode = name
            return self._ok()
        if name == "C":
            return self._text("Independent speed control mode" if self.ctrl_mode == "I"
                              else "Pure Velocity speed control mode")
        if name in ("CI", "CV"):
            self._set_ctrl(name[1])
            return self._ok()
        if name in ("H", "HP", "HT"):
            for st in self.axes.values():
                if name == "H" or st.letter == name[1]:
                    self._halt(st)
            return self._ok()
        if name in ("RD", "RQ", "RPS", "RTS", "DS"):
            return self._ok()
        if name in ("DR", "DF"):
            self._restore_defaults()
            return self._ok()
        if name == "E":
            return self._text("Echoing ON" if self.echo else "Echoing OFF")
        if name in ("EE", "ED"):
            self.echo = name == "EE"
            return self._ok()
        if name == "F":
            return self._text("ASCII verbose mode" if self.verbose else "ASCII terse mode")
        if name in ("FV", "FT"):
            self.verbose = name == "FV"
            return self._ok()
        if name in ("V", "VV"):
            return self._text(VERSION)
        if name == "VM":
            return self._text("PTU-D46-17 (simulated)")
        if name == "VS":
            return self._text("SIM00001")
        if name == "O":
            return self._value("Input 30 VDC @ 86 degF", "30.0,86")
        if name == "U":
            if arg is None:
                return self._value(f"Unit ID is {self.unit_id}", self.unit_id)
            n = codec.parse_int(arg)
            if n is None or not 0 <= n <= 127:
                raise _Refused(codec.illegal_argument_error("Unit ID"))
            self.unit_id = n
            self.selected, self.silent = True, False
            return self._ok()
        if name == "W":
            # W{P|T}{F|H|Q|E|A}: the step mode, and with it the counts per turn (PR/TR, limits, speeds)
            if arg is None or len(arg) not in (1, 2) or arg[0] not in "PT" or (len(arg) == 2 and arg[1] not in "FHQEA"):
                raise _Refused(codec.ILLEGAL_COMMAND)
            st = self.axes["pan" if arg[0] == "P" else "tilt"]
            if len(arg) == 1:
                return self._value(f"{st.word} in {_MODE_WORD[st.step_mode]} step mode", st.step_mode)
            self._set_step_mode(st, arg[1])
            return self._ok()
        if name == "@":
            return self._ok()            # baud change: meaningless on the simulated line
        raise _Refused(codec.ILLEGAL_COMMAND)

    def _axis_command(self, cmd: Command, st: _AxisState) -> bytes:
        op, arg = cmd.name[1:], cmd.argument
        ax = self.head.axis(st.name)
        if op in ("H", "M"):
            attr = "hold_power" if op == "H" else "move_power"
            if arg is None:
                v = getattr(st, attr)
                kind = "hold" if op == "H" else "move"
                return self._value(f"{st.word} in {_POWER_WORD[v]} {kind} power mode", v)
            if op == "H" and arg == "H" or op == "M" and arg == "O":
                raise _Refused(codec.ILLEGAL_COMMAND)
            setattr(st, attr, arg)
            return self._ok()
        n = codec.parse_int(arg)
        if arg is not None and n is None:
            what = "Position" if op in ("P", "O", "NU", "XU") else "Speed"
            raise _Refused(codec.illegal_argument_error(what))
        if op == "P":
            if n is None:
                return self._value(f"Current {st.word} position is {self._pos(st)}", self._pos(st))
            self._move(st, n)
            return self._ok()
        if op == "O":
            if n is None:
                t = self._desired(st)
                return self._value(f"Target {st.word} position is {t}", t)
            if self._continuous(st) and self.exec_mode == "I":
                # an offset turns by itself, however far: from the target the axis is headed to
                ax_target = ax.target if ax.target is not None else ax.position()
                self._start(st, int(round(ax_target)) + n, unwrapped=True)
            else:
                self._move(st, self._desired(st) + n)
            return self._ok()
        if op == "R":
            self._read_only(n)
            return self._value(f"{codec.format_number(st.res_arcsec)} seconds arc per {st.word} position",
                               codec.format_number(st.res_arcsec))
        if op in ("N", "X"):
            self._read_only(n)
            v = st.factory[0 if op == "N" else 1]
            return self._value(f"{'Minimum' if op == 'N' else 'Maximum'} {st.word} position is {v}", v)
        if op in ("NU", "XU"):
            i = 0 if op == "NU" else 1
            if n is None:
                v = st.user[i]
                return self._value(f"{'Minimum' if i == 0 else 'Maximum'} user {st.word} position is {v}", v)
            lo, hi = st.factory
            if n > hi:
                raise _Refused(codec.max_position_error(st.name, hi))
            if n < lo:
                raise _Refused(codec.min_position_error(st.name, lo))
            user = list(st.user)
            user[i] = n
            st.user = tuple(user)
            return self._ok()
        if op == "S":
            if n is None:
                return self._value(f"Target {st.word} speed is {st.desired_speed} positions/sec", st.desired_speed)
            self._set_speed(st, n)
            return self._ok()
        if op == "D":
            if n is None:
                v = int(round(ax.state()[1]))
                return self._value(f"Current {st.word} speed is {v} positions/sec", v)
            self._set_speed(st, st.desired_speed + n)
            return self._ok()
        if op == "A":
            if n is None:
                return self._value(f"{st.word} acceleration is {st.accel} positions/sec^2", st.accel)
            if n <= 0:
                raise _Refused(codec.illegal_argument_error("Acceleration"))
            with self.head.lock:
                self._rebase(st)
                ax.accel = float(n)
            st.accel = n
            return self._ok()
        if op == "B":
            if n is None:
                return self._value(f"Current {st.word} base speed is {st.base} positions/sec", st.base)
            if n > st.upper:
                raise _Refused(codec.max_speed_error(st.name, st.upper))
            if n < 0:
                raise _Refused(codec.min_speed_error(0))
            st.base = n
            return self._ok()
        if op == "U":
            if n is None:
                return self._value(f"Maximum {st.word} speed is {st.upper} positions/sec", st.upper)
            if n > st.hw_max:
                raise _Refused(codec.max_speed_error(st.name, st.hw_max))
            if n < max(st.lower, 1):
                raise _Refused(codec.min_speed_error(max(st.lower, 1)))
            st.upper = n
            if abs(st.desired_speed) > n:
                self._set_speed(st, n if st.desired_speed > 0 else -n)
            st.base = min(st.base, n)
            return self._ok()
        if op == "L":
            if n is None:
                return self._value(f"Minimum {st.word} speed is {st.lower} positions/sec", st.lower)
            if n != 0 and n < HW_MIN_SPEED:
                raise _Refused(codec.min_speed_error(HW_MIN_SPEED))
            if n > st.upper:
                raise _Refused(codec.max_speed_error(st.name, st.upper))
            st.lower = n
            return self._ok()
        raise _Refused(codec.ILLEGAL_COMMAND)

    @staticmethod
    def _read_only(n):
        if n is not None:
            raise _Refused(codec.ILLEGAL_COMMAND)

    # ------------------------------------------------------------------ continuous pan
    def _turn_counts(self, st: _AxisState) -> int:
        """Counts in one turn of the axis at its resolution now (7000 half steps on a D46)."""
        return int(round(1296000.0 / st.res_arcsec))

    def _continuous(self, st: _AxisState) -> bool:
        return self.continuous_pan and st.name == "pan"

    def _wrap(self, st: _AxisState, count: float) -> int:
        """A count as a continuous axis reports it: within [-turn/2, turn/2)."""
        n = int(round(count))
        if not self._continuous(st):
            return n
        turn = self._turn_counts(st)
        return (n + turn // 2) % turn - turn // 2

    def _set_continuous(self, on: bool) -> None:
        """``PCE``: the pan axis turns without stops and reports its count modulo one turn. ``PCD``:
        back to the factory range; refused while the pan count is outside it (move it back first)."""
        st, ax = self.axes["pan"], self.head.pan
        if on == self.continuous_pan:
            return
        if on:
            with self.head.lock:
                self._rebase(st)
                ax.limits = (-math.inf, math.inf)
            self.continuous_pan = True
            return
        lo, hi = st.factory
        if not lo <= ax.position() <= hi or ax.moving():
            raise _Refused(f"Pan must be at rest within {lo}..{hi} to leave continuous mode")
        scale = COUNTS_PER_HALF_STEP[st.step_mode]
        with self.head.lock:
            self._rebase(st)
            ax.limits = (self.rig.head.pan_limits[0] * scale, self.rig.head.pan_limits[1] * scale)
        self.continuous_pan = False

    # ------------------------------------------------------------------ motion
    def _pos(self, st: _AxisState) -> int:
        return self._wrap(st, self.head.axis(st.name).position())

    def _desired(self, st: _AxisState) -> int:
        if st.pending is not None:
            return self._wrap(st, st.pending)
        t = self.head.axis(st.name).target
        return self._pos(st) if t is None else self._wrap(st, t)

    def _bounds(self, st: _AxisState) -> tuple[int, int] | None:
        if self._continuous(st):
            return None
        return {"E": st.factory, "U": st.user, "D": None}[self.limit_mode]

    def _move(self, st: _AxisState, target: int) -> None:
        if self._continuous(st):
            turn = self._turn_counts(st)
            if not -(turn // 2) <= target < turn - turn // 2:
                raise _Refused(codec.max_position_error(st.name, turn - turn // 2 - 1) if target > 0
                               else codec.min_position_error(st.name, -(turn // 2)))
        b = self._bounds(st)
        if b is not None:
            if target > b[1]:
                raise _Refused(codec.max_position_error(st.name, b[1]))
            if target < b[0]:
                raise _Refused(codec.min_position_error(st.name, b[0]))
        if self.exec_mode == "S":
            st.pending = target
            return
        self._start(st, target)

    def _start(self, st: _AxisState, target: int, unwrapped: bool = False) -> None:
        ax = self.head.axis(st.name)
        if self._continuous(st) and not unwrapped:
            # the short way round: to the count of this position nearest where the axis is headed now
            turn = self._turn_counts(st)
            here = ax.target if ax.target is not None else ax.position()
            target = here + ((target - self._wrap(st, here) + turn // 2) % turn - turn // 2)
        lo, hi = ax.limits
        st.beyond = self.limit_mode == "D" and not lo < target < hi
        st.reported = False
        with self.head.lock:
            self._rebase(st)
            ax.speed = float(abs(st.desired_speed) if self.ctrl_mode == "I" else st.upper) or 1.0
            ax.move_to(target)

    def _rebase(self, st: _AxisState) -> None:
        """Restart the axis's segment from its state now, so a change of speed or
        acceleration shapes the rest of the move and doesn't rewrite its past."""
        ax = self.head.axis(st.name)
        if ax.target is not None:
            ax.move_to(ax.target)
        else:
            ax.set_velocity(st.velocity)

    def _set_speed(self, st: _AxisState, n: int) -> None:
        if self.ctrl_mode == "I":
            if n > st.upper:
                raise _Refused(codec.max_speed_error(st.name, st.upper))
            if n < st.lower:
                raise _Refused(codec.min_speed_error(st.lower))
            st.desired_speed = n
            ax = self.head.axis(st.name)
            with self.head.lock:
                if ax.target is not None:       # on the fly: the running move takes the new speed
                    self._rebase(st)
                    ax.speed = float(n) or 1.0
            return
        if abs(n) > st.upper:
            raise _Refused(codec.max_speed_error(st.name, st.upper))
        if n != 0 and abs(n) < st.lower:
            raise _Refused(codec.min_speed_error(st.lower))
        st.desired_speed = n
        ax = self.head.axis(st.name)
        lo, hi = ax.limits
        b = self._bounds(st)
        st.beyond = self.limit_mode == "D" and n != 0
        st.reported = False
        with self.head.lock:
            self._rebase(st)
            if n != 0 and b is not None:
                # Soft limits hold in velocity mode too: run at |n| to the bound and stop there.
                bound = b[1] if n > 0 else b[0]
                if (bound - ax.position()) * n <= 0:
                    ax.halt()                    # at or past the bound already: nowhere to go, never backwards
                else:
                    ax.speed = float(abs(n))
                    ax.move_to(bound)
            else:
                ax.speed = float(st.upper)
                st.velocity = float(n)
                ax.set_velocity(float(n))

    def _halt(self, st: _AxisState) -> None:
        st.pending = None
        st.beyond = False
        st.velocity = 0.0
        if self.ctrl_mode == "V":
            st.desired_speed = 0
        with self.head.lock:
            self.head.axis(st.name).halt()

    def _set_ctrl(self, mode: str) -> None:
        if mode == self.ctrl_mode:
            return
        for st in self.axes.values():
            self._halt(st)
            if mode == "V":
                st.saved_speed, st.desired_speed = st.desired_speed, 0
            else:
                st.desired_speed = st.saved_speed or st.upper
        self.ctrl_mode = mode
        for st in self.axes.values():
            with self.head.lock:
                self.head.axis(st.name).speed = float(st.upper)

    def _set_step_mode(self, st: _AxisState, mode: str) -> None:
        """A new step mode: the axis counts more (or fewer) steps per turn, and every number the
        unit keeps in steps follows, so the head stays where it is and moves as fast as before."""
        f = COUNTS_PER_HALF_STEP[mode] / COUNTS_PER_HALF_STEP[st.step_mode]
        st.step_mode = mode
        if f == 1.0:
            return

        def counts(n):          # whole counts, rounded toward zero (a limit stays inside the range)
            return int(n * f)

        with self.head.lock:
            self.head.rescale(st.name, f)
        st.res_arcsec /= f
        st.factory = (counts(st.factory[0]), counts(st.factory[1]))
        st.user = (counts(st.user[0]), counts(st.user[1]))
        st.desired_speed, st.base, st.upper = counts(st.desired_speed), counts(st.base), counts(st.upper)
        st.accel, st.hw_max = max(1, counts(st.accel)), counts(st.hw_max)
        st.lower = min(st.lower, st.upper)
        st.velocity *= f
        st.saved_speed = counts(st.saved_speed)
        if st.pending is not None:
            st.pending = counts(st.pending)

    def _restore_defaults(self) -> None:
        for st in self.axes.values():
            top = st.hw_max
            st.desired_speed, st.upper, st.lower = top, top, min(HW_MIN_SPEED, top)
            st.base = min(int(1000 * COUNTS_PER_HALF_STEP[st.step_mode]), top)
            st.accel = int(round(self.rig.head.acceleration * COUNTS_PER_HALF_STEP[st.step_mode]))
            st.user = st.factory
            ax = self.head.axis(st.name)
            with self.head.lock:
                self._rebase(st)
                ax.speed, ax.accel = float(top), float(st.accel)
        self.limit_mode = "E"

    # ------------------------------------------------------------------ blocking commands
    def _blocking(self, cmd: Command, link, tokenizer, queue) -> bytes:
        if cmd.name == "A":
            for st in self.axes.values():
                if st.pending is not None:
                    target, st.pending = st.pending, None
                    self._start(st, target)
            self._wait_axes(("pan", "tilt"), link, tokenizer, queue)
            return self._ok()
        names = {"R": ("tilt", "pan"), "RE": ("tilt", "pan"), "RP": ("pan",), "RT": ("tilt",)}[cmd.name]
        for name in names:
            self._reset_axis(self.axes[name], link, tokenizer, queue)
        return self._ok()

    def _reset_axis(self, st: _AxisState, link, tokenizer, queue) -> None:
        """Calibrate one axis as the unit does at reset: run to each limit switch (each hit
        sends its ``!P``/``!T``), then home to 0."""
        ax = self.head.axis(st.name)
        st.pending, st.beyond = None, False
        code = ("!" + st.letter).encode()
        with self.head.lock:
            self._rebase(st)
            ax.speed = float(st.upper)
        for target in (ax.limits[1], ax.limits[0]):
            with self.head.lock:
                ax.move_to(target)
            self._wait_axes((st.name,), link, tokenizer, queue)
            if not self.silent:
                link.write(code)
        with self.head.lock:
            ax.move_to(0)
        self._wait_axes((st.name,), link, tokenizer, queue)
        with self.head.lock:
            ax.set_position(0)
            ax.speed = float(abs(st.desired_speed)) if self.ctrl_mode == "I" else float(st.upper)


class _Refused(Exception):
    """A command the unit answers with ``! <message>``."""
