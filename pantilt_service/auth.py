"""Bearer tokens, roles (viewer < operator < admin) and short-lived URL tickets.

Presented tokens are hashed with sha256 and compared with every configured
digest by ``hmac.compare_digest`` (constant time, no early exit), so plain
and ``token_sha256`` entries work the same.

A credential in a URL ends up in access logs, proxy logs and browser history,
so only the routes a browser can't send a header to (event streams, the jog
socket, images) take one, and there preferably a *ticket*: a random string
from ``POST /api/v1/tickets`` (sent with the bearer header) that carries the
token's role, opens one such URL within ``TICKET_TTL_S`` and is then spent. A
ticket is for what it was asked for (a :class:`Purpose`: one path, or one kind of
URL: event streams, the jog socket, snapshots and images, MJPEG streams) and opens
nothing else, so one read from a log or a page's history can't be spent elsewhere.
A token or ticket never appears in a log line or an error message: every log
record of the process is redacted as it is made (:func:`install_log_redaction`).
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import logging
import re
import secrets
import threading
import time
from dataclasses import dataclass
from urllib.parse import unquote

from .config import TokenConfig
from .core.errors import ConfigError, Unauthorized
from .core.roles import allows, require_role
TICKET_TTL_S = 60.0
MAX_TICKETS = 10_000   # outstanding at once; the oldest goes first (a token holder asking in a loop)

#: the URLs that take a ticket, by kind (what ``POST /tickets`` is asked for)
TICKET_KINDS: dict[str, str] = {
    "events": r"/api/v1/(?:events|calibrations/[^/]+/events)",
    "jog": r"/api/v1/heads/[^/]+/jog",
    "snapshot": r"/api/v1/(?:heads/[^/]+/snapshot|calibrations/[^/]+/stations/[^/]+/image)",
    "stream": r"/api/v1/heads/[^/]+/stream\.mjpeg",
}
URL_CREDENTIAL_PATHS = re.compile("|".join(f"(?:{p})" for p in TICKET_KINDS.values()))
DEFAULT_TICKET_KIND = "events"   # what a ticket asked for without saying opens (the dashboard's first use)

URL_REFUSED = ("a token or ticket in the URL is refused on this route: URLs are kept in access logs, proxy "
               "logs and browser history. Send 'Authorization: Bearer TOKEN' (only event streams, the jog "
               "socket and images take '?ticket=' from POST /api/v1/tickets)")


@dataclass(frozen=True)
class Principal:
    role: str
    name: str     # what the audit log records: the token's name or its role, never the token

    def at_least(self, role: str) -> bool:
        return allows(self.role, role)


def onvif_principal(role: str, username: str) -> Principal:
    """An ONVIF account as the audit log names it, whichever way it logged in (WS-UsernameToken, Digest on
    the SOAP endpoints, the images or RTSP): one name per account, so its actions read as one caller's."""
    return Principal(role, f"onvif:{username}")


@dataclass(frozen=True)
class Presented:
    """The credentials a request carries, wherever they are."""
    bearer: str | None          # Authorization: Bearer VALUE
    authorization: bool         # an Authorization header at all (a Basic one is no bearer)
    tokens: tuple[str, ...]     # ?token= (the name in any case, percent-encoded or not)
    tickets: tuple[str, ...]    # ?ticket=

    @property
    def in_url(self) -> bool:
        return bool(self.tokens or self.tickets)

    @property
    def any(self) -> bool:
        return self.authorization or self.in_url


def presented(headers, query_params) -> Presented:
    h = headers.get("authorization")
    bearer = None
    if h:
        scheme, _, value = h.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            bearer = value.strip()
    tokens, tickets = [], []
    for k, v in query_params.multi_items():   # names arrive percent-decoded (?%74oken= is ?token=)
        name = k.strip().lower()
        if name == "token":
            tokens.append(v)
        elif name == "ticket":
            tickets.append(v)
    return Presented(bearer, bool(h), tuple(tokens), tuple(tickets))


@dataclass(frozen=True)
class Purpose:
    """What a ticket opens: exactly ``path``, or any URL of ``kind`` (a key of :data:`TICKET_KINDS`)."""
    kind: str | None = None
    path: str | None = None

    @classmethod
    def of(cls, kind: str | None = None, path: str | None = None) -> "Purpose":
        """The purpose a caller asked for; ConfigError (a 422) naming what is wrong with it."""
        if kind is not None and path is not None:
            raise ConfigError("say what the ticket is for with kind or path, not both", "kind")
        if path is not None:
            path = path.split("?", 1)[0]
            if not URL_CREDENTIAL_PATHS.fullmatch(path):
                raise ConfigError(f"{path[:200]!r} takes the Authorization header, not a ticket: tickets are for "
                                  f"{', '.join(TICKET_KINDS)} URLs under /api/v1", "path")
            return cls(path=path)
        kind = DEFAULT_TICKET_KIND if kind is None else kind
        if kind not in TICKET_KINDS:
            raise ConfigError(f"a ticket is for one of {', '.join(TICKET_KINDS)}, not {str(kind)[:40]!r}", "kind")
        return cls(kind=kind)

    def opens(self, path: str | None) -> bool:
        if path is None:
            return False
        if self.path is not None:
            return path == self.path
        return re.fullmatch(TICKET_KINDS[self.kind], path) is not None

    def __str__(self) -> str:
        return self.path if self.path is not None else f"{self.kind} URLs"


class Tickets:
    """One-use tickets for URLs, each carrying the role of the token that asked for it and its purpose."""

    def __init__(self, ttl_s: float = TICKET_TTL_S, clock=time.monotonic):
        self.ttl_s, self._clock = ttl_s, clock
        self._live: collections.OrderedDict[bytes, tuple[float, Principal, Purpose]] = collections.OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def _key(ticket: str) -> bytes:   # looked up by digest: the dict never compares secrets
        return hashlib.sha256(ticket.encode("utf-8", "surrogateescape")).digest()

    def issue(self, who: Principal, purpose: Purpose = Purpose(DEFAULT_TICKET_KIND)) -> str:
        ticket = secrets.token_urlsafe(24)
        now = self._clock()
        with self._lock:
            while self._live and (len(self._live) >= MAX_TICKETS or next(iter(self._live.values()))[0] <= now):
                self._live.popitem(last=False)
            self._live[self._key(ticket)] = (now + self.ttl_s, who, purpose)
        return ticket

    def redeem(self, ticket: str, path: str | None) -> Principal:
        """The ticket's principal if it opens ``path``; spent either way (one seen on the wrong URL has leaked)."""
        with self._lock:
            entry = self._live.pop(self._key(ticket), None)
        if entry is None or entry[0] <= self._clock():
            raise Unauthorized(f"the ticket is not valid: unknown, used or expired (a ticket opens one URL "
                               f"within {self.ttl_s:g} s; ask POST /api/v1/tickets for another)")
        _, who, purpose = entry
        if not purpose.opens(path):
            raise Unauthorized(f"the ticket was issued for {purpose}, not for {str(path)[:200]}; ask POST "
                               "/api/v1/tickets for one with this URL's path (or its kind)")
        return who


class Auth:
    def __init__(self, tokens: list[TokenConfig]):
        self._entries = [(t.digest(), t.role, t.name or f"{t.role}#{i}") for i, t in enumerate(tokens)]
        self.tickets = Tickets()

    @property
    def required(self) -> bool:
        return bool(self._entries)

    def identify(self, token: str | None) -> Principal:
        """Who presents ``token``; without configured tokens everyone is admin (loopback only)."""
        if not self._entries:
            return Principal("admin", "local")
        if not token:
            raise Unauthorized("a bearer token is required (Authorization: Bearer TOKEN)")
        digest = hashlib.sha256(token.encode("utf-8", "surrogateescape")).digest()
        found = None
        for d, role, name in self._entries:
            if hmac.compare_digest(d, digest) and found is None:
                found = Principal(role, name)
        if found is None:
            raise Unauthorized("the bearer token is not valid")
        return found

    def principal(self, headers, query_params, *, url_ok: bool, path: str | None = None) -> Principal:
        """Who makes a request to ``path``; ``url_ok``: the route takes ``?ticket=`` / ``?token=`` (a browser
        can't send it a header). The header wins over the URL; a URL credential elsewhere is refused; a
        ticket opens only the path or kind it was issued for."""
        p = presented(headers, query_params)
        if p.in_url and not url_ok:
            raise Unauthorized(URL_REFUSED)
        if not self._entries:
            return Principal("admin", "local")
        if p.authorization:
            return self.identify(p.bearer)
        if len(p.tokens) + len(p.tickets) > 1:
            raise Unauthorized("the URL carries more than one token or ticket; give one")
        if p.tickets:
            return self.tickets.redeem(p.tickets[0], path)
        return self.identify(p.tokens[0] if p.tokens else None)

    @staticmethod
    def allow(who: Principal, role: str) -> Principal:
        return require_role(who, role, "the token")

    def require(self, token: str | None, role: str) -> Principal:
        return self.allow(self.identify(token), role)

    def require_from(self, headers, query_params, role: str, *, url_ok: bool, path: str | None = None
                     ) -> Principal | None:
        """:meth:`principal` and the role check; None when nothing is presented and tokens are required
        (the jog socket then takes the token from its first message)."""
        if self._entries and not presented(headers, query_params).any:
            return None
        return self.allow(self.principal(headers, query_params, url_ok=url_ok, path=path), role)


# -- logs ----------------------------------------------------------------------------------------------

# name=value pairs in a URL or a query string, the name however it is spelled: ?%74oken=, ?TOKEN=, ?tok%65n=
_PAIR_RE = re.compile(r"(?P<name>[^\s?&;=\"'<>/]+)=(?P<value>[^&\s\"'<>;]*)")
# "token": "..." in JSON-ish text (a logged jog message)
_JSON_RE = re.compile(r"(\"(?:token|ticket)\"\s*:\s*\")[^\"]*", re.IGNORECASE)
# uvicorn at log_level "debug" logs WebSocket request headers ("< authorization: Bearer ...")
_BEARER_RE = re.compile(r"(bearer\s+)[^\s\"',]+", re.IGNORECASE)
_SECRET_NAMES = ("token", "ticket")


def _secret_name(name: str) -> bool:
    for _ in range(3):   # %2574oken decodes to %74oken, which decodes to token
        decoded = unquote(name)
        if decoded == name:
            break
        name = decoded
    name = name.lower()
    return any(s in name for s in _SECRET_NAMES)


def redact(s: str) -> str:
    """``s`` with token and ticket values (URL pairs, JSON fields, bearer headers) blanked to ``***``."""
    if "=" in s:
        s = _PAIR_RE.sub(lambda m: f"{m['name']}=***" if _secret_name(m["name"]) else m[0], s)
    return _BEARER_RE.sub(r"\1***", _JSON_RE.sub(r"\1***", s))


def _redact_arg(a):
    if a is None or isinstance(a, (bool, int, float)):
        return a
    s = a if isinstance(a, str) else str(a)
    r = redact(s)
    return a if r == s else r


def _redact_record(record: logging.LogRecord) -> None:
    # each argument on its own, so formatters that read the arguments (uvicorn's access log) still can
    if isinstance(record.args, tuple):
        record.args = tuple(_redact_arg(a) for a in record.args)
    elif isinstance(record.args, dict):
        record.args = {k: _redact_arg(v) for k, v in record.args.items()}
    try:
        message = record.getMessage()
    except Exception:   # a broken record stays as broken as it came, for logging to report
        message = None
    if message is not None and (clean := redact(message)) != message:
        # a secret split between the message and an argument ('"token": "%s"'): keep the text only
        record.msg, record.args = clean, ()
    if record.exc_info and record.exc_info[0] is not None and not record.exc_text:
        # formatted now, redacted, and cached where every Formatter looks for it
        record.exc_text = redact(logging.Formatter().formatException(record.exc_info))
    if record.stack_info:
        record.stack_info = redact(record.stack_info)


def install_log_redaction() -> None:
    """Redact every log record the process makes, whichever logger (uvicorn's access log, ours, a
    library's): a logger's filter would miss its children's records, a handler's the handlers added later."""
    old = logging.getLogRecordFactory()
    if getattr(old, "pantilt_redacts", False):
        return

    def factory(*args, **kwargs):
        record = old(*args, **kwargs)
        _redact_record(record)
        return record
    factory.pantilt_redacts = True
    logging.setLogRecordFactory(factory)
