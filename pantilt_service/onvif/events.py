"""The event service (``/onvif/events_service``): the heads' events, pulled (ONVIF Core 9.1, PullPoint).

``CreatePullPointSubscription`` gives a subscription its own address
(``/onvif/events_service/subscription/<id>``), where the client calls ``PullMessages`` (wait up to
``Timeout`` for messages, at most ``MessageLimit`` of them), ``Renew``, ``Unsubscribe`` and
``SetSynchronizationPoint`` (the properties' values again). The messages are the core's event bus (``core.events``), the same events
REST's SSE and MQTT carry, as topics of ``tns1:PTZController``:

- ``Move/Started`` (``move_started``), ``Move/Completed`` (``move_completed``: arrived, stopped, limit,
  dead-man), ``Move/Aborted`` (``move_aborted``: a halt, a new move superseding, a lost link; ``Reason``);
- ``Link`` (``link_up`` / ``link_down``), ``Tracking`` (``track``: its state and why), ``Run``
  (calibration and verification runs: started, progress, finished, verdicts).

A subscription is a cursor into the bus's kept events (its last 1000), so nothing published between
two pulls is lost; it is the door's own state: at most ``MAX_SUBSCRIPTIONS`` at a time, each living
``InitialTerminationTime`` (at most ``MAX_TERMINATION_S``, the answer says what was granted) unless
renewed, then gone; only the account that made it may use it. Subscriptions die with the process
(a client's next pull is told ``ResourceUnknown`` and it subscribes again, as after a camera reboot).
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone

from lxml import etree

from .faults import SoapFault
from .soap import NS, el, parse_duration, text_of

MAX_SUBSCRIPTIONS = 16          # pull points at a time, all clients together
DEFAULT_TERMINATION_S = 60.0    # a subscription without InitialTerminationTime lives this long
MAX_TERMINATION_S = 3600.0      # the longest a subscription is granted (a renewal grants again)
MAX_PULL_TIMEOUT_S = 60.0       # the longest PullMessages waits (Home Assistant asks 60 s)
MAX_MESSAGES = 1000             # the most messages one PullMessages returns (the bus keeps 1000)
CONCRETE_SET = "http://www.onvif.org/ver10/tev/topicExpression/ConcreteSet"
CONCRETE = "http://docs.oasis-open.org/wsn/t-1/TopicExpression/Concrete"
SUBSCRIPTION_PATH = "/onvif/events_service/subscription/"

# topic (under tns1:PTZController) -> (is it a property, its Data items with their XML Schema types)
TOPICS = {
    "Move/Started": (False, (("Kind", "xs:string"),)),
    "Move/Completed": (False, (("Kind", "xs:string"), ("Reason", "xs:string"))),
    "Move/Aborted": (False, (("Kind", "xs:string"), ("Reason", "xs:string"))),
    "Link": (True, (("State", "xs:string"), ("Error", "xs:string"))),
    "Tracking": (True, (("State", "xs:string"), ("Reason", "xs:string"), ("Track", "xs:string"))),
    "Run": (False, (("Kind", "xs:string"), ("Run", "xs:string"), ("State", "xs:string"),
                    ("Progress", "xs:float"), ("Verdict", "xs:string"))),
}
ROOT = "PTZController"


def message_of(ev: dict) -> tuple[str, dict[str, str]] | None:
    """(topic under tns1:PTZController, its Data items) for a bus event, None for events not carried."""
    kind = ev.get("type")
    if kind == "move_started":
        return "Move/Started", {"Kind": ev.get("kind")}
    if kind in ("move_completed", "move_aborted"):
        return ("Move/Completed" if kind == "move_completed" else "Move/Aborted"), \
            {"Kind": ev.get("kind"), "Reason": ev.get("reason")}
    if kind in ("link_up", "link_down"):
        return "Link", {"State": "up" if kind == "link_up" else "down", "Error": ev.get("error")}
    if kind == "track":
        return "Tracking", {"State": ev.get("state"), "Reason": ev.get("reason"), "Track": ev.get("track")}
    if kind == "calibration":
        inner = ev.get("event") or {}
        return "Run", {"Kind": "calibration", "Run": ev.get("run"), "State": inner.get("state") or inner.get("type"),
                       "Progress": inner.get("progress")}
    if kind == "verification":
        return "Run", {"Kind": "verification", "Run": ev.get("run"), "State": "finished",
                       "Verdict": ev.get("verdict")}
    return None


# -- subscriptions (the door's state) -------------------------------------------------------------

@dataclass
class Subscription:
    id: str
    owner: str                     # the principal's name: only it may pull, renew or unsubscribe
    expires: float                 # monotonic
    topics: frozenset[str] | None  # None: every topic
    cursor: int = 0                # the last bus event_id handed out (or passed over)
    pending: list = field(default_factory=list)   # messages due before the bus's: the properties' values


class PullPoints:
    """The live subscriptions of one ONVIF door, bounded in number and in life."""

    def __init__(self, limit: int = MAX_SUBSCRIPTIONS):
        self.limit = limit
        self.subs: dict[str, Subscription] = {}

    def sweep(self) -> None:
        now = time.monotonic()
        for sid in [s.id for s in self.subs.values() if s.expires <= now]:
            self.end(sid)

    def create(self, owner: str, life_s: float, topics, cursor: int) -> Subscription:
        self.sweep()
        if len(self.subs) >= self.limit:
            raise SoapFault(f"this device holds at most {self.limit} event subscriptions and all are taken; "
                            "unsubscribe one, or let one expire", code="Receiver",
                            subcodes=("ter:Action", "ter:MaxPullPoints"), http_status=503)
        s = Subscription(secrets.token_hex(12), owner, time.monotonic() + life_s, topics, cursor)
        self.subs[s.id] = s
        return s

    def get(self, sid: str, owner: str) -> Subscription:
        self.sweep()
        s = self.subs.get(sid)
        if s is None:
            raise SoapFault(f"no event subscription {sid[:40]!r} (it expired, was unsubscribed, or the device "
                            "restarted): create a new one", subcodes=("wsrf-rw:ResourceUnknownFault",))
        if s.owner != owner:
            raise SoapFault("this event subscription belongs to another account", subcodes=("ter:NotAuthorized",),
                            http_status=403, kind="forbidden")
        return s

    def end(self, sid: str) -> None:
        self.subs.pop(sid, None)


# -- reading requests -----------------------------------------------------------------------------

def _utc(t: float | None = None) -> datetime:
    return datetime.now(timezone.utc) if t is None else datetime.fromtimestamp(t, timezone.utc)


def xs_datetime(d: datetime) -> str:
    return d.astimezone(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def _termination(text: str | None, what: str) -> float:
    """Seconds from now a requested termination time means: an xs:duration ("PT60S") or an absolute
    xs:dateTime, granted up to MAX_TERMINATION_S."""
    if text is None or not text.strip():
        return DEFAULT_TERMINATION_S
    t = text.strip()
    if t.startswith("P") or t.startswith("-P"):
        life = parse_duration(t, what)
    else:
        try:
            when = datetime.fromisoformat(t.replace("Z", "+00:00")[:40])
        except ValueError:
            raise SoapFault(f"{what} {t[:40]!r} is neither an xs:duration (PT60S) nor an xs:dateTime",
                            subcodes=("ter:InvalidArgVal", "wsnt:UnacceptableTerminationTimeFault")) from None
        if when.tzinfo is None:
            when = when.replace(tzinfo=timezone.utc)
        life = (when - _utc()).total_seconds()
    if life <= 0:
        raise SoapFault(f"{what} {t[:40]!r} is not in the future",
                        subcodes=("ter:InvalidArgVal", "wsnt:UnacceptableTerminationTimeFault"))
    return min(life, MAX_TERMINATION_S)


def _topics(op) -> frozenset[str] | None:
    """The topics a Filter's TopicExpression picks ("tns1:PTZController/Move//." or "a|b"); None: all."""
    f = op.find(f"{{{NS['tev']}}}Filter")
    if f is None:
        return None
    if f.find(f"{{{NS['wsnt']}}}MessageContent") is not None:
        raise SoapFault("message content filters are not supported here; filter by topic",
                        subcodes=("ter:InvalidArgVal", "wsnt:InvalidMessageContentExpressionFault"))
    exprs = f.findall(f"{{{NS['wsnt']}}}TopicExpression")
    if not exprs:
        return None
    picked: set[str] = set()
    for expr in exprs:
        dialect = (expr.get("Dialect") or CONCRETE_SET).strip()
        if dialect not in (CONCRETE_SET, CONCRETE):
            raise SoapFault(f"topic expression dialect {dialect[:100]!r} is not supported (use {CONCRETE_SET})",
                            subcodes=("ter:InvalidArgVal", "wsnt:TopicExpressionDialectUnknownFault"))
        for term in (expr.text or "").split("|"):
            picked |= _match(term.strip(), expr.nsmap)
    return frozenset(picked)


def _match(term: str, nsmap: dict) -> set[str]:
    prefix, colon, path = term.partition(":")
    if not colon or nsmap.get(prefix) != NS["tns1"]:
        raise SoapFault(f"topic {term[:100]!r} is not one of this device's (tns1:{ROOT}/...; GetEventProperties "
                        "lists them)", subcodes=("ter:InvalidArgVal", "wsnt:InvalidFilterFault"))
    deep = path.endswith("//.")
    path = path[:-3] if deep else path.rstrip("/")
    if path == ROOT:
        found = set(TOPICS) if deep else set()
    elif path.startswith(ROOT + "/"):
        rest = path[len(ROOT) + 1:]
        found = {t for t in TOPICS if t == rest or (deep and t.startswith(rest + "/"))}
    else:
        found = set()
    if not found:
        raise SoapFault(f"topic {term[:100]!r} is not one of this device's (tns1:{ROOT}/...; GetEventProperties "
                        "lists them)", subcodes=("ter:InvalidArgVal", "wsnt:InvalidFilterFault"))
    return found


def _owner(call) -> str:
    who = call.require("viewer")
    return who.name


def _subscription_id(call) -> str:
    path = call.path or ""
    if not path.startswith(SUBSCRIPTION_PATH):
        raise SoapFault(f"{etree.QName(call.op).localname} is sent to a subscription's own address (the "
                        "SubscriptionReference CreatePullPointSubscription gave), not to the events service",
                        subcodes=("ter:InvalidArgVal", "wsrf-rw:ResourceUnknownFault"))
    return path[len(SUBSCRIPTION_PATH):].strip("/")


# -- writing messages -----------------------------------------------------------------------------

def _topic_el(tag: str, topic: str):
    return el(tag, text=f"tns1:{ROOT}/{topic}", Dialect=CONCRETE_SET)


def notification(ev: dict, operation: str | None = None) -> etree._Element | None:
    """The NotificationMessage of a bus event; ``operation``: a property's PropertyOperation other than
    "Changed" ("Initialized": its value now, sent when a subscription starts or resynchronises)."""
    m = message_of(ev)
    if m is None:
        return None
    topic, data = m
    prop = TOPICS[topic][0]
    stamp = ev.get("time") or xs_datetime(_utc())
    msg = el("tt:Message", el("tt:Source", el("tt:SimpleItem", Name="PTZConfigurationToken", Value=ev.get("head"))),
             el("tt:Data", *(el("tt:SimpleItem", Name=k, Value=v) for k, v in data.items() if v is not None)),
             UtcTime=stamp, PropertyOperation=(operation or "Changed") if prop else None)
    return el("wsnt:NotificationMessage", _topic_el("wsnt:Topic", topic), el("wsnt:Message", msg))


def _topic_set():
    root = etree.Element(f"{{{NS['tns1']}}}{ROOT}")
    for topic, (prop, data) in TOPICS.items():
        parent = root
        for part in topic.split("/"):
            child = parent.find(f"{{{NS['tns1']}}}{part}")
            if child is None:
                child = etree.SubElement(parent, f"{{{NS['tns1']}}}{part}")
            parent = child
        parent.set(f"{{{NS['wstop']}}}topic", "true")
        parent.append(el("tt:MessageDescription",
                         el("tt:Source", el("tt:SimpleItemDescription", Name="PTZConfigurationToken",
                                            Type="tt:ReferenceToken")),
                         el("tt:Data", *(el("tt:SimpleItemDescription", Name=n, Type=t) for n, t in data)),
                         IsProperty=prop))
    return el("wstop:TopicSet", root)


# -- the operations -------------------------------------------------------------------------------

def service_capabilities(device=None):
    return el("tev:Capabilities", WSSubscriptionPolicySupport=False, WSPullPointSupport=True,
              WSPausableSubscriptionManagerInterfaceSupport=False, MaxNotificationProducers=0,
              MaxPullPoints=MAX_SUBSCRIPTIONS, PersistentNotificationStorage=False)


async def get_service_capabilities(call):
    return el("tev:GetServiceCapabilitiesResponse", service_capabilities(call.device))


async def get_event_properties(call):
    return el("tev:GetEventPropertiesResponse",
              el("tev:TopicNamespaceLocation", text="http://www.onvif.org/onvif/ver10/topics/topicns.xml"),
              el("wsnt:FixedTopicSet", text=True), _topic_set(),
              el("wsnt:TopicExpressionDialect", text=CONCRETE_SET),
              el("wsnt:TopicExpressionDialect", text=CONCRETE),
              el("tev:MessageContentFilterDialect", text="http://www.onvif.org/ver10/tev/messageContentFilter/ItemFilter"),
              el("tev:MessageContentSchemaLocation", text="http://www.onvif.org/onvif/ver10/schema/onvif.xsd"))


def _initialized(call, topics) -> list:
    """The properties' values now, as "Initialized" messages (ONVIF Core 9.2.2): each head's Link. A
    track's state is sent when it changes only (no track is a state of no message)."""
    if topics is not None and "Link" not in topics:
        return []
    out = []
    for head in call.control.head_ids():
        view = call.control.head_view(head)
        ev = {"type": "link_up" if view["connected"] else "link_down", "head": head, "error": view.get("error"),
              "time": xs_datetime(_utc())}
        out.append(notification(ev, "Initialized"))
    return out


def _newest_event_id(call) -> int:
    with call.control.subscribe(last=1) as sub:
        return max((e.get("event_id", 0) for e in sub.backlog), default=0)


def _times(s: Subscription, prefix: str):
    now = time.time()
    return (el(f"{prefix}:CurrentTime", text=xs_datetime(_utc(now))),
            el(f"{prefix}:TerminationTime", text=xs_datetime(_utc(now + max(0.0, s.expires - time.monotonic())))))


async def create_pull_point_subscription(call):
    owner = _owner(call)
    topics = _topics(call.op)
    life = _termination(text_of(call.op, "tev:InitialTerminationTime"), "InitialTerminationTime")
    s = call.device.pullpoints.create(owner, life, topics, _newest_event_id(call))
    s.pending = _initialized(call, topics)
    current, termination = _times(s, "wsnt")
    return el("tev:CreatePullPointSubscriptionResponse",
              el("tev:SubscriptionReference", el("wsa:Address", text=f"{call.base}{SUBSCRIPTION_PATH}{s.id}")),
              current, termination)


def _pull_args(call) -> tuple[float, int]:
    timeout_text, limit_text = text_of(call.op, "tev:Timeout"), text_of(call.op, "tev:MessageLimit")
    if timeout_text is None or limit_text is None:
        raise SoapFault("PullMessages needs a Timeout (an xs:duration, e.g. PT10S) and a MessageLimit",
                        subcodes=("ter:InvalidArgVal",))
    timeout = parse_duration(timeout_text, "Timeout")
    try:
        limit = int(limit_text)
    except ValueError:
        limit = 0
    if timeout < 0 or limit < 1:
        raise SoapFault(f"PullMessages wants a Timeout of zero or more and a MessageLimit of 1 or more, not "
                        f"{timeout_text[:32]!r} and {limit_text[:32]!r}", subcodes=("ter:InvalidArgVal",))
    return min(timeout, MAX_PULL_TIMEOUT_S), min(limit, MAX_MESSAGES)


async def pull_messages(call):
    s = call.device.pullpoints.get(_subscription_id(call), _owner(call))
    timeout, limit = _pull_args(call)
    deadline = time.monotonic() + min(timeout, max(0.0, s.expires - time.monotonic()))
    out: list = []

    def take(ev: dict) -> None:
        s.cursor = max(s.cursor, ev.get("event_id", s.cursor))
        m = message_of(ev)
        if m is not None and (s.topics is None or m[0] in s.topics):
            out.append(notification(ev))

    out += s.pending[:limit]
    del s.pending[:limit]
    with call.control.subscribe(after=s.cursor) as bus:
        for ev in bus.backlog:
            if ev.get("type") != "gap" and len(out) < limit:
                take(ev)
        while not out and s.id in call.device.pullpoints.subs:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            ev = await bus.get(timeout=left)
            if ev is None:
                break
            take(ev)
            for more in bus.pending():     # what came with it, in the same answer
                if len(out) >= limit:
                    break
                take(more)
    if s.id not in call.device.pullpoints.subs:
        raise SoapFault("the event subscription was unsubscribed while this pull waited",
                        subcodes=("wsrf-rw:ResourceUnknownFault",))
    current, termination = _times(s, "tev")
    return el("tev:PullMessagesResponse", current, termination, *out)


async def renew(call):
    s = call.device.pullpoints.get(_subscription_id(call), _owner(call))
    s.expires = time.monotonic() + _termination(text_of(call.op, "wsnt:TerminationTime"), "TerminationTime")
    current, termination = _times(s, "wsnt")
    return el("wsnt:RenewResponse", termination, current)


async def unsubscribe(call):
    s = call.device.pullpoints.get(_subscription_id(call), _owner(call))
    call.device.pullpoints.end(s.id)
    return el("wsnt:UnsubscribeResponse")


async def set_synchronization_point(call):
    """The properties' values again, first in the next pull (Link per head, "Initialized")."""
    s = call.device.pullpoints.get(_subscription_id(call), _owner(call))
    s.pending = _initialized(call, s.topics)
    return el("tev:SetSynchronizationPointResponse")


# (namespace, operation) -> (handler, the least role); the handlers check the subscription's owner
OPERATIONS = {
    (NS["tev"], "GetServiceCapabilities"): (get_service_capabilities, None),
    (NS["tev"], "GetEventProperties"): (get_event_properties, "viewer"),
    (NS["tev"], "CreatePullPointSubscription"): (create_pull_point_subscription, "viewer"),
    (NS["tev"], "PullMessages"): (pull_messages, "viewer"),
    (NS["tev"], "SetSynchronizationPoint"): (set_synchronization_point, "viewer"),
    (NS["wsnt"], "Renew"): (renew, "viewer"),
    (NS["wsnt"], "Unsubscribe"): (unsubscribe, "viewer"),
}
