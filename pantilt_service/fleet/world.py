"""The world across hosts: the fleet front's heads as :class:`pantilt_service.core.targets.Heads`.

Every host publishes each head's active calibration with the world frame it is in (retained,
``<prefix>/<site>/<head>/calibration``) beside its state; the front holds them and runs the core's
own triangulation and ray code on them (:mod:`pantilt_service.core.targets`), so an answer here is
the one the heads' host would give if it had them all. ``look`` is each head's own ``point``,
forwarded to its host and checked there (limits, leases, expiry, newest-move-wins, the audit);
the core compares the heads' world frames first and refuses heads of different worlds.
"""

from __future__ import annotations

import threading

from ..core import commands as C
from ..core import targets
from ..core.errors import ProtocolError
from ..core.outcomes import HeadLook, LookOutcome, RayOutcome, TriangulationOutcome
from .directory import FleetDirectory


class Forwarded:
    """A host's answer to one head's command, as its body."""

    def __init__(self, body: dict):
        self.body = body

    def as_dict(self) -> dict:
        return dict(self.body)


class FleetHeads:
    """The heads on the broker, from their retained state and calibration; models made once per calibration."""

    def __init__(self, directory: FleetDirectory):
        self.directory = directory
        self._models: dict[str, tuple[str, object]] = {}   # fleet id -> (calibration id, HeadModel)
        self._lock = threading.Lock()

    def check(self, head: str) -> str:
        self.directory.split(head)
        return head

    def calibrated(self, head: str) -> targets.Calibrated | None:
        cal = self.directory.calibration(head)
        if cal is None:
            return None
        with self._lock:
            cached = self._models.get(head)
        if cached is None or cached[0] != cal["id"]:
            from calibration.result import model_from_result
            try:
                cached = (cal["id"], model_from_result(cal["result"]))
            except (KeyError, TypeError, ValueError, IndexError) as e:
                raise ProtocolError(f"head {head}'s published calibration {cal['id']} can't be read here "
                                    f"({type(e).__name__}: {e}); are its host and this front of different "
                                    "versions?") from None
            with self._lock:
                self._models[head] = cached
        return targets.Calibrated(cal["id"], cal["result"], cached[1], cal["world"])

    def position(self, head: str) -> targets.Position:
        v = self.directory.view(head)   # not connected while its site is offline: a stale position is no position
        pan, tilt = v.get("pan") or {}, v.get("tilt") or {}
        return targets.Position(bool(v.get("connected")), pan.get("steps"), tilt.get("steps"),
                                v.get("position_source"), bool(v.get("moving")))


class FleetWorld:
    """Triangulate, ray and look over heads ``<site>:<head>`` on any host."""

    def __init__(self, directory: FleetDirectory):
        self.directory = directory
        self.heads = FleetHeads(directory)

    async def triangulate(self, cmd: C.Triangulate) -> TriangulationOutcome:
        return await targets.triangulate(self.heads, cmd)

    async def ray(self, cmd: C.Ray) -> RayOutcome:
        return await targets.ray(self.heads, cmd)

    async def look(self, cmd: C.Look, who: str | None = None) -> LookOutcome:
        async def point(head: str, p: C.Point):
            status, body = await self.directory.command(head, "point", {"world": list(p.world), "move": p.move},
                                                        who=who)
            if status < 300 and isinstance(body, dict):
                return Forwarded(body)
            body = body if isinstance(body, dict) else {}
            return HeadLook(head, None, str(body.get("error") or "refused"),
                            str(body.get("detail") or f"site answered {status}"))
        return await targets.look(self.heads, cmd, point)
