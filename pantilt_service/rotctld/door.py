"""The rotator door: hamlib's ``rotctld`` on TCP, steering one head through the core.

Gpredict (satellite passes), sun trackers and ``rotctl -m 2`` connect, ask ``\\dump_state`` and then
poll ``p`` and send ``P az el`` about once a second. Each line is one core command: ``P`` a ``Move`` in
degrees (through the calibration, within the limits; the newest move wins, so a tracker's stream of
targets never queues), ``S`` the halt (``Control.halt_now_async``, on the safety executor, never behind a move),
``K`` a ``Home``, ``M`` a ``Velocity`` whose dead-man is the core's longest (``M`` has no keep-alive:
the head stops 10 s after the last one unless ``S`` comes first). The protocol has no credentials, so
the door listens on loopback unless told otherwise and acts as an operator named "rotctld".

It runs on its own thread and event loop, as the ONVIF device does: a stuck client can't slow REST.
Clients are bounded (``max_clients``; each line ``MAX_LINE`` bytes, an idle client closed after
``idle_s``), and a bug in a handler answers ``RPRT -7`` and closes that client only.
"""

from __future__ import annotations

import asyncio
import logging

from ..auth import Principal
from ..core import commands as C
from ..core.errors import error_kind
from ..edge.http import cant_listen
from ..edge.loop_door import LoopDoor
from ..edge.error_table import wire
from . import protocol as P
from .azel import azel_from_pan_tilt, azel_limits, pan_tilt_from_azel

log = logging.getLogger("pantilt.rotctld")

WHO = Principal(role="operator", name="rotctld")
MAX_CLIENTS = 16
IDLE_S = 300.0            # Gpredict polls every second or so; a client silent this long has gone
M_DEADMAN_S = C.DEADMAN_RANGE_S[1]        # the core's longest dead-man


class RotctldDoor(LoopDoor):
    """``RotctldDoor(control, config.rotctld)``: ``start()``, ``port``, ``health()``, ``stop()``."""

    name = "rotctld"

    def __init__(self, control, rc, *, max_clients: int = MAX_CLIENTS, idle_s: float = IDLE_S):
        super().__init__(max_clients=max_clients)
        self.control, self.head, self.offset = control, rc.head, rc.azimuth_offset_deg
        self.host, self.port = rc.host, rc.port
        self.idle_s = idle_s
        self._server = None

    # -- the door protocol (start and stop: LoopDoor's) -------------------------------------------
    def banner(self) -> str:
        return f"rotctld (hamlib) on {self.host}:{self.port} steering {self.head}"

    def health(self) -> dict:
        return {"door": self.name, "serving": self.running, "port": self.port,
                "clients": self.clients}

    async def open(self, loop) -> None:
        self._server = await asyncio.start_server(self.admitting(self._client), self.host, self.port, limit=P.MAX_LINE + 2)
        self.port = self._server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        self._server.close()
        await self._server.wait_closed()

    def cant_listen(self, e: OSError) -> BaseException:
        return cant_listen(self.host, self.port, e, "rotctld.port")

    # -- one client ---------------------------------------------------------------------------------
    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await asyncio.wait_for(reader.readline(), self.idle_s)
                except (asyncio.TimeoutError, asyncio.LimitOverrunError, ValueError):
                    break   # silent too long, or a line no client of this protocol sends
                if not line:
                    break
                text = line.decode("ascii", "replace").rstrip("\r\n")
                try:
                    answer = await self._answer(text)
                except Exception:
                    log.exception("rotctld: a bug answering %r", text[:80])
                    writer.write(P.reply(None, code=P.RPRT["internal"]))
                    break
                if answer is None:   # q, Q, \quit, with or without an extended prefix: the parser's word
                    break
                writer.write(answer)
                await writer.drain()
        except ConnectionError:
            pass

    async def _answer(self, text: str) -> bytes | None:
        """The reply to one line; None when the line asks to end the connection."""
        try:
            request = P.parse(text)
        except P.Refused as e:
            return P.reply(e.request, code=e.code)
        if request.name == "quit":
            return None
        try:
            return await getattr(self, f"_{request.name}")(request)
        except Exception as e:
            kind = error_kind(e)
            if kind == "internal":
                raise
            log.info("rotctld: %s refused (%s): %s", request.name, kind, e)
            return P.reply(request, code=P.RPRT[wire(kind).rotctld])   # the one error table

    # -- the commands -------------------------------------------------------------------------------
    def _signs(self, view: dict) -> dict:
        return view["view_signs"]

    async def _get_pos(self, r: P.Request) -> bytes:
        view = self.control.head_view(self.head)
        pan, tilt = view["pan"]["deg"], view["tilt"]["deg"]
        if pan is None or tilt is None:
            return P.reply(r, code=P.RPRT["unavailable"])
        az, el = azel_from_pan_tilt(pan, tilt, self._signs(view), self.offset)
        return P.reply(r, P.position_values(az, el))

    async def _set_pos(self, r: P.Request) -> bytes:
        view = self.control.head_view(self.head)
        limits = view["limits"]
        pan, tilt = pan_tilt_from_azel(r.args[0], r.args[1], self._signs(view), self.offset,
                                       None if limits is None else limits["pan_deg"], view["pan"]["deg"])
        await self.control.execute(self.head, C.Move(pan=C.Axis(deg=pan), tilt=C.Axis(deg=tilt)), WHO,
                                   C.Meta(origin="rotctld"))
        return P.reply(r)

    async def _stop(self, r: P.Request) -> bytes:
        await self.control.halt_now_async(self.head, WHO, "rotctld stop", C.Meta(origin="rotctld"))
        return P.reply(r)

    async def _park(self, r: P.Request) -> bytes:
        await self.control.execute(self.head, C.Home(), WHO, C.Meta(origin="rotctld"))
        return P.reply(r)

    async def _move(self, r: P.Request) -> bytes:
        direction, speed = r.args
        if direction not in P.DIRECTIONS or not (speed == -1 or 1 <= speed <= 100):
            return P.reply(r, code=P.RPRT["invalid"])
        view = self.control.head_view(self.head)
        signs, top = self._signs(view), view["max_speed_deg_s"]
        rate = top * (0.5 if speed == -1 else speed / 100.0)
        right, up = P.DIRECTIONS[direction]
        await self.control.execute(self.head, C.Velocity(pan_deg_s=signs["pan"] * right * rate,
                                                         tilt_deg_s=signs["tilt"] * up * rate,
                                                         timeout_s=M_DEADMAN_S), WHO, C.Meta(origin="rotctld"))
        return P.reply(r)

    async def _get_info(self, r: P.Request) -> bytes:
        view = self.control.head_view(self.head)
        return P.reply(r, [("Info", f"pantilt {self.head} ({view['protocol']})")])

    async def _dump_state(self, r: P.Request) -> bytes:
        view = self.control.head_view(self.head)
        limits = view["limits"]
        if limits is None:   # not reached yet: hamlib's dummy rotator's range, refused by the core if beyond
            return P.dump_state(-180.0, 450.0, 0.0, 90.0)
        return P.dump_state(*azel_limits(limits["pan_deg"], limits["tilt_deg"], self._signs(view), self.offset))
