"""Several heads on any hosts follow one target (spec section 12 over hosts): the front's ``/targets/track``.

Each host does what only it can do at frame rate, and the front only what needs all of them:

- the front forwards one head's ``track`` (the same target, hold pixel and lost_after_s) to every named head;
  a head whose host takes it follows the target itself, in its own frames (or the detections posted here,
  forwarded to it), with its own poll history, and publishes each sighting with its steps at the frame's
  exposure (``track_sighting`` on its events topic);
- the front triangulates those sightings (the core's :class:`~pantilt_service.core.track_together.Fusion`,
  over the calibrations the hosts publish) and filters the point;
- a head whose host can't track the target (no camera for a marker), or whose own track lost it while
  others still see it, is sent ``point`` at the filtered point predicted to when it arrives, every
  :data:`LOOK_EVERY_S`, one in flight per head, each expiring at the broker after :data:`LOOK_EXPIRY_S`
  (a late one moves no head).

What latency costs: a sighting reaches the front an MQTT hop after its detection, and a look a hop after
the fix; the fix is stamped with the exposure, so the prediction spans both hops (tens of milliseconds on
one broker, what a bridge adds across sites). A head's own track ending by a halt or a newer move (its
host's rule) ends the whole track; so does a halt of a looked-at head (its ``move_aborted``).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import threading
import time

from calibration import head_views

from ..core import commands as C
from ..core import targets
from ..core.errors import NotFound, PanTiltError
from ..core.ports import now_iso
from ..core.track_together import COAST_S, Fusion
from .world import FleetWorld

log = logging.getLogger("pantilt.fleet")

LOOK_EVERY_S = 0.2
LOOK_EXPIRY_S = 1
LOOK_LEAD_S = 0.1     # from the front's prediction to the head's move: the MQTT hop and the host's solve
_ids = itertools.count(1)


class FleetTrack:
    def __init__(self, cmd: C.TrackTogether, views: dict, who: str):
        self.id = f"f-{next(_ids)}"
        self.cmd, self.who = cmd, who
        self.fusion = Fusion(views)
        self.heads: dict[str, dict] = {h: {"role": None, "track": None, "detail": None, "sightings": 0,
                                           "looks": 0} for h in views}
        self.state, self.reason, self.since = "acquiring", None, now_iso()
        self.fixed_at: float | None = None
        self.task: asyncio.Task | None = None
        self._lock = threading.Lock()

    @property
    def alive(self) -> bool:
        return self.state in ("acquiring", "tracking")

    def view(self) -> dict:
        with self._lock:
            head = {"id": self.id, "state": self.state, "since": self.since, "reason": self.reason,
                    "source": self.cmd.target.source, "marker": self.cmd.target.marker,
                    "heads": {h: dict(v) for h, v in self.heads.items()}}
        return {**head, **self.fusion.view(time.time() if head["state"] in ("acquiring", "tracking") else None)}


def _head_body(target: C.Track) -> dict:
    body = {"target": {"marker": target.marker} if target.source == "marker" else "external",
            "lost_after_s": target.lost_after_s}
    if target.hold_pixel is not None:
        body["hold_pixel"] = list(target.hold_pixel)
    return body


class FleetTogether:
    """The front's one several-heads track at a time."""

    def __init__(self, world: FleetWorld):
        self.world, self.directory = world, world.directory
        self.current: FleetTrack | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.directory.bus.listen(self._on_event)

    def start_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def now(self) -> FleetTrack:
        if self.current is None:
            raise NotFound("no several-heads track since the front started; POST /targets/track starts one")
        return self.current

    async def execute(self, command, who: str) -> tuple[int, dict]:
        """(status, body) of ``TrackTogether`` (202), ``StopTrackTogether`` (200) or ``TrackTogetherDetection``
        (202, or the head's host's refusal)."""
        if isinstance(command, C.StopTrackTogether):
            t = self.now()
            await self._end(t, "stopped", "stopped", None)
            return 200, t.view()
        if isinstance(command, C.TrackTogetherDetection):
            t = self.now()
            if not t.alive:
                raise NotFound(f"track {t.id} has ended ({t.state}); start a new one")
            if command.head not in t.heads:
                raise NotFound(f"head {command.head} is not one of track {t.id}'s heads ({', '.join(t.heads)})")
            d = command.detection
            body = {"action": "detection", "time": d.time,
                    **({"pixel": list(d.pixel)} if d.pixel is not None else {"box": list(d.box)})}
            status, reply = await self.directory.command(command.head, "track", body, who=who)
            if status >= 300:
                return status, reply if isinstance(reply, dict) else {"detail": str(reply), "error": "protocol"}
            return 202, t.view()
        return 202, await self._start(command, who)

    async def _start(self, cmd: C.TrackTogether, who: str) -> dict:
        heads = self.world.heads
        ids = [heads.check(h) for h in cmd.heads]
        cals = {h: targets._need_calibration(heads, h, "it can't place the target in the world") for h in ids}
        targets.one_world(cals)
        old = self.current
        if old is not None and old.alive:
            await self._end(old, "stopped", "replaced by a newer several-heads track", None)
        t = FleetTrack(cmd, {h: head_views.view_from_result(h, c.model, c.result, None, "detection")
                             for h, c in cals.items()}, who)
        self.current = t
        body = _head_body(cmd.target)
        answers = await asyncio.gather(*(self.directory.command(h, "track", body, who=who) for h in ids),
                                       return_exceptions=True)
        for h, a in zip(ids, answers):
            role, track, detail = "looks", None, None
            if isinstance(a, PanTiltError):
                detail = str(a)
            elif isinstance(a, BaseException):
                raise a
            elif a[0] < 300 and isinstance(a[1], dict):
                role, track = "sees", a[1].get("id")
            else:
                detail = str((a[1] or {}).get("detail") if isinstance(a[1], dict) else a[1])
            t.heads[h].update(role=role, track=track, detail=detail)
        seeing = [h for h in ids if t.heads[h]["role"] == "sees"]
        if len(seeing) < 2:
            await self._end(t, "stopped", "fewer than two heads can see it", None)
            why = "; ".join(f"{h}: {t.heads[h]['detail']}" for h in ids if t.heads[h]["role"] != "sees")
            raise NotFound(f"a target is triangulated from two heads' sightings, and only {len(seeing)} of "
                           f"{', '.join(ids)} could track it ({why})")
        t.task = asyncio.create_task(self._looks(t))
        return t.view()

    async def _end(self, t: FleetTrack, state: str, reason: str, ended_head: str | None) -> None:
        with t._lock:
            if not t.alive:
                return
            t.state, t.reason, t.since = state, reason, now_iso()
            stop = [h for h, v in t.heads.items() if v["role"] == "sees" and h != ended_head]
        if t.task is not None and t.task is not asyncio.current_task():
            t.task.cancel()
        await asyncio.gather(*(self.directory.command(h, "track", {"action": "stop"}, who=t.who) for h in stop),
                             return_exceptions=True)
        self.directory.bus.publish({"type": "track", "head": None, "track": t.id, "state": state, "reason": reason,
                                    "heads": list(t.heads)})

    async def _looks(self, t: FleetTrack) -> None:
        """Every head that doesn't see the target is pointed at the predicted point, while fixes come."""
        pending: dict[str, asyncio.Task] = {}
        while t.alive:
            await asyncio.sleep(LOOK_EVERY_S)
            if t.fixed_at is None or time.time() - t.fixed_at > COAST_S:
                continue
            X, V, _ = t.fusion.predicted(time.time() + LOOK_LEAD_S)
            for h, v in t.heads.items():
                if v["role"] != "looks" or (h in pending and not pending[h].done()):
                    continue
                pending[h] = asyncio.create_task(self._look(t, h, [float(x) for x in X]))

    async def _look(self, t: FleetTrack, head: str, world: list) -> None:
        try:
            status, _ = await self.directory.command(head, "point", {"world": world}, who=t.who,
                                                     timeout=LOOK_EXPIRY_S)
            if status < 300:
                t.heads[head]["looks"] += 1
        except PanTiltError as e:
            t.heads[head]["detail"] = str(e)

    # -- the hosts' events, from the network thread ------------------------------------------------
    def _on_event(self, ev: dict) -> None:
        t = self.current
        head = ev.get("head")
        if t is None or not t.alive or head not in t.heads:
            return
        kind = ev.get("type")
        if kind == "track_sighting" and ev.get("track") == t.heads[head]["track"]:
            try:
                pixel, steps = ev["pixel"], (float(ev["pan_steps"]), float(ev["tilt_steps"]))
                fixed = t.fusion.sighting(head, float(ev["time"]), pixel, steps)
            except (KeyError, TypeError, ValueError) as e:
                log.warning("a malformed sighting from %s: %s", head, e)
                return
            t.heads[head]["sightings"] += 1
            if fixed:
                t.fixed_at = time.time()
                with t._lock:
                    if t.state == "acquiring":
                        t.state, t.since = "tracking", now_iso()
        elif kind == "track" and ev.get("track") == t.heads[head]["track"] and ev.get("state") == "stopped":
            reason = str(ev.get("reason"))           # ("lost", its own hold and search, is not an end)
            if reason.startswith("lost") and sum(v["role"] == "sees" for v in t.heads.values()) > 2:
                t.heads[head].update(role="looks", detail=f"its own track ended: {reason}")   # others see it
                return
            self._soon(self._end(t, "stopped", f"{reason} (head {head})", head))
        elif kind == "move_aborted" and t.heads[head]["role"] == "looks" and ev.get("reason") != "superseded":
            self._soon(self._end(t, "stopped", f"halt (head {head})", None))

    def _soon(self, coro) -> None:
        if self.loop is None:
            coro.close()
            return
        asyncio.run_coroutine_threadsafe(coro, self.loop)

