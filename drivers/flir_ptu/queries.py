"""What a FLIR PTU reads back: numeric queries confirmed against a corrupting line, the poll's rounds,
and whether the head is moving (a mixin of :class:`~drivers.flir_ptu.unit.FlirPtuUnit`)."""

from __future__ import annotations

import time

from . import codec
from .codec import AXES
from .link import _BadReply, _implausible
from ..errors import CommandTimeout, ProtocolError

class FlirQueries:
    """Reads: numbers, rounds of them, positions, targets, speeds, motion."""

    def _number(self, command: str, *, confirm: bool | None = None, integer: bool = True, rate: float = 0.0):
        """A numeric query; confirmed by agreeing re-reads when asked or when the line is suspect.

        ``rate`` (steps/s) is how fast the value may legitimately change between reads
        (a moving axis): then two consecutive reads must agree within what the axis
        could have moved; a value at rest must come back the same twice.
        """
        def read():
            for attempt in range(1 + self.retries):
                ok = self._run(command, retry=True)
                bad = _implausible(ok)
                if bad is None:
                    return ok.number, time.monotonic()
                self._suspect()
                if attempt == self.retries:
                    raise _BadReply(f"FLIR PTU: the reply to {command} {bad}: {ok.text!r}")
                self.retried += 1

        v, t = read()
        if not (confirm or (confirm is None and self._confirming())):
            return self._settle(command, v, integer, rate)
        eps = 0.5 if integer else 1e-9 * max(1.0, abs(v))
        seen = [v]
        prior = self._rest_values.get(command) if rate == 0 else None
        for _ in range(5):
            v2, t2 = read()
            self.confirmed += 1
            if rate > 0:
                # dt is capped so that a slow (retried) read can't widen the window to any value
                if abs(v2 - v) <= rate * min(t2 - t, 0.06) + eps:
                    return self._settle(command, v2, integer, rate)
            else:
                agree = sum(abs(v2 - x) <= eps for x in seen) + 1
                # at rest, a value that contradicts the last one read needs a third witness
                need = 3 if prior is not None and abs(v2 - prior) > eps else 2
                if agree >= need:
                    return self._settle(command, v2, integer, rate)
            seen.append(v2)
            v, t = v2, t2
        raise ProtocolError(f"FLIR PTU: replies to {command} keep disagreeing ({', '.join(f'{x:g}' for x in seen)}); "
                            f"the line corrupts data")

    def _settle(self, command: str, v: float, integer: bool, rate: float):
        if rate == 0:
            self._rest_values[command] = v
        return int(round(v)) if integer else v

    @property
    def _maybe_moving(self) -> bool:
        return self._maybe_moving_flag

    @_maybe_moving.setter
    def _maybe_moving(self, value: bool) -> None:
        if value:
            self._rest_values.clear()            # a motion command: old positions are no prior
        self._maybe_moving_flag = value

    def _rate(self, axis: str) -> float:
        """How fast a read of ``axis`` may change: 0 when the head is known to be at rest."""
        return self._max_rate(axis) if self._maybe_moving else 0.0

    def _max_rate(self, axis: str) -> float:
        return float(self._speed_bounds.get(axis, (0, 0))[1]) * 1.2

    # ------------------------------------------------------------------ rounds
    def _round(self, *commands: str) -> list:
        """The numeric queries ``commands`` read in one hold of the port.

        They go out in one write and their replies are read in order (:meth:`_run_many`), unless the
        line looks corrupt (then each is read and confirmed on its own) or the unit doesn't answer a
        batch. A halt waiting for the port goes between two replies rather than after all (four
        queries are ~40 ms at 9600 baud, the halt frame 2 ms); a round a halt came into is read again
        from its start, since what it read before the halt says nothing of the head after it.
        """
        rates = {"PP": "pan", "TP": "tilt"}

        def rate(command: str) -> float:
            return 0.0 if rates.get(command) is None else self._rate(rates[command])

        with self.t.exchange():
            for _ in range(3):
                self.t.yield_to_priority()           # a halt already waiting goes first
                values = self._batched(commands, rate)
                if values is not None:
                    return values
                if self.t.priority_waiting:
                    continue                         # it gave way: the halt goes now, the round is read again
                values = []
                for command in commands:
                    if self.t.yield_to_priority() and values:
                        break
                    values.append(self._number(command, rate=rate(command)))
                else:
                    return values
            # halts one after another: the round is read once more, to its end (the halts went first)
            self.t.yield_to_priority()
            values = self._batched(commands, rate, give_way=False)
            return values if values is not None else [self._number(c, rate=rate(c)) for c in commands]

    def _batched(self, commands: tuple[str, ...], rate, give_way: bool = True) -> list[int] | None:
        """The round in one write, or None: the link isn't batching, the line looks corrupt (each number
        is then confirmed on its own), the round gave way to a halt, or the unit didn't answer it so."""
        if not self.batching or self._confirming():
            return None
        frames = self._run_many(commands, give_way)
        if frames is None:
            return None
        return [self._settle(c, f.number, True, rate(c)) for c, f in zip(commands, frames)]

    def position(self) -> tuple[int, int]:
        p, t = self._round("PP", "TP")
        self._last_position = (p, t)
        return p, t

    def targets(self) -> tuple[int, int]:
        """The unit's desired (target) position per axis (the ``PO``/``TO`` query)."""
        po, to = self._round("PO", "TO")
        return po, to

    def speeds(self) -> dict[str, int]:
        """Desired speeds (``PS``/``TS`` queries): steps/s, signed in velocity mode."""
        with self.t.exchange():
            return {a: self._number(codec.axis_letter(a) + "S") for a in AXES}

    # ------------------------------------------------------------------ moving or not
    def _motion(self) -> tuple[bool, tuple[int, int]]:
        """(moving, position) from one round of reads, holding the port once.

        Speeds or targets are read before the positions: a head that has stopped (or arrived) by then
        is reported stopped with its final position, never with one read just before it stopped.
        """
        with self.t.exchange():
            if self._velocity_mode:
                # in velocity mode the target means nothing: the current speed (PD/TD query) says it
                pd, td, pp, tp = self._round("PD", "TD", "PP", "TP")
                pos = (pp, tp)
                moving = bool(pd or td)
            else:
                po, to, pp, tp = self._round("PO", "TO", "PP", "TP")
                tgt, pos = (po, to), (pp, tp)
                moving = False
                now = time.monotonic()
                for axis, p, t in zip(AXES, pos, tgt):
                    if p == t:
                        self._stall.pop(axis, None)
                        continue
                    # not at its target: moving, unless it hasn't budged for a second (stalled, blocked)
                    seen = self._stall.get(axis)
                    if seen is None or seen[0] != p:
                        self._stall[axis] = (p, now)
                        moving = True
                    elif now - seen[1] < 1.0:
                        moving = True
            self._maybe_moving = moving
        self._last_position = pos
        return moving, pos

    def is_moving(self) -> bool:
        return self._motion()[0]

    def motion(self) -> tuple[bool, tuple[int, int]]:
        return self._motion()

    def wait(self, timeout: float = 60.0, poll: float = 0.05) -> tuple[int, int]:
        end = time.monotonic() + timeout
        while True:
            moving, pos = self._motion()
            if not moving:
                return pos
            if time.monotonic() > end:
                raise CommandTimeout(f"the head was still moving after {timeout:.1f} s (at {pos[0]}, {pos[1]})")
            time.sleep(poll)
