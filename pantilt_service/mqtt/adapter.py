"""The MQTT door of one ``pantilt serve``: its heads on the broker as site ``[mqtt].site``.

Publishes the service's availability (retained, ``offline`` as the last will), each head's state
(retained, as GET /heads/{id}; on change, and all of it again after every reconnect), presets
(retained), its active calibration with the world frame it is in (``[mqtt] world``; retained,
before a state naming it), events, and takes commands on ``.../cmd/<verb>``, answering each on
``.../reply`` (and on an MQTT 5 response topic when the message names one). Site-level admin commands
(a registration run) come on ``<prefix>/_admin/<site>/<verb>`` (:mod:`.admin`), which the broker's ACL
lets only the fleet account publish.

Threads, so that nothing slow stands in front of a halt:
- paho's network thread only sorts messages: an oversized, retained or wrongly addressed command is
  answered there and never queued; a halt goes straight to ``Control.halt_now`` there and is
  answered at once; every other command goes to its head's lane;
- one lane (a thread and a queue) per head, and one for the site's admin commands, executes that head's commands in order through
  ``Control.execute_sync``; a halt also voids what its lane still holds (answered ``superseded``),
  so a move sent before the halt can't start after it;
- one publisher thread turns bus events into event and state messages (reading a head's state
  touches the database: never in a head's worker thread or the network thread).

Losing the broker stops none of this locally: REST and the heads carry on, paho reconnects, and
the state is republished. The rules (roles, leases, limits, expiry, duplicates) are the core's.

A retained command is never executed, a halt neither: the broker would hand it to every new
subscription, so it would run again on every reconnect and every restart. It is answered
(``refused``) and, the service's account being allowed to write its own site, cleared. The
subscription keeps the retain flag of live messages too (MQTT 5 retain-as-published), and leaves
out the service's own publications, its clearing among them.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time

from ..auth import Principal
from ..config import MqttConfig
from ..core.errors import PanTiltError
from . import admin, wire
from .client import MqttLink, props
from .identity import site_client_id
from .topics import Topics

log = logging.getLogger("pantilt.mqtt")

LANE_DEPTH = 64            # commands waiting per head before new ones are refused (busy)
FULL_REFRESH_S = 1.0       # every head's state compared this often (changes no event announces)
PRESETS_REFRESH_S = 5.0
COMMAND_TIMEOUT_S = 10.0


def _jsonb(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), default=str).encode()


TARGETS = "_targets"     # never a head (a head's id starts with a letter or digit)


class _Lane:
    """One head's commands, in order, on a thread of their own."""

    def __init__(self, adapter: "MqttAdapter", head: str, execute=None):
        self.adapter, self.head = adapter, head
        self.execute = execute or adapter._execute
        self.q: queue.Queue = queue.Queue(LANE_DEPTH)
        self.thread = threading.Thread(target=self._run, name=f"mqtt-lane-{head}", daemon=True)

    def put(self, item: dict) -> bool:
        try:
            self.q.put_nowait(item)
            return True
        except queue.Full:
            return False

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            try:
                self.execute(self, item)
            except Exception:
                log.exception("MQTT command on %s failed", self.head)


class MqttAdapter:
    def __init__(self, cfg: MqttConfig, control, *, client_id: str | None = None):
        self.cfg, self.control = cfg, control
        self.site = cfg.site
        self.topics = Topics(cfg.topic_prefix)
        self.who = Principal("operator", f"mqtt:{cfg.site}")
        client_id = client_id or site_client_id(cfg.site, getattr(control.service.store, "path", None))
        self.link = MqttLink(cfg.url, client_id=client_id, username=cfg.username,
                             password=cfg.password, keepalive=cfg.keepalive_s, ca_file=cfg.ca_file,
                             will=(self.topics.availability(cfg.site), "offline"), max_packet_size=wire.MAX_PACKET)
        self.heads = list(control.head_ids())
        self._lanes = {h: _Lane(self, h) for h in self.heads}
        # several heads' commands (``<site>/_targets/cmd/track``), in order on a lane of their own
        self._lanes[TARGETS] = _Lane(self, TARGETS)
        self._admin_lane = _Lane(self, admin.AREA, self._execute_admin)
        self._pub: queue.Queue = queue.Queue()
        self._states: dict[str, bytes] = {}
        self._presets: dict[str, bytes] = {}
        self._calibrations: dict[str, str | None] = {}   # head -> the calibration id published
        self._running = False
        self._publisher = threading.Thread(target=self._publish_loop, name="mqtt-publisher", daemon=True)
        self.discovery = None
        if cfg.discovery_prefix:
            from .discovery import Discovery
            self.discovery = Discovery(cfg.discovery_prefix, self.topics, self.site)
        self.link.subscribe(self.topics.site_commands(self.site), self._on_command, qos=1, no_local=True,
                            retain_as_published=True)
        # retained state of heads this site no longer has (renamed, removed): cleared, or the fleet shows ghosts
        self.link.subscribe(f"{self.topics.prefix}/{self.site}/+/state", self._on_own_retained, qos=1, no_local=True)
        self.link.subscribe(self.topics.admin_commands(self.site), self._on_admin, qos=1, no_local=True,
                            retain_as_published=True)
        if self.discovery is not None:
            self.link.subscribe(f"{cfg.discovery_prefix}/status", self._on_ha_status, qos=1)
        self.link.on_connect(self._on_connect)
        control.listen(self._on_event)

    # -- life --------------------------------------------------------------------------------
    def start(self) -> "MqttAdapter":
        self._running = True
        for lane in self._all_lanes():
            lane.thread.start()
        self._publisher.start()
        self.link.start()
        return self

    def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        self._pub.put(None)
        for lane in self._all_lanes():   # what still waits is answered, not done (nor left to block us)
            while True:
                try:
                    item = lane.q.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    self._reply(item, wire.request_id_of(item["payload"], item["correlation"]), *self._stopping())
            lane.q.put_nowait(None)
        self._publisher.join(5)
        for lane in self._all_lanes():
            lane.thread.join(COMMAND_TIMEOUT_S)
        self.link.stop(last=[(self.topics.availability(self.site), "offline", True)])

    def _stopping(self):
        return wire.refusal("unavailable", f"site {self.site} is stopping: the command was not executed")

    def _all_lanes(self) -> list[_Lane]:
        return [*self._lanes.values(), self._admin_lane]

    # -- network thread ----------------------------------------------------------------------
    def _on_connect(self, session_present: bool) -> None:
        self.link.publish(self.topics.availability(self.site), "online", qos=1, retain=True)
        self._pub.put(("all",))

    def _on_own_retained(self, msg) -> None:
        where = self.topics.parse(msg.topic)
        if msg.retain and msg.payload and where is not None and where[1] not in self._lanes:
            log.info("clearing the retained state of %s/%s: no such head here now", self.site, where[1])
            for topic in (self.topics.state(self.site, where[1]), self.topics.presets(self.site, where[1]),
                          self.topics.calibration(self.site, where[1])):
                self.link.publish(topic, b"", qos=1, retain=True)

    def _on_ha_status(self, msg) -> None:
        if msg.payload.strip() == b"online":
            self._pub.put(("discovery",))

    def _on_command(self, msg) -> None:
        where = self.topics.parse(msg.topic)
        if where is None or where[2] != "cmd" or where[0] != self.site:
            return
        head, verb = where[1], where[3]
        item = self._taken(msg, head, verb, self._who(msg.properties))
        if item is None:
            return
        lane = self._lanes.get(head)
        rid = wire.request_id_of(item["payload"], item["correlation"])
        if lane is None:
            return self._reply(item, rid, *wire.refusal("not_found", f"no head {head!r} at site {self.site} (heads: "
                                                                     f"{', '.join(self.heads) or 'none'})"))
        # a halt after this arrival voids it while it waits in the lane: the core's rule (Meta.halt_count)
        item["halt_count"] = None if head == TARGETS else self.control.halt_count(head)
        if verb == "halt" and head != TARGETS:   # also while stopping: a halt always halts
            return self._halt(lane, item)
        if not self._running:
            return self._reply(item, rid, *self._stopping())
        if not lane.put(item):
            self._reply(item, rid, *wire.refusal("busy", f"head {head}: {LANE_DEPTH} commands are already waiting; "
                                                         "this one was not taken"))

    def _taken(self, msg, head: str, verb: str, who: Principal) -> dict | None:
        """A command message as a lane's item; None when it was answered here (oversized, retained, a bad
        response topic) and is not to be executed."""
        received = time.time()
        p = msg.properties
        item = {"head": head, "verb": verb, "payload": msg.payload, "received": received,
                "correlation": getattr(p, "CorrelationData", None), "response": getattr(p, "ResponseTopic", None),
                "expiry": getattr(p, "MessageExpiryInterval", None), "who": who}
        response = item["response"]
        if response is not None and not self._answerable(response):
            item["response"] = None   # never published into: it could be a state, availability or HA topic
        # measured before anything is copied, parsed or queued: an oversized payload never waits in a lane
        if len(item["payload"]) > wire.MAX_PAYLOAD:
            item["payload"] = b""
            self._refuse_at_door(item, "too_large", f"a command payload is at most {wire.MAX_PAYLOAD} bytes, "
                                                    f"not {len(msg.payload)}; it was not executed")
            return None
        item["payload"] = bytes(item["payload"])
        if msg.retain:
            if not msg.payload:   # someone clearing a retained command: nothing to answer
                return None
            log.warning("clearing a retained command on %s: commands are never retained", msg.topic)
            self.link.publish(msg.topic, b"", qos=1, retain=True)
            self._refuse_at_door(item, "refused", "a retained command is never executed (it would run again "
                                                  "on every reconnect and restart); publish commands without "
                                                  "the retain flag")
            return None
        if response is not None and item["response"] is None:
            self._refuse_at_door(item, "validation", f"the response topic must be under "
                                                     f"{self.topics.reply_area(self.site)} (this site's reply "
                                                     "area); the command was not executed")
            return None
        return item

    def _on_admin(self, msg) -> None:
        """A site-level admin command (:mod:`.admin`): only the fleet account can publish it (the ACL)."""
        verb = msg.topic.rsplit("/", 1)[-1]
        item = self._taken(msg, admin.AREA, verb, admin.principal(self._who(msg.properties, None)))
        if item is None:
            return
        if not self._running:
            return self._reply(item, wire.request_id_of(item["payload"], item["correlation"]), *self._stopping())
        if not self._admin_lane.put(item):
            self._reply(item, wire.request_id_of(item["payload"], item["correlation"]),
                        *wire.refusal("busy", f"site {self.site}: {LANE_DEPTH} admin commands are already waiting; "
                                              "this one was not taken"))

    def _answerable(self, response_topic: str) -> bool:
        area = self.topics.reply_area(self.site)
        return response_topic.startswith(area) and len(response_topic) > len(area) \
            and not any(c in response_topic for c in "+#\0")

    def _refuse_at_door(self, item: dict, kind: str, detail: str) -> None:
        self._reply(item, wire.request_id_of(item["payload"], item["correlation"]), wire.status_of(kind),
                    {"detail": detail, "error": kind})

    def _who(self, p, default: Principal | None = ...) -> Principal | None:
        """The operator account's word for who is behind it (the fleet passes its caller's name), for the audit."""
        for k, v in getattr(p, "UserProperty", None) or ():
            if k == "who" and v.isprintable():
                return Principal("operator", f"mqtt:{v[:64]}")
        return self.who if default is ... else default

    def _halt(self, lane: _Lane, item: dict) -> None:
        """Halt in the network thread: before anything queued, and voiding it."""
        try:
            parsed = wire.parse("halt", item["payload"], correlation=item["correlation"])
            rid, meta = parsed.request_id, parsed.meta
        except wire.Refused as e:   # a halt halts whatever else its payload holds
            from ..core.commands import Meta
            rid, meta = e.request_id, Meta(origin="mqtt")
        try:
            out = self.control.halt_now(lane.head, item["who"], "mqtt halt", meta)
            self._reply(item, rid, 200, out.as_dict())
        except PanTiltError as e:
            self._reply(item, rid, *wire.error_body(e))

    # -- lanes -------------------------------------------------------------------------------
    def _execute(self, lane: _Lane, item: dict) -> None:
        several = lane.head == TARGETS
        try:
            parsed = wire.parse(item["verb"], item["payload"], correlation=item["correlation"],
                                expiry_interval=item["expiry"], received_at=item["received"],
                                build=wire.together_command if several else None)
        except wire.Refused as e:
            return self._reply(item, e.request_id, wire.status_of(e.kind), e.body)
        meta = dataclasses.replace(parsed.meta, halt_count=item["halt_count"])
        try:
            out = self.control.execute_sync(None if several else lane.head, parsed.command, item["who"], meta,
                                            timeout=COMMAND_TIMEOUT_S)
        except PanTiltError as e:
            return self._reply(item, parsed.request_id, *wire.error_body(e))
        except Exception as e:   # a bug: the caller hears of it, the lane goes on
            log.exception("MQTT %s on %s", item["verb"], lane.head)
            return self._reply(item, parsed.request_id, *wire.error_body(e))
        if item["verb"] == "preset":   # the list first: a client re-reading it on the reply sees the change
            self._publish_presets(lane.head, False)
        self._reply(item, parsed.request_id, wire.ok_status(parsed.command), out.as_dict())

    def _execute_admin(self, lane: _Lane, item: dict) -> None:
        """A site-level command: one core call, as REST's route makes it (``Control.execute(None, ...)``)."""
        try:
            parsed = wire.parse(item["verb"], item["payload"], correlation=item["correlation"],
                                expiry_interval=item["expiry"], received_at=item["received"],
                                build=admin.command_for)
        except wire.Refused as e:
            return self._reply(item, e.request_id, wire.status_of(e.kind), e.body)
        try:
            out = self.control.execute_sync(None, parsed.command, item["who"], parsed.meta, timeout=COMMAND_TIMEOUT_S)
        except Exception as e:   # a refusal, or a bug: the caller hears of it as REST's caller would
            if not isinstance(e, PanTiltError):
                log.exception("MQTT admin %s", item["verb"])
            return self._reply(item, parsed.request_id, *wire.error_body(e))
        self._reply(item, parsed.request_id, 202, out.as_dict())

    def _reply(self, item: dict, rid, status: int, body) -> None:
        payload = wire.reply(rid, status, body)
        self.link.publish(self.topics.reply(self.site, item["head"]), payload, qos=1)
        if item.get("response"):
            from paho.mqtt.packettypes import PacketTypes
            pr = props(PacketTypes.PUBLISH, CorrelationData=item.get("correlation"))
            self.link.publish(item["response"], payload, qos=1, properties=pr)

    # -- state and events --------------------------------------------------------------------
    def _on_event(self, ev: dict) -> None:
        """From whatever thread published it (a head's worker): only queue it."""
        if self._running and ev.get("head") in self._lanes:
            self._pub.put(("event", ev))

    def _publish_loop(self) -> None:
        next_full = next_presets = 0.0
        while True:
            try:
                items = [self._pub.get(timeout=0.25)]
            except queue.Empty:
                items = []
            while True:
                try:
                    items.append(self._pub.get_nowait())
                except queue.Empty:
                    break
            if None in items:
                return
            dirty, presets, force, discovery = set(), set(), False, False
            for it in items:
                if it[0] == "event":
                    ev = it[1]
                    if self.link.connected:
                        self.link.publish(self.topics.events(self.site, ev["head"]), _jsonb(ev), qos=0)
                    dirty.add(ev["head"])
                elif it[0] == "all":
                    force = True
                elif it[0] == "presets":
                    presets.add(it[1])
                elif it[0] == "discovery":
                    discovery = True
            now = time.monotonic()
            if force or now >= next_full:
                dirty, next_full = set(self.heads), now + FULL_REFRESH_S
            if force or now >= next_presets:
                presets, next_presets = set(self.heads), now + PRESETS_REFRESH_S
            for h in dirty:
                self._publish_state(h, force)
            for h in presets:
                self._publish_presets(h, force or discovery)
            if discovery and not force:
                for h in self.heads:
                    self._publish_discovery(h)

    def _publish_state(self, head: str, force: bool) -> None:
        if not self.link.connected:
            return
        try:
            view = self.control.head_view(head)
        except Exception:
            log.exception("state of %s", head)
            return
        key = _jsonb({k: v for k, v in view.items() if k != "time"})
        if force or self._states.get(head) != key:
            # the calibration first: a front reading the state's calibration id already holds that calibration
            self._publish_calibration(head, view.get("calibration"), force)
            self.link.publish(self.topics.state(self.site, head), _jsonb(view), qos=1, retain=True)
            self._states[head] = key
            if self.discovery is not None and force:
                self._publish_discovery(head)

    def _publish_calibration(self, head: str, cid: str | None, force: bool) -> None:
        """The active calibration and its world frame, retained, for the fleet front's triangulations."""
        if not force and self._calibrations.get(head, "?") == cid:
            return
        try:
            row = self.control.service.active_calibration(head)
        except Exception:
            log.exception("calibration of %s", head)
            return
        data = b"" if row is None else _jsonb({"id": row["id"], "world": self.cfg.world_frame, "result": row["result"]})
        if len(data) > wire.MAX_PACKET - 1024:
            log.warning("the calibration of %s is %d bytes, over what the broker takes: not published", head, len(data))
        else:
            self.link.publish(self.topics.calibration(self.site, head), data, qos=1, retain=True)
        # remembered either way: a calibration too large to publish is not read, encoded and warned of again
        # at every state change of a moving head
        self._calibrations[head] = None if row is None else row["id"]

    def _publish_presets(self, head: str, force: bool) -> None:
        if not self.link.connected:
            return
        try:
            presets = [p.as_dict() for p in self.control.presets(head)]
        except Exception:
            log.exception("presets of %s", head)
            return
        data = _jsonb(presets)
        if force or self._presets.get(head) != data:
            self.link.publish(self.topics.presets(self.site, head), data, qos=1, retain=True)
            changed = self._presets.get(head) != data
            self._presets[head] = data
            if self.discovery is not None and changed:
                self._publish_discovery(head)

    def _publish_discovery(self, head: str) -> None:
        try:
            view = self.control.head_view(head)
            presets = [p.name for p in self.control.presets(head)]
        except Exception:
            log.exception("discovery of %s", head)
            return
        for topic, payload in self.discovery.messages(head, view, presets):
            self.link.publish(topic, payload, qos=1, retain=True)


def attach(app, cfg: MqttConfig, **kw) -> MqttAdapter:
    """Run an adapter with ``app``: started after the service's heads, stopped (``offline``) before them."""
    import contextlib
    adapter = MqttAdapter(cfg, app.state.control, **kw)
    inner = app.router.lifespan_context

    @contextlib.asynccontextmanager
    async def lifespan(a):
        async with inner(a) as state:
            adapter.start()
            try:
                yield state
            finally:
                import asyncio
                await asyncio.get_running_loop().run_in_executor(None, adapter.stop)
    app.router.lifespan_context = lifespan
    app.state.mqtt = adapter
    return adapter
