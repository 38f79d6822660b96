"""The topic layout (spec section 10), in one place for the service, the fleet front and the tests.

    <prefix>/<site>/availability          retained  online / offline (the service's last will)
    <prefix>/<site>/bridge                retained  1 / 0: a bridged site's uplink (its bridge's notification)
    <prefix>/<site>/<head>/state          retained  the head's state, as GET /heads/{id}
    <prefix>/<site>/<head>/presets        retained  the head's presets, as GET /heads/{id}/presets
    <prefix>/<site>/<head>/calibration    retained  {"id", "world", "result"}: its active calibration and the
                                                    world frame it is in (the fleet front's triangulations)
    <prefix>/<site>/<head>/events                   the head's events, as on the SSE stream
    <prefix>/<site>/<head>/cmd/<verb>               a command: the REST body (+ request_id, expires_at)
    <prefix>/<site>/<head>/reply                    {"request_id", "status", "body"}
    <prefix>/_admin/<site>/<verb>                   a site-level admin command (register): only the fleet
                                                    account may publish it (the ACL; ``mqtt/admin.py``)
    <prefix>/_reply/<site>/...                      MQTT 5 response topics: each site writes only its own
                                                    (the ACL), so a reply there can only be from that site
"""

from __future__ import annotations

from dataclasses import dataclass

from calibration.errors import ConfigError

#: the command verbs; a verb beyond these is refused in its reply
VERBS = ("move", "halt", "home", "velocity", "preset", "point", "center", "track")
#: the topics under a head other than its commands
HEAD_KINDS = ("state", "presets", "calibration", "events", "reply")


def check_name(value: str, what: str) -> str:
    """A topic level: letters, digits, '-', '_', '.', starting with a letter or digit (no wildcards)."""
    if not isinstance(value, str) or not value or not value[0].isalnum() \
            or not all(c.isalnum() or c in "-_." for c in value):
        raise ConfigError(f"{what} {value!r} may hold only letters, digits, '-', '_' and '.', starting with a "
                          "letter or digit (it is a topic level)", what)
    return value


@dataclass(frozen=True)
class Topics:
    prefix: str = "pantilt"

    # -- one site's topics -------------------------------------------------------------------
    def availability(self, site: str) -> str:
        return f"{self.prefix}/{site}/availability"

    def state(self, site: str, head: str) -> str:
        return f"{self.prefix}/{site}/{head}/state"

    def presets(self, site: str, head: str) -> str:
        return f"{self.prefix}/{site}/{head}/presets"

    def calibration(self, site: str, head: str) -> str:
        return f"{self.prefix}/{site}/{head}/calibration"

    def events(self, site: str, head: str) -> str:
        return f"{self.prefix}/{site}/{head}/events"

    def cmd(self, site: str, head: str, verb: str) -> str:
        return f"{self.prefix}/{site}/{head}/cmd/{verb}"

    def reply(self, site: str, head: str) -> str:
        return f"{self.prefix}/{site}/{head}/reply"

    def site_commands(self, site: str) -> str:
        """What a service subscribes to: every command to its heads."""
        return f"{self.prefix}/{site}/+/cmd/+"

    def admin_command(self, site: str, verb: str) -> str:
        """A site-level admin command: outside ``<prefix>/+/+/cmd/#``, so an operator's ACL doesn't reach it."""
        return f"{self.prefix}/_admin/{site}/{verb}"

    def admin_commands(self, site: str) -> str:
        """What a service subscribes to: every admin command to its site."""
        return self.admin_command(site, "+")

    def reply_area(self, site: str) -> str:
        """Where ``site`` may answer on an MQTT 5 response topic (the only place its service publishes one)."""
        return f"{self.prefix}/_reply/{site}/"

    def response_topic(self, site: str, requester: str) -> str:
        """The response topic a requester names for a command to ``site``."""
        return f"{self.reply_area(site)}{requester}"

    def responses_for(self, requester: str) -> str:
        """What a requester subscribes to: its responses from every site."""
        return f"{self.prefix}/_reply/+/{requester}"

    def responder(self, topic: str) -> str | None:
        """The site a response topic belongs to (the only account the ACL lets publish there), else None."""
        head = f"{self.prefix}/_reply/"
        if not topic.startswith(head):
            return None
        site = topic[len(head):].split("/", 1)[0]
        return site or None

    # -- the fleet's subscriptions -----------------------------------------------------------
    def all_availability(self) -> str:
        return f"{self.prefix}/+/availability"

    def all_states(self) -> str:
        return f"{self.prefix}/+/+/state"

    def all_presets(self) -> str:
        return f"{self.prefix}/+/+/presets"

    def all_bridges(self) -> str:
        """Each bridged site's uplink (Mosquitto's bridge notification: ``1`` / ``0``)."""
        return f"{self.prefix}/+/bridge"

    def all_calibrations(self) -> str:
        return f"{self.prefix}/+/+/calibration"

    def all_events(self) -> str:
        return f"{self.prefix}/+/+/events"

    # -- parsing ------------------------------------------------------------------------------
    def parse(self, topic: str) -> tuple[str, str | None, str, str | None] | None:
        """``(site, head, kind, verb)`` of one of our topics, else None.

        kind is availability, bridge, state, presets, calibration, events, reply or cmd (verb set only for cmd).
        """
        if not topic.startswith(self.prefix + "/"):
            return None
        parts = topic[len(self.prefix) + 1:].split("/")
        if len(parts) == 2 and parts[1] in ("availability", "bridge") and not parts[0].startswith("_"):
            return parts[0], None, parts[1], None
        if len(parts) == 3 and parts[2] in HEAD_KINDS and not parts[0].startswith("_"):
            return parts[0], parts[1], parts[2], None
        if len(parts) == 4 and parts[2] == "cmd" and not parts[0].startswith("_"):
            return parts[0], parts[1], "cmd", parts[3]
        return None
