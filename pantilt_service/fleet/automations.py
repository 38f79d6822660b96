"""The fleet front's several-heads commands over MQTT, for automations: ``/targets/*`` without HTTP.

``<prefix>/_fleet/targets/cmd/<verb>``, verb ``triangulate``, ``ray``, ``look`` or ``track`` (with
``"action": "stop"`` or ``"detection"`` as on a host), takes the REST body of ``POST /targets/<verb>`` plus ``request_id`` and ``expires_at`` (or an MQTT 5 expiry interval),
and is answered ``{"request_id", "status", "body"}`` on ``<prefix>/_fleet/targets/reply`` and on the
message's response topic when that is in the front's reply area ``<prefix>/_reply/_fleet/...``
(which the broker's ACL lets only the front's account write). The rules are a host's MQTT door's
(:mod:`pantilt_service.mqtt.wire`): a retained command is never run (it is refused, and cleared, as a
host clears one, so the broker doesn't hand it to every client that subscribes), an expired one is
refused (the core's ``check_expiry``), and a request_id is done once, claimed in the front's own
database (``Store.claim_once``, the core's once-only rule) so a restarted front still refuses a repeat;
only operator accounts may publish the topic at all (the ACL's ``<prefix>/+/+/cmd/#``). The work is
:class:`.world.FleetWorld`'s, on the front's event loop.
"""

from __future__ import annotations

import asyncio
import logging
import time

from paho.mqtt.packettypes import PacketTypes

from ..target_schemas import LookIn, RayIn, TriangulateIn
from ..core import commands as C
from ..core.errors import Duplicate, PanTiltError
from ..core.targets import check_expiry
from ..mqtt import wire
from ..mqtt.client import props
from .world import FleetWorld

log = logging.getLogger("pantilt.fleet")

AREA = "_fleet"               # never a site: a site's name starts with a letter or digit
REMEMBER_S = 600.0            # a request_id is refused again for this long, through restarts
SCOPE = "fleet:targets"       # the front's claims of request ids, in its store's once-only keys


def target_command(verb: str, body: dict, rid=None):
    if verb == "track":
        return wire.together_command(verb, body, rid)
    model = {"triangulate": TriangulateIn, "ray": RayIn, "look": LookIn}.get(verb)
    if model is not None:
        return wire.validated(model, body, rid).command()
    raise wire.Refused("unknown_verb", f"no command {verb!r} here; the verbs are triangulate, ray, look and track",
                       rid)


class TargetsDoor:
    """``store``: the front's :class:`~pantilt_service.store.Store`, where request ids are claimed."""

    def __init__(self, world: FleetWorld, store, together):
        self.world = world
        self.store = store
        self.together = together
        self.topics = world.directory.topics
        self.link = world.directory.link
        self.loop: asyncio.AbstractEventLoop | None = None
        base = f"{self.topics.prefix}/{AREA}/targets"
        self.reply_topic, self.reply_area = f"{base}/reply", f"{self.topics.prefix}/_reply/{AREA}/"
        self.link.subscribe(f"{base}/cmd/+", self._on_command, qos=1, no_local=True, retain_as_published=True)

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    # -- network thread ----------------------------------------------------------------------
    def _on_command(self, msg) -> None:
        received = time.time()
        verb = msg.topic.rsplit("/", 1)[-1]
        p = msg.properties
        correlation = getattr(p, "CorrelationData", None)
        response = getattr(p, "ResponseTopic", None)
        answer = response if response and response.startswith(self.reply_area) and \
            len(response) > len(self.reply_area) and not any(c in response for c in "+#\0") else None
        rid = wire.request_id_of(bytes(msg.payload), correlation)

        def reply(status, body):
            payload = wire.reply(rid, status, body)
            self.link.publish(self.reply_topic, payload, qos=1)
            if answer:
                self.link.publish(answer, payload, qos=1, properties=props(PacketTypes.PUBLISH,
                                                                           CorrelationData=correlation))

        if msg.retain:
            if msg.payload:      # cleared, or the broker hands it to every client that subscribes, for ever
                reply(*wire.refusal("refused", "a retained command is never executed; publish commands without "
                                               "the retain flag"))
                log.warning("clearing a retained command on %s: commands are never retained", msg.topic)
                self.link.publish(msg.topic, b"", qos=1, retain=True)
            return
        if response and answer is None:
            return reply(*wire.refusal("validation", f"the response topic must be under {self.reply_area}; the "
                                                     "command was not executed"))
        try:
            parsed = wire.parse(verb, bytes(msg.payload), correlation=correlation, received_at=received,
                                expiry_interval=getattr(p, "MessageExpiryInterval", None), build=target_command)
            check_expiry(parsed.meta)
        except wire.Refused as e:
            return reply(wire.status_of(e.kind), e.body)
        except PanTiltError as e:
            return reply(*wire.error_body(e))
        if self.loop is None:
            return reply(*wire.refusal("unavailable", "the fleet front is starting: not executed"))
        rid = parsed.request_id
        who = next((v[:64] for k, v in getattr(p, "UserProperty", None) or () if k == "who" and v.isprintable()),
                   "mqtt")
        future = asyncio.run_coroutine_threadsafe(self._run(parsed.command, who, rid), self.loop)
        future.add_done_callback(lambda f: reply(*f.result()))

    def _claim(self, rid: str | None) -> None:
        """A request_id is done once within REMEMBER_S: claimed (a committed write) before anything is done."""
        if rid is None:
            return
        now = time.time()
        if not self.store.claim_once(SCOPE, rid, now + REMEMBER_S, now=now):
            raise Duplicate(f"request_id {rid!r} was already taken: not executed again")

    async def _run(self, command, who: str, rid: str | None) -> tuple[int, dict]:
        try:
            await asyncio.get_running_loop().run_in_executor(None, self._claim, rid)   # the disk, off the loop
            if isinstance(command, (C.TrackTogether, C.StopTrackTogether, C.TrackTogetherDetection)):
                return await self.together.execute(command, f"mqtt:{who}")
            if isinstance(command, C.Look):
                return 202, (await self.world.look(command, f"mqtt:{who}")).as_dict()
            if isinstance(command, C.Ray):
                return 200, (await self.world.ray(command)).as_dict()
            return 200, (await self.world.triangulate(command)).as_dict()
        except Exception as e:   # PanTiltError a refusal, anything else a bug: either way the caller hears
            if not isinstance(e, PanTiltError):
                log.exception("MQTT %s at the fleet front", type(command).__name__)
            return wire.error_body(e)
