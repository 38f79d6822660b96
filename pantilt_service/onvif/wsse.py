"""WS-UsernameToken authentication (OASIS UsernameToken Profile 1.0, as ONVIF uses it).

A client proves it knows the password with ``PasswordDigest = Base64(SHA1(nonce + created + password))``.
The device refuses a token whose ``Created`` is outside the clock-skew window
(``SKEW_S`` into the past, ``FUTURE_SKEW_S`` into the future) and one whose nonce it
has already accepted inside that window (a replay). A token is remembered until its
``Created`` leaves the window (``Created + SKEW_S``), whenever it was dated.

Where the nonces are kept:

- **In memory, per user** (:class:`NonceCache`, one per ``[[onvif.users]]`` entry): only
  nonces of tokens that verified are remembered, so a stranger can't fill a room, and one
  user can fill only their own. A room is bounded; when it is full the oldest nonce is
  dropped and every token of that user created at or before it is refused from then on
  (it could be a replay of a dropped nonce), so the bound never opens a hole, and the
  user who filled it is the only one it locks out.
- **In the store** (``Store.claim_once(scope="onvif:<user>", key=nonce, expires)``): a
  committed write, so a token sniffed before a restart is still refused after it. It waits
  for the disk, so a door runs :meth:`Authenticator.claim` off its event loop.

``PasswordText`` is refused: it would put the password on the wire in clear.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import heapq
import hmac
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone

from lxml import etree

from ..auth import Principal, onvif_principal
from .faults import SoapFault
from .soap import NS, Envelope

SKEW_S = 300.0            # how far behind ours a client's clock (plus the request's way here) may be
FUTURE_SKEW_S = 300.0     # ... and how far ahead
NONCE_CACHE = 16384       # accepted nonces remembered per user (about 50 requests/s for SKEW_S)
MAX_NONCE_BYTES = 128
MAX_FIELD_CHARS = 256

DIGEST = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-username-token-profile-1.0#PasswordDigest"
TEXT = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-username-token-profile-1.0#PasswordText"


@dataclass(frozen=True)
class User:
    username: str
    password: str
    role: str

    def __repr__(self) -> str:   # never a password, even in a traceback
        return f"User({self.username!r}, role={self.role!r})"


def password_digest(nonce: bytes, created: str, password: str) -> str:
    """Base64(SHA1(nonce + created + password)): what the client sends as its password."""
    return base64.b64encode(hashlib.sha1(nonce + created.encode() + password.encode()).digest()).decode()


def _refuse(reason: str) -> SoapFault:
    return SoapFault(reason, subcodes=("ter:NotAuthorized",), kind="unauthorized")


class NonceCache:
    """Nonces accepted within the window; bounded, failing closed when full (see the module docstring)."""

    def __init__(self, size: int = NONCE_CACHE, lifetime_s: float = SKEW_S):
        self.size, self.lifetime_s = size, lifetime_s
        self._seen: dict[bytes, float] = {}
        self._heap: list[tuple[float, bytes]] = []     # (created, nonce), oldest first
        self.floor = float("-inf")                     # tokens created at or before this are refused
        self._lock = threading.Lock()

    def add(self, nonce: bytes, created: float, now: float) -> bool:
        """Record ``nonce``; False when it was seen already (or can't be told from a dropped one)."""
        with self._lock:
            # a nonce created before now - lifetime is refused by the window: no need to remember it
            while self._heap and self._heap[0][0] < now - self.lifetime_s:
                _, old = heapq.heappop(self._heap)
                self._seen.pop(old, None)
            if created <= self.floor or nonce in self._seen:
                return False
            while len(self._seen) >= self.size:
                t, old = heapq.heappop(self._heap)
                self._seen.pop(old, None)
                self.floor = max(self.floor, t)
            if created <= self.floor:
                return False
            self._seen[nonce] = created
            heapq.heappush(self._heap, (created, nonce))
            return True

    def __len__(self) -> int:
        return len(self._seen)


def parse_created(s: str) -> float:
    """An xs:dateTime (``2026-01-02T03:04:05.678Z``, or with an offset; UTC when it has none) as Unix seconds."""
    t = s.strip()
    if len(t) > 64:
        raise ValueError("too long")
    dt = datetime.fromisoformat(t[:-1] + "+00:00" if t.endswith(("Z", "z")) else t)
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


@dataclass(frozen=True)
class Token:
    """A UsernameToken that verified, before its nonce is claimed in the store."""
    principal: Principal
    scope: str          # "onvif:<user>"
    nonce: str          # hex
    expires: float      # Unix seconds: when Created leaves the window


class Authenticator:
    """Who sent a request, from its ``wsse:Security`` header, against ``[[onvif.users]]``.

    ``store``: anything with ``claim_once(scope, key, expires) -> bool`` (the service's ``Store``), where
    accepted nonces outlive the process; None keeps them in memory only.
    """

    def __init__(self, users: list[User], *, skew_s: float = SKEW_S, future_skew_s: float = FUTURE_SKEW_S,
                 cache_size: int = NONCE_CACHE, clock=time.time, store=None):
        self.users = {u.username: u for u in users}
        self.skew_s, self.future_skew_s = skew_s, future_skew_s
        self.clock = clock
        self.store = store
        self.nonces = {name: NonceCache(cache_size, skew_s) for name in self.users}

    @property
    def required(self) -> bool:
        return bool(self.users)

    def identify(self, env: Envelope) -> Principal | None:
        """The caller, None when the request carries no UsernameToken; a NotAuthorized fault when one fails.

        Claims the nonce in the store on the calling thread: from an event loop, use :meth:`verify`
        there and :meth:`claim` on another thread.
        """
        token = self.verify(env)
        if token is None:
            return None
        self.claim(token)
        return token.principal

    def claim(self, token: Token) -> None:
        """Remember ``token``'s nonce in the store (a committed write); a NotAuthorized fault for a replay."""
        if self.store is not None and not self.store.claim_once(token.scope, token.nonce, token.expires):
            raise _refuse("this Nonce was already used (a replayed request)")

    def verify(self, env: Envelope) -> Token | None:
        """The token's checks that need no disk: digest, window and the user's in-memory nonces."""
        sec = env.header_block(NS["wsse"], "Security")
        if sec is None:
            return None
        tok = sec.find(f"{{{NS['wsse']}}}UsernameToken")
        if tok is None:
            return None
        username = _field(tok, "wsse", "Username")
        pw_el = tok.find(f"{{{NS['wsse']}}}Password")
        if not username or pw_el is None:
            raise _refuse("the UsernameToken needs a Username and a Password")
        pw_type = (pw_el.get("Type") or TEXT).strip()
        if pw_type == TEXT:
            raise _refuse("PasswordText is not accepted (the password would cross the network in clear); "
                          "send a PasswordDigest")
        if pw_type != DIGEST:
            raise _refuse(f"unknown password type {pw_type[:100]!r}; send a PasswordDigest")
        nonce_b64 = _field(tok, "wsse", "Nonce")
        created = _field(tok, "wsu", "Created")
        if not nonce_b64 or not created:
            raise _refuse("a PasswordDigest needs a Nonce and a wsu:Created time")
        try:
            nonce = base64.b64decode(nonce_b64, validate=True)
        except (binascii.Error, ValueError):
            raise _refuse("the Nonce is not Base64") from None
        if not 0 < len(nonce) <= MAX_NONCE_BYTES:
            raise _refuse(f"the Nonce must be 1..{MAX_NONCE_BYTES} bytes")
        try:
            t_created = parse_created(created)
        except ValueError:
            raise _refuse(f"wsu:Created {created[:64]!r} is not an xs:dateTime") from None
        user = self.users.get(username)
        # an unknown user costs the same digest as a known one, so timing doesn't tell which names exist
        expected = password_digest(nonce, created, user.password if user else "\x00unknown")
        given = (pw_el.text or "").strip()
        ok = hmac.compare_digest(expected.encode(), given.encode("utf-8", "surrogateescape"))
        if user is None or not ok:
            raise _refuse("the username or password is not valid")
        now = self.clock()
        if not -self.future_skew_s <= now - t_created <= self.skew_s:
            raise _refuse(f"wsu:Created {created[:64]} is {now - t_created:+.0f} s from this device's clock "
                          f"(the window is {self.skew_s:.0f} s back, {self.future_skew_s:.0f} s ahead); synchronise "
                          "the clocks (GetSystemDateAndTime answers without authentication)")
        if not self.nonces[user.username].add(nonce, t_created, now):
            raise _refuse("this Nonce was already used (a replayed request)")
        # remembered until Created leaves the window, however far ahead it was dated
        return Token(onvif_principal(user.role, user.username), f"onvif:{user.username}", nonce.hex(),
                     t_created + self.skew_s + 1.0)


def _field(tok: etree._Element, prefix: str, name: str) -> str | None:
    child = tok.find(f"{{{NS[prefix]}}}{name}")
    if child is None:
        return None
    text = (child.text or "").strip()
    if len(text) > MAX_FIELD_CHARS:
        raise _refuse(f"{name} is longer than {MAX_FIELD_CHARS} characters")
    return text
