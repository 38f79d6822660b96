"""The fleet's view of the broker: every head's retained state, its site's availability, replies.

A head is known by ``<site>:<head>``. Its view is the retained state (GET /heads/{id} on its
host) with ``id`` the fleet id and ``site``, ``head``, ``available`` beside it; while its site is
offline (the service's last will) or unreachable (a bridged site whose uplink is down: its bridge's
notification, ``<prefix>/<site>/bridge``, says ``0``) ``connected`` is false: nobody is there to say
otherwise, and commands to it are refused unsent.

Commands go out at QoS 1 with a fresh request_id, an MQTT 5 message expiry interval (the broker
drops a command that waited too long; the host counts what is left from its arrival: no clock is
shared between hosts, so a host whose clock runs ahead still takes them; no ``expires_at``),
correlation data, and a response topic in the asked site's reply area
(``<prefix>/_reply/<site>/<this fleet>``), which the broker's ACL lets only that site's account
publish into. A reply counts only from there, for the site asked, with the request's correlation
data and request_id: another site's account can't answer for it. A reply whose status is not an
HTTP status is a ``ProtocolError`` (502), not a crash of the request.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import uuid

from paho.mqtt.packettypes import PacketTypes

from ..core.errors import CommandTimeout, NotFound, ProtocolError, UnavailableError
from ..core.events import EventBus
from ..mqtt.client import MqttLink, props
from ..mqtt.topics import Topics

log = logging.getLogger("pantilt.fleet")

COMMAND_TIMEOUT_S = 10.0


class FleetDirectory:
    def __init__(self, url: str, *, topic_prefix: str = "pantilt", username: str | None = None,
                 password: str | None = None, ca_file: str | None = None, client_id: str | None = None):
        self.topics = Topics(topic_prefix)
        self.link = MqttLink(url, client_id=client_id or f"pantilt-fleet-{uuid.uuid4().hex[:8]}",
                             username=username, password=password, ca_file=ca_file, keepalive=15)
        self.requester = self.link.client_id   # one topic level: this fleet's part of each site's reply area
        self.bus = EventBus()
        self._lock = threading.Lock()
        self._states: dict[str, dict] = {}          # fleet id -> retained state
        self._presets: dict[str, list] = {}
        self._calibrations: dict[str, dict] = {}    # fleet id -> {"id", "world", "result"} as published
        self._sites: dict[str, str] = {}            # site -> online / offline, as its service says
        self._uplinks: dict[str, str] = {}          # site -> "1" / "0": its bridge's notification, if bridged
        self._pending: dict[str, tuple[asyncio.AbstractEventLoop, asyncio.Future, str]] = {}   # rid -> .., site
        self.link.subscribe(self.topics.all_availability(), self._on_availability)
        self.link.subscribe(self.topics.all_bridges(), self._on_bridge)
        self.link.subscribe(self.topics.all_states(), self._on_state)
        self.link.subscribe(self.topics.all_presets(), self._on_presets)
        self.link.subscribe(self.topics.all_calibrations(), self._on_calibration)
        self.link.subscribe(self.topics.all_events(), self._on_event, qos=0)
        self.link.subscribe(self.topics.responses_for(self.requester), self._on_reply)

    def start(self) -> "FleetDirectory":
        self.link.start()
        return self

    def stop(self) -> None:
        self.link.stop()

    # -- reading -----------------------------------------------------------------------------
    @staticmethod
    def fleet_id(site: str, head: str) -> str:
        return f"{site}:{head}"

    def split(self, fid: str) -> tuple[str, str]:
        with self._lock:
            known = fid in self._states
        if not known or ":" not in fid:
            raise NotFound(f"no head {fid!r} on the broker (ids are <site>:<head>; known: "
                           f"{', '.join(self.ids()[:20]) or 'none yet'})")
        site, head = fid.split(":", 1)
        return site, head

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._states)

    def view(self, fid: str) -> dict:
        self.split(fid)
        with self._lock:
            state, avail = dict(self._states[fid]), self._site_state(fid.split(":", 1)[0])
            world = self._world(fid)
        return self._view(fid, state, avail, world)

    def views(self) -> list[dict]:
        with self._lock:
            items = [(fid, dict(s), self._site_state(fid.split(":", 1)[0]), self._world(fid))
                     for fid, s in sorted(self._states.items())]
        return [self._view(*it) for it in items]

    def _world(self, fid: str) -> str | None:
        """(under the lock) The world frame of the head's published calibration: heads of one frame share a world."""
        cal = self._calibrations.get(fid)
        return None if cal is None else cal["world"]

    @staticmethod
    def _view(fid: str, state: dict, availability: str | None, world: str | None) -> dict:
        site, head = fid.split(":", 1)
        available = availability == "online"
        state.update(id=fid, site=site, head=head, available=available, availability=availability or "unknown",
                     world=world)
        if not available:
            state["connected"] = False   # a retained state from a host that has gone: nobody vouches for it
        return state

    def presets(self, fid: str) -> list:
        self.split(fid)
        with self._lock:
            return list(self._presets.get(fid, []))

    def calibration(self, fid: str) -> dict | None:
        """The head's active calibration as its host published it ({"id", "world", "result"}), None without."""
        self.split(fid)
        with self._lock:
            return self._calibrations.get(fid)

    def sites(self) -> dict[str, str]:
        """Every site's availability here: online, offline (its service stopped or died: its last will), or
        unreachable (its uplink to this broker is down: its bridge's last will; the site itself may be fine)."""
        with self._lock:
            return {site: self._site_state(site) or "unknown" for site in self._sites.keys() | self._uplinks.keys()}

    def _site_state(self, site: str) -> str | None:
        """(under the lock) An uplink that is down hides what the site's retained availability last said."""
        if self._uplinks.get(site) == "0":
            return "unreachable"
        return self._sites.get(site)

    # -- commands ----------------------------------------------------------------------------
    async def command(self, fid: str, verb: str, body: dict | None, *, who: str | None = None,
                      timeout: float = COMMAND_TIMEOUT_S) -> tuple[int, object]:
        """Send ``verb`` with REST body ``body`` to head ``fid``; its reply's (status, body)."""
        site, head = self.split(fid)
        return await self._request(site, self.topics.cmd(site, head, verb), fid, verb, body, who, timeout)

    async def admin_command(self, site: str, verb: str, body: dict | None, *, who: str | None = None,
                            timeout: float = COMMAND_TIMEOUT_S) -> tuple[int, object]:
        """Send site ``site`` the admin command ``verb`` (:mod:`pantilt_service.mqtt.admin`); its reply's
        (status, body). Only this front's account may publish it (the broker's ACL)."""
        if site not in self.sites():
            raise NotFound(f"no site {site!r} on the broker (known: {', '.join(sorted(self.sites())) or 'none yet'})")
        return await self._request(site, self.topics.admin_command(site, verb), f"site {site}", verb, body,
                                   who, timeout)

    async def _request(self, site: str, topic: str, fid: str, verb: str, body: dict | None, who: str | None,
                       timeout: float) -> tuple[int, object]:
        if not self.link.connected:
            raise UnavailableError(f"the fleet is not connected to the broker {self.link.address} "
                                   f"({self.link.last_error or 'connecting'}); nothing was sent")
        availability = self.sites().get(site)
        if availability == "offline":
            raise UnavailableError(f"site {site} is offline (its service's last will, or it stopped): nothing was "
                                   f"sent to {fid}")
        if availability == "unreachable":
            raise UnavailableError(f"site {site} is unreachable: its uplink to this broker is down (its bridge's "
                                   f"last will), so nothing was sent to {fid}; its heads are still under local "
                                   "control there")
        rid = uuid.uuid4().hex
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        with self._lock:
            self._pending[rid] = (loop, fut, site)
        payload = dict(body or {}, request_id=rid)
        user = [("who", who[:64])] if who else None
        pr = props(PacketTypes.PUBLISH, ResponseTopic=self.topics.response_topic(site, self.requester),
                   CorrelationData=rid.encode(), MessageExpiryInterval=max(1, int(timeout)), UserProperty=user)
        try:
            self.link.publish(topic, json.dumps(payload), qos=1, properties=pr)
            reply = await asyncio.wait_for(fut, timeout + 0.5)
        except asyncio.TimeoutError:
            raise CommandTimeout(f"no reply from {fid} within {timeout:.0f} s (is site {site} online? it is "
                                 f"{self.sites().get(site, 'unknown')}); the command expires unexecuted") from None
        finally:
            with self._lock:
                self._pending.pop(rid, None)
        status = reply.get("status")
        if isinstance(status, bool) or not isinstance(status, int) or not 100 <= status <= 599:
            raise ProtocolError(f"site {site} answered {verb} on {fid} with a malformed reply: its status "
                                f"{str(status)[:40]!r} is not an HTTP status; the command may have been executed")
        return status, reply.get("body")

    # -- network thread ----------------------------------------------------------------------
    def _on_reply(self, msg) -> None:
        """A reply counts only from the site asked: its reply area, its correlation data, its request_id."""
        site = self.topics.responder(msg.topic)
        correlation = getattr(msg.properties, "CorrelationData", None)
        try:
            rid = correlation.decode() if correlation else None
            reply = json.loads(msg.payload)
        except ValueError:   # UnicodeDecodeError too
            log.warning("a reply on %s that is not ours or not JSON: dropped", msg.topic)
            return
        with self._lock:
            waiting = self._pending.get(rid) if rid is not None else None
        if waiting is None:
            return
        loop, fut, asked = waiting
        if site != asked or not isinstance(reply, dict) or str(reply.get("request_id")) != rid:
            log.warning("a reply to %s on %s is not from site %s's reply area, or not for that request: dropped",
                        rid, msg.topic, asked)
            return
        loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(reply))

    def _on_availability(self, msg) -> None:
        where = self.topics.parse(msg.topic)
        if where is None:
            return
        value = msg.payload.decode(errors="replace").strip() or "unknown"
        self._site_changed(where[0], lambda: self._sites.__setitem__(where[0], value))

    def _on_bridge(self, msg) -> None:
        """Mosquitto's bridge notification (``1`` up, ``0`` down: retained, ``0`` its last will here)."""
        where = self.topics.parse(msg.topic)
        if where is None:
            return
        value = msg.payload.decode(errors="replace").strip()
        if value not in ("0", "1"):   # cleared, or not a bridge's
            self._site_changed(where[0], lambda: self._uplinks.pop(where[0], None))
        else:
            self._site_changed(where[0], lambda: self._uplinks.__setitem__(where[0], value))

    def _site_changed(self, site: str, change) -> None:
        with self._lock:
            was = self._site_state(site)
            change()
            now = self._site_state(site)
            heads = [fid for fid in self._states if fid.split(":", 1)[0] == site]
        if was != now:
            self.bus.publish({"type": "availability", "site": site, "availability": now or "unknown"})
            for fid in heads:
                self._announce(fid)

    def _on_state(self, msg) -> None:
        where = self.topics.parse(msg.topic)
        if where is None or where[1] is None:
            return
        fid = self.fleet_id(where[0], where[1])
        if not msg.payload:   # the retained state cleared: the head is gone
            with self._lock:
                self._states.pop(fid, None)
                self._presets.pop(fid, None)
                self._calibrations.pop(fid, None)
            self.bus.publish({"type": "head_removed", "head": fid})
            return
        try:
            state = json.loads(msg.payload)
        except ValueError:
            log.warning("state of %s is not JSON", fid)
            return
        if not isinstance(state, dict):
            return
        with self._lock:
            self._states[fid] = state
        self._announce(fid)

    def _announce(self, fid: str) -> None:
        try:
            view = self.view(fid)
        except NotFound:
            return
        self.bus.publish({"type": "state", "head": fid, "state": view})

    def _on_presets(self, msg) -> None:
        where = self.topics.parse(msg.topic)
        if where is None or where[1] is None:
            return
        try:
            presets = json.loads(msg.payload) if msg.payload else []
        except ValueError:
            return
        if isinstance(presets, list):
            with self._lock:
                self._presets[self.fleet_id(where[0], where[1])] = presets
            self.bus.publish({"type": "presets", "head": self.fleet_id(where[0], where[1])})

    def _on_calibration(self, msg) -> None:
        where = self.topics.parse(msg.topic)
        if where is None or where[1] is None:
            return
        fid = self.fleet_id(where[0], where[1])
        cal = None
        if msg.payload:   # empty: the head has no active calibration now
            try:
                cal = json.loads(msg.payload)
            except ValueError:
                cal = None
            if not (isinstance(cal, dict) and isinstance(cal.get("id"), str) and isinstance(cal.get("world"), str)
                    and isinstance(cal.get("result"), dict)):
                log.warning("the calibration published for %s is not {id, world, result}: ignored", fid)
                cal = None
        with self._lock:
            if cal is None:
                self._calibrations.pop(fid, None)
            else:
                self._calibrations[fid] = cal
        # not "calibration": that is a host's own event (a run, an activation), forwarded from its events topic
        self.bus.publish({"type": "calibration_published", "head": fid,
                          "calibration": None if cal is None else cal["id"],
                          "world": None if cal is None else cal["world"]})

    def _on_event(self, msg) -> None:
        where = self.topics.parse(msg.topic)
        if where is None or where[1] is None:
            return
        try:
            ev = json.loads(msg.payload)
        except ValueError:
            return
        if not isinstance(ev, dict) or ev.get("type") == "state":   # state comes from the retained topic
            return
        ev = {k: v for k, v in ev.items() if k not in ("event_id",)}
        ev["head"] = self.fleet_id(where[0], where[1])
        ev["site"] = where[0]
        self.bus.publish(ev)
