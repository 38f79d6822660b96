"""How one command crosses a FLIR PTU's line: write, read to its reply, retry, resync, and the unit's
unsolicited codes picked out wherever they land (a mixin of :class:`~drivers.flir_ptu.unit.FlirPtuUnit`)."""

from __future__ import annotations

import time

from . import codec
from .codec import AXES, Async, Banner, Error, Ok
from ..errors import CommandTimeout, LimitError, PanTiltError, ProtocolError, UnavailableError, UnitError
from ..unit import Notice

_NOTICE_KINDS = {"!P": "limit_hit", "!T": "limit_hit", "!D": "cable_disconnect", "#P": "position_trigger",
                 "#T": "position_trigger", "$P": "speed_trigger", "$T": "speed_trigger"}

class _BadReply(ProtocolError):
    """A reply that can't be the answer (no number for a numeric query, stale echo, corrupted line)."""




class FlirLink:
    """Commands on the wire, one at a time; the state they use is the unit's (see ``FlirPtuUnit.__init__``)."""

    def _drain(self, max_wait: float, quiet: float = 0.12) -> None:
        """Read and drop whatever the unit sends (banner, stale replies) until it is quiet."""
        end = time.monotonic() + max_wait
        buf = b""
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            chunk = self.t.read(4096, min(quiet, left))
            if not chunk:
                break
            buf += chunk
            if b"Initializing" in buf and buf.endswith((b"\r", b"\n")):
                break
        buf += self.t.reset_input()
        self._owed = 0                           # whatever the unit still owed came in the drain
        if buf:
            frames = self._scan(buf)
            self.banners += sum(isinstance(f, Banner) for f in frames)
            self.noise_bytes += len(buf)

    def _confirming(self) -> bool:
        return self.confirm if self.confirm is not None else self._suspect_left > 0

    def _suspect(self) -> None:
        """A sign that the line corrupts data: confirm numeric replies for a while."""
        self._suspect_left = 400

    def _ensure_ready(self, init_first: bool = True) -> None:
        if not self._open:
            raise UnavailableError(f"the FLIR PTU on {self.t.url} is closed")
        reopened = self.t.ensure_open(self.reply_timeout)
        if reopened:
            self._owed = 0                       # a new link: nothing of the old one will come
        if self._initializing or not init_first:
            # (a halt goes out before the bring-up: stopping comes first, the modes after)
            self._need_init = self._need_init or reopened     # finish this bring-up; redo it after
            return
        if reopened or self._need_init:
            # a new link, or the unit rebooted: its modes may be the power-up ones; re-read before anything else
            self._init_link(full=False)

    def _run(self, command: str, argument=None, *, retry: bool, timeout: float | None = None,
             priority: bool = False, init_first: bool = True) -> Ok:
        """Send one command and return its ``Ok``; unit refusals become ``UnitError``/``LimitError``.

        ``retry`` allows resending after a resync (queries and idempotent commands only).
        """
        wire = codec.encode(command, argument)
        name = wire.decode("ascii").strip()
        if self.address is not None:
            wire = f"_{self.address} ".encode() + wire
        attempts = 1 + (self.retries if retry else 0)
        with self.t.exchange(priority=priority):
            for attempt in range(attempts):
                last = attempt == attempts - 1
                try:
                    self._ensure_ready(init_first)
                    self.commands += 1
                    if self._suspect_left > 0:
                        self._suspect_left -= 1
                    frame = self._transact(wire, name, timeout or self.reply_timeout)
                except (CommandTimeout, _BadReply) as e:
                    self._note(e)
                    self._suspect()
                    if last or self._halt_waiting(priority):
                        raise
                    self.retried += 1
                    self._resync()
                    continue
                except UnavailableError as e:
                    self._note(e)
                    if last or not self._open or self._halt_waiting(priority):
                        raise
                    self.retried += 1
                    continue
                if isinstance(frame, Error):
                    if frame.kind in ("illegal_command", "other") and retry and not last:
                        # a valid command called illegal, or an error text we don't know: either
                        # direction of the line garbled it (no checksum); an idempotent command may go again
                        self._suspect()
                        self.retried += 1
                        self._resync()
                        continue
                    self.unit_errors += 1
                    raise self._refusal(name, frame)
                self.last_ok = time.time()
                return frame
        raise AssertionError("unreachable")  # pragma: no cover

    def _halt_waiting(self, priority: bool) -> bool:
        # a halt queued for the port goes before our retries (and their resync drains)
        return not priority and self.t.priority_waiting

    def _transact(self, wire: bytes, name: str, timeout: float):
        """Flush, write, and read until a reply frame (Ok or Error) or the deadline."""
        return self._replies(wire, [name], timeout)[0]

    def _replies(self, wire: bytes, names: list[str], timeout: float, *, give_way: bool = False) -> list | None:
        """Write ``wire`` (the commands ``names``) and read one reply frame (Ok or Error) per name, in order,
        by the deadline.

        Replies the unit still owes for a round that gave way to a halt come first on the line: they are
        read and skipped by count (not flushed, which could cut one in half and leave its tail to look
        like the next reply). ``give_way``: when a halt waits for the port and no reply is half-read,
        stop and return None; the replies not yet read become owed.
        """
        if not self._owed:
            self._scan(self.t.reset_input())     # stale bytes may hold a limit hit that came between replies
        self.t.write(wire)
        deadline = time.monotonic() + timeout
        buf = b""
        got = []
        while len(got) < len(names):
            name = names[len(got)]
            used, frame = codec.decode(buf)
            if used == 0:
                if give_way and self.t.priority_waiting and not buf.strip(b"\r\n \t\x00"):
                    self._owed += len(names) - len(got)
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    used, frame = codec.decode(buf, final=True) if buf else (0, None)
                    if isinstance(frame, (Ok, Error)) and not self._owed and self._is_ours(frame, name) \
                            and len(got) == len(names) - 1:
                        got.append(frame)
                        return got
                    got_text = f"; got {buf[:60]!r}" if buf else self.t.silence_hint()
                    raise CommandTimeout(f"FLIR PTU: no reply to {name} within {timeout:.2f} s{got_text}")
                buf += self.t.read(4096, left)
                continue
            chunk, buf = buf[:used], buf[used:]
            if frame is None:
                if chunk.strip(b"\r\n \t\x00"):
                    # a whole line that isn't a frame, after our command: most likely our reply,
                    # corrupted. Give a real reply a short grace, then call it bad.
                    self.noise_bytes += len(chunk)
                    self._suspect()
                    deadline = min(deadline, time.monotonic() + self._grace())
                continue
            if isinstance(frame, Async):
                self._async(frame.code)
                continue
            if isinstance(frame, Banner):
                self.banners += 1
                self._need_init = True             # the unit has rebooted: its modes are the power-up ones
                continue
            for code in frame.asyncs:
                self._async(code)
            if self._owed:
                self._owed -= 1                    # the answer to a query of the round that gave way
                self.owed_skipped += 1
                continue
            if not self._is_ours(frame, name):
                self.noise_bytes += len(chunk)
                self._suspect()
                deadline = min(deadline, time.monotonic() + self._grace())
                continue
            got.append(frame)
        return got

    def _run_many(self, commands: tuple[str, ...], give_way: bool = True) -> list[Ok] | None:
        """Queries written at once (the unit answers them in order) and their replies: one plausible
        ``Ok`` per query, or None.

        None when a halt came for the port (with ``give_way``: it goes now, see :meth:`_replies`), or when the replies did not
        come back one per query (a corrupting line, a unit that drops type-ahead): then the caller reads
        the queries one by one, and after three such rounds in a row this link stops batching.
        """
        wire = b"".join(codec.encode(c) for c in commands)
        if self.address is not None:
            wire = f"_{self.address} ".encode() + wire      # one selection holds for the whole line
        with self.t.exchange():
            self._ensure_ready()
            self.commands += len(commands)
            self._suspect_left = max(0, self._suspect_left - len(commands))
            try:
                frames = self._replies(wire, list(commands), self.reply_timeout, give_way=give_way)
            except (CommandTimeout, UnavailableError) as e:
                self._note(e)
                if isinstance(e, CommandTimeout):
                    self._suspect()
                    self._resync()
                return self._batch_failed()
            if frames is None:
                return None
            if any(not isinstance(f, Ok) or _implausible(f) is not None for f in frames):
                self._suspect()
                return self._batch_failed()
            self.last_ok = time.time()
            self.batched_rounds += 1
            self._batch_failures = 0
            return frames

    def _batch_failed(self) -> None:
        self.batch_fallbacks += 1
        self.retried += 1                        # the round is read again, one query at a time
        self._batch_failures += 1
        if self._batch_failures >= 3:
            self.batching = False
        return None

    # ------------------------------------------------------------------ unsolicited codes
    def _scan(self, buf: bytes) -> list:
        """The frames in bytes we are about to drop, their async codes noted."""
        if not buf:
            return []
        frames, _ = codec.decode_all(buf, final=True)
        for f in frames:
            if isinstance(f, Async):
                self._async(f.code)
            else:
                for code in getattr(f, "asyncs", ()):
                    self._async(code)
        return frames

    def _async(self, code: str) -> None:
        self.async_codes += 1
        if self._in_reset:
            return
        axis = {"P": "pan", "T": "tilt"}.get(code[1:])
        kind = _NOTICE_KINDS.get(code, "other")
        position = None
        if axis is not None and self._last_position is not None:
            position = self._last_position[AXES.index(axis)]
        side = self._side(axis, position) if kind == "limit_hit" else None
        if kind == "limit_hit":
            self.limit_hits += 1
        notice = Notice(kind, axis, side, code, time.time(), position)
        with self._notices_lock:
            self._notices.append(notice)
        callback = self.on_notice
        if callback is not None:
            try:
                callback(notice)
            except Exception:    # a listener's bug must not break the command that read the code
                pass

    def _side(self, axis: str | None, position: int | None) -> str | None:
        """Which limit an axis hit: the way it was last sent, else the nearer factory limit."""
        if axis is None:
            return None
        heading = self._heading.get(axis, 0)
        if heading:
            return "max" if heading > 0 else "min"
        if position is not None and self._factory_limits is not None:
            lo, hi = getattr(self._factory_limits, axis)
            return "max" if hi - position <= position - lo else "min"
        return None

    def notices(self) -> list[Notice]:
        """What the unit said by itself since the last call (limit hits first of all), oldest first."""
        with self._notices_lock:
            out = list(self._notices)
            self._notices.clear()
        return out

    def _grace(self) -> float:
        # long enough for a verbose reply line at the link's baud rate
        return 0.05 + 120 * 10 / max(self.t.baudrate, 300)

    def _is_ours(self, frame, name: str) -> bool:
        """A reply with echoed text must echo our command (else it's stale or corrupted); an action's
        reply is a bare ``*`` (one with a value answered a query)."""
        if isinstance(frame, Ok) and frame.value is not None and codec.answers_bare(name):
            return False
        if not frame.echo:
            return True
        if not any(c.isalnum() for c in frame.echo):
            self._suspect()                      # line noise in front of the reply, not an echo
            return True
        echoed = frame.echo.split()[-1].upper() if frame.echo.split() else ""
        if echoed == name.upper():
            self._need_init = self._need_init or name not in ("ED",)   # echo is on: the unit lost our modes
            return True
        return False

    def _resync(self) -> None:
        """After a timeout or a bad reply: a bare delimiter ends any half-received token, then drain."""
        self.resyncs += 1
        try:
            self.t.write(codec.DELIM)
            self._drain(0.5, quiet=0.08)
        except UnavailableError:
            pass                                 # the next attempt reopens

    def _note(self, e: Exception) -> None:
        self.errors += 1
        if isinstance(e, CommandTimeout):
            self.timeouts += 1
        self.last_error = str(e)

    def _refusal(self, name: str, frame: Error) -> PanTiltError:
        self.errors += 1
        self.last_error = f"{name}: {frame.message}"
        if frame.kind in ("max_position", "min_position", "speed"):
            cmd = codec.parse_command(name)
            requested = codec.parse_int(cmd.argument) if cmd is not None else None
            limit = None if frame.limit is None else int(frame.limit)
            axis = frame.axis or (cmd.axis if cmd is not None else None)
            known = getattr(self._limits, axis, None) if axis and self._limits else None
            if frame.kind == "max_position":
                limits = (known[0] if known else None, limit)
            elif frame.kind == "min_position":
                limits = (limit, known[1] if known else None)
            else:
                limits = self._speed_bounds.get(axis)
            return LimitError(f"the FLIR PTU refused {name}: {frame.message}", axis, requested, limits)
        return UnitError(f"the FLIR PTU refused {name}: {frame.message}")


def _implausible(ok: Ok) -> str | None:
    """Why a numeric reply can't be trusted (a line without checksum corrupts silently), or None."""
    if ok.number is None:
        return "has no number"
    if any(not 32 <= ord(c) < 127 for c in ok.value or ""):
        return "has corrupted characters"
    if not any(c.isalpha() for c in ok.value) and not codec.is_number(ok.value):
        return "is not a number"          # terse replies are the number alone
    return None
