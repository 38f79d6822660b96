"""The firmware of a simulated Pelco-D receiver (dome / pan-tilt head), over a ``Link``.

What it does, and where from (``reference/protocols.md`` 2 and 5.2):

- Frames: the sliding 7-byte window of ``drivers.pelco_d.codec.decode_command``;
  a frame with a bad checksum is never seen, and one for another address is
  ignored silently, as a unit on a multi-drop bus does. Address 0xFF
  (broadcast on some units) is not special: the rig has one address.
- Replies: the general response ``FF addr alarm ck`` to every command it
  accepts, and the extended reply ``FF addr 00 59|5B MSB LSB ck`` to the
  position queries 0x51/0x53 (0x55, zoom, answers 0x5D with 0: no lens). The
  18-byte device query 0x45 is not answered (like the Bosch MIC-550). The
  rig's ``[head.options]`` ``replies`` makes it answer only queries
  ("extended-only") or nothing at all (``false``, a TX-only line): it still acts.
- How it counts: the rig's ``[head.options]`` (the keys of a service's
  ``[heads.options]``, :mod:`drivers.pelco_d.options`): ``pan_direction`` /
  ``tilt_direction`` -1 puts ``-steps`` on the wire for that axis (the speed
  bits keep their sense: right 0x02 and up 0x08 still turn the head the way
  the steps grow), ``tilt_convention`` / ``tilt_offset`` how tilt is written.
- Speed moves: CMD2 right 0x02 / left 0x04 / up 0x08 / down 0x10, DATA1 pan
  speed, DATA2 tilt speed, through the codec's linear curve
  (``speed_from_byte``: steps/s = max_speed * byte / 64; 0x40 turbo = max_speed;
  tilt bytes above 0x3F and pan bytes above 0x40 are read as the maximum,
  because some drivers send 0xFF for turbo). Each standard command is the whole
  state: an axis without a direction bit (stop = all clear) decelerates to rest,
  which also ends a position move on it.
- Absolute positions 0x4B / 0x4D (hundredths of a degree): a trapezoidal move
  with the rig's speed and acceleration; queries during it report the
  intermediate position. Pan wraps at 36000; tilt uses the engine's
  ``AxisConvention`` ("wrap" by default: negative tilt is 36000 - x). A target
  outside the rig's limits is refused: no motion, and the general reply
  carries alarm 0x01 so that a host that reads replies can tell. (Real units
  differ here, most clamp or ignore silently; 0x01 is our choice.)
- Presets 1..255: set stores the current position, clear forgets it, go moves
  there with the profile (an unknown preset: no motion). Go to 0x21 flips pan by
  180 degrees and 0x22 goes to pan zero, as the extended command table says,
  when the target is within the limits.
- Set zero 0x49 makes the current pan the reported zero (a coordinate shift,
  the head does not move); remote reset 0x0F stops, then re-homes both axes to
  (reported) zero with the profile. Presets and the zero survive both, and
  reconnects: one engine lives as long as its simulator.
"""

from __future__ import annotations

import threading

from drivers.pelco_d import codec as c
from drivers.pelco_d.options import Behaviour

ALARM_REFUSED = 0x01


class PelcoEngine:
    """One Pelco-D unit: ``serve(link)`` answers one connection until it closes.

    ``behaviour`` (default: the rig's ``[head.options]``) says how it counts and what it answers.
    """

    protocol = "pelco-d"

    def __init__(self, head, rig, *, behaviour: Behaviour | None = None):
        self.head = head
        hr = getattr(rig, "head", rig)          # a Rig or its HeadRig
        self.address = int(hr.address)
        self.max_speed = float(hr.max_speed)
        self.pan_limits = tuple(hr.pan_limits)
        self.tilt_limits = tuple(hr.tilt_limits)
        ways = behaviour or getattr(hr, "options", None) or Behaviour()
        self.pan_convention, self.tilt_convention, self.replies = ways.pan, ways.tilt, ways.replies
        self.presets: dict[int, tuple[int, int]] = {}
        self.pan_zero = 0                        # true pan steps that read as 0 (set zero 0x49)
        self.ignored = 0                         # frames for other addresses
        self._lock = threading.Lock()

    # -- the wire --------------------------------------------------------------------------
    def serve(self, link) -> None:
        buf = bytearray()
        while not link.closed:
            try:
                data = link.read(0.2)
            except (EOFError, OSError):
                return
            if not data:
                continue
            buf += data
            while True:
                used, cmd = c.decode_command(buf)
                del buf[:used]
                if cmd is None:
                    break
                reply = self.handle(cmd)
                if reply:
                    try:
                        link.write(reply)
                    except (EOFError, OSError):
                        return

    def handle(self, cmd: c.Command) -> bytes | None:
        """Act on one valid frame; the bytes to answer (None: stay silent)."""
        if cmd.address != self.address:
            self.ignored += 1
            return None
        reply = self._act(cmd)
        if self.replies == "none" or (self.replies == "extended-only" and not _is_query(cmd)):
            return None
        return reply

    def _act(self, cmd: c.Command) -> bytes | None:
        with self._lock, self.head.lock:
            if not cmd.extended:
                self._speed_move(cmd)
                return self._general(cmd)
            op = cmd.cmd2
            if op in (c.QUERY_PAN, c.QUERY_TILT, c.QUERY_ZOOM):
                return self._position_reply(op)
            if op == c.SET_PAN:
                return self._general(cmd, 0 if self._set_pan(cmd.value) else ALARM_REFUSED)
            if op == c.SET_TILT:
                return self._general(cmd, 0 if self._set_tilt(cmd.value) else ALARM_REFUSED)
            if op == c.SET_PRESET:
                if cmd.data2:
                    self.presets[cmd.data2] = self.reported()
                return self._general(cmd)
            if op == c.CLEAR_PRESET:
                self.presets.pop(cmd.data2, None)
                return self._general(cmd)
            if op == c.GOTO_PRESET:
                return self._general(cmd, 0 if self._goto(cmd.data2) else ALARM_REFUSED)
            if op == c.SET_ZERO:
                self.pan_zero = round(self.head.pan.position())
                return self._general(cmd)
            if op == c.REMOTE_RESET:
                self.head.pan.move_to(self.pan_zero)
                self.head.tilt.move_to(0)
                return self._general(cmd)
            if op == 0x45:               # device query: 18-byte reply we don't model
                return None
            return self._general(cmd)    # aux, lens, baud...: accepted, nothing to move

    # -- state -----------------------------------------------------------------------------
    def reported(self) -> tuple[int, int]:
        """(pan, tilt) in the unit's own signed steps, as it reports them."""
        p, t = self.head.steps()
        return round(p) - self.pan_zero, round(t)

    def _general(self, cmd: c.Command, alarm: int = 0) -> bytes:
        return c.general_reply(self.address, cmd.checksum, alarm)

    def _position_reply(self, op: int) -> bytes:
        pan, tilt = self.reported()
        if op == c.QUERY_PAN:
            return c.position_reply(self.address, c.PAN_REPLY, self.pan_convention.wire_from_steps(pan))
        if op == c.QUERY_TILT:
            return c.position_reply(self.address, c.TILT_REPLY, self.tilt_convention.wire_from_steps(tilt))
        return c.position_reply(self.address, c.ZOOM_REPLY, 0)

    def _pan_limits_reported(self) -> tuple[int, int]:
        return self.pan_limits[0] - self.pan_zero, self.pan_limits[1] - self.pan_zero

    def _pan_target(self, reported: int) -> bool:
        lo, hi = self._pan_limits_reported()
        if not lo <= reported <= hi:
            return False
        self.head.pan.move_to(reported + self.pan_zero)
        return True

    def _set_pan(self, wire: int) -> bool:
        if wire >= c.WIRE_TURN:
            return False
        target = self.pan_convention.steps_from_wire(wire, self._pan_limits_reported(), near=self.reported()[0])
        return self._pan_target(target)

    def _set_tilt(self, wire: int) -> bool:
        if wire >= c.WIRE_TURN:
            return False
        target = self.tilt_convention.steps_from_wire(wire, self.tilt_limits, near=self.reported()[1])
        if not self.tilt_limits[0] <= target <= self.tilt_limits[1]:
            return False
        self.head.tilt.move_to(target)
        return True

    def _goto(self, preset: int) -> bool:
        if preset == c.PRESET_FLIP:
            pan = self.reported()[0]
            lo, hi = self._pan_limits_reported()
            for target in (pan + 18000, pan - 18000):
                if lo <= target <= hi:
                    return self._pan_target(target)
            return False
        if preset == c.PRESET_ZERO_PAN:
            return self._pan_target(0)
        if preset not in self.presets:
            return True                  # nothing stored: nothing to do (not an error on real units)
        pan, tilt = self.presets[preset]
        lo, hi = self._pan_limits_reported()
        if not (lo <= pan <= hi and self.tilt_limits[0] <= tilt <= self.tilt_limits[1]):
            return False                 # stored before a set-zero moved the limits
        self.head.pan.move_to(pan + self.pan_zero)
        self.head.tilt.move_to(tilt)
        return True

    def _speed_move(self, cmd: c.Command) -> None:
        bits = cmd.cmd2
        pan_dir = (1 if bits & c.RIGHT else 0) - (1 if bits & c.LEFT else 0)
        tilt_dir = (1 if bits & c.UP else 0) - (1 if bits & c.DOWN else 0)
        pan_v = pan_dir * c.speed_from_byte(min(cmd.data1, c.TURBO), self.max_speed)
        tilt_v = tilt_dir * c.speed_from_byte(min(cmd.data2, c.MAX_SPEED), self.max_speed)
        for axis, v in ((self.head.pan, pan_v), (self.head.tilt, tilt_v)):
            if v:
                axis.set_velocity(v)
            else:
                axis.halt()


def _is_query(cmd: c.Command) -> bool:
    return cmd.extended and cmd.cmd2 in c.REPLY_TO
