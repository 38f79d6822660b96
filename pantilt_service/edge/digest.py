"""HTTP Digest authentication (RFC 7616, MD5 as RFC 2617 clients send it), for RTSP and HTTP alike.

NVRs and ONVIF validators log in to the media URIs a device hands out (RTSP, the snapshot, MJPEG)
and to the SOAP endpoints with HTTP Digest: they send nothing, take the ``401`` challenge and answer
it. :class:`DigestAuth` makes that challenge and checks the answer against its accounts: the
``[[onvif.users]]`` (username and password) and the ``[[tokens]]`` given in plain (any username, the
token as the password; a ``token_sha256`` entry can't answer a digest, which needs the secret itself).

Nonces are stateless: ``time.random:HMAC(secret, time.random)`` with a secret made when the process starts, so a
nonce lives ``NONCE_TTL_S`` (an old one is answered ``stale=true``, and clients retry without asking
the user) and none outlives a restart. ``qop=auth`` is required: each nonce-count of a nonce is taken
once, so a captured request can't be sent again (a replayed SOAP move would move the head).
"""

from __future__ import annotations

import base64
import collections
import hashlib
import hmac
import re
import secrets
import threading
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

from ..auth import Principal, onvif_principal
from ..core.errors import Unauthorized

REALM = "pantilt"
NONCE_TTL_S = 300.0
MAX_NONCES = 4096           # nonces whose counts are remembered; the oldest is forgotten first (and refused)
MAX_COUNTS_PER_NONCE = 4096
MAX_HEADER_CHARS = 4096

_PARAM = re.compile(r'\s*([A-Za-z0-9_-]+)\s*=\s*(?:"((?:[^"\\]|\\.)*)"|([^\s,]*))\s*(?:,|$)')


@dataclass(frozen=True)
class Account:
    """Who may answer a challenge: ``username`` None takes any username (a token is the password)."""
    username: str | None
    password: str
    principal: Principal

    def __repr__(self) -> str:   # never a password, even in a traceback
        return f"Account({self.username!r}, {self.principal!r})"


def accounts_from_config(config) -> list[Account]:
    """The ONVIF users and the plain tokens of a :class:`~pantilt_service.config.Config`."""
    out = []
    if config.onvif is not None:
        out += [Account(u.username, u.password, onvif_principal(u.role, u.username)) for u in config.onvif.users]
    out += [Account(None, t.token, Principal(t.role, t.name or f"{t.role}#{i}"))
            for i, t in enumerate(config.tokens) if t.token is not None]
    return out


def parse_params(value: str) -> dict[str, str]:
    """``a="x", b=y`` as a dict (quoted values unescaped); raises :class:`Unauthorized` on garbage."""
    out, pos = {}, 0
    while pos < len(value):
        m = _PARAM.match(value, pos)
        if m is None or m.end() == pos:
            raise Unauthorized("the Digest Authorization header is malformed")
        quoted = m.group(2)
        out[m.group(1).lower()] = re.sub(r"\\(.)", r"\1", quoted) if quoted is not None else m.group(3)
        pos = m.end()
    return out


def _target(uri: str) -> str:
    """The path and query of a URI, absolute or not (clients send either as Digest's ``uri``)."""
    parts = urlsplit(uri)
    return (parts.path or "/") + (f"?{parts.query}" if parts.query else "")


def _md5(s: str) -> str:
    return hashlib.md5(s.encode("utf-8")).hexdigest()


def response_for(username: str, password: str, realm: str, method: str, uri: str, nonce: str,
                 nc: str | None = None, cnonce: str | None = None, qop: str | None = None) -> str:
    """RFC 7616's ``response`` (MD5): what a client sends; also what the tests compute by hand."""
    ha1, ha2 = _md5(f"{username}:{realm}:{password}"), _md5(f"{method}:{uri}")
    if qop:
        return _md5(f"{ha1}:{nonce}:{nc}:{cnonce}:{qop}:{ha2}")
    return _md5(f"{ha1}:{nonce}:{ha2}")


class DigestAuth:
    """``challenge()`` for a 401's ``WWW-Authenticate``; ``verify(method, header)`` -> :class:`Principal`."""

    def __init__(self, accounts: list[Account], *, realm: str = REALM, ttl_s: float = NONCE_TTL_S,
                 clock=time.time):
        self.accounts, self.realm, self.ttl_s, self._clock = list(accounts), realm, ttl_s, clock
        self._secret = secrets.token_bytes(32)
        self._counts: collections.OrderedDict[str, set[str]] = collections.OrderedDict()
        self._forgotten_until = float("-inf")   # nonces made up to then were forgotten: refused as stale
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        return bool(self.accounts)

    def _nonce(self, at: float | None = None) -> str:
        # a random part: two clients challenged in the same millisecond each get a nonce of their own
        stamp = f"{self._clock() if at is None else at:.3f}.{secrets.token_hex(6)}"
        mac = hmac.new(self._secret, stamp.encode(), hashlib.sha256).hexdigest()[:32]
        return base64.b64encode(f"{stamp}:{mac}".encode()).decode()

    def _nonce_age(self, nonce: str) -> float | None:
        """Seconds since this process made ``nonce``; None when it didn't make it."""
        try:
            stamp, _, mac = base64.b64decode(nonce, validate=True).decode().partition(":")
            made = float(stamp.rsplit(".", 1)[0])
        except (ValueError, UnicodeDecodeError):
            return None
        good = hmac.new(self._secret, stamp.encode(), hashlib.sha256).hexdigest()[:32]
        return self._clock() - made if hmac.compare_digest(mac, good) else None

    def challenge(self, *, stale: bool = False) -> str:
        return (f'Digest realm="{self.realm}", nonce="{self._nonce()}", algorithm=MD5, qop="auth"'
                + (", stale=true" if stale else ""))

    def verify(self, method: str, header: str, uri: str | None = None) -> Principal:
        """Who answers with ``header`` (the Authorization value, ``Digest ...``) for ``method`` on ``uri``
        (the request's target as sent; an answer for another URI is refused: it can't be moved over).

        Raises :class:`Unauthorized` naming what is wrong; ``.stale`` on it is True when only the
        nonce was too old (the 401 then says ``stale=true``)."""
        scheme, _, rest = header.strip().partition(" ")
        if scheme.lower() != "digest":
            raise Unauthorized("this needs HTTP Digest authentication (Authorization: Digest ...)")
        if len(header) > MAX_HEADER_CHARS:
            raise Unauthorized("the Digest Authorization header is too long")
        p = parse_params(rest)
        missing = [k for k in ("username", "realm", "nonce", "uri", "response") if k not in p]
        if missing:
            raise Unauthorized(f"the Digest Authorization header has no {', '.join(missing)}")
        if p["realm"] != self.realm:
            raise Unauthorized(f"the Digest realm is {self.realm!r}, not {p['realm'][:64]!r}")
        if p.get("algorithm", "MD5").upper() != "MD5":
            raise Unauthorized(f"Digest algorithm {p['algorithm'][:16]!r} is not offered; this device uses MD5")
        if p.get("qop") != "auth" or not p.get("nc") or not p.get("cnonce"):
            raise Unauthorized('the Digest answer needs qop="auth" with nc and cnonce (as the challenge asks)')
        if uri is not None and p["uri"] != uri and _target(p["uri"]) != _target(uri):
            raise Unauthorized(f"the Digest answer is for {p['uri'][:80]!r}, not this request's URI")
        age = self._nonce_age(p["nonce"])
        if age is None or age < -5.0:
            raise Unauthorized("the Digest nonce was not made by this device (or before it restarted)")
        if age > self.ttl_s:
            e = Unauthorized(f"the Digest nonce is older than {self.ttl_s:g} s; answer the new challenge")
            e.stale = True
            raise e
        found = None
        for a in self.accounts:   # every account tried: the time taken doesn't tell which name exists
            if a.username is not None and not hmac.compare_digest(a.username.encode(), p["username"].encode()):
                continue
            want = response_for(p["username"], a.password, self.realm, method, p["uri"], p["nonce"],
                                p["nc"], p["cnonce"], "auth")
            if hmac.compare_digest(want, p["response"].lower()) and found is None:
                found = a.principal
        if found is None:
            raise Unauthorized("wrong username or password (HTTP Digest)")
        self._take_count(p["nonce"], p["nc"], self._clock() - age)
        return found

    def _take_count(self, nonce: str, nc: str, made: float) -> None:
        with self._lock:
            counts = self._counts.get(nonce)
            if counts is None:
                if made <= self._forgotten_until:   # its counts may have been forgotten: a replay can't be told
                    e = Unauthorized("this Digest nonce is no longer remembered; answer the new challenge")
                    e.stale = True
                    raise e
                while len(self._counts) >= MAX_NONCES:
                    old, _ = self._counts.popitem(last=False)
                    self._forgotten_until = max(self._forgotten_until, self._clock() - (self._nonce_age(old) or 0))
                counts = self._counts[nonce] = set()
            if nc in counts:
                raise Unauthorized("this Digest answer (nonce and nc) was already used: a replay")
            if len(counts) >= MAX_COUNTS_PER_NONCE:
                e = Unauthorized("this Digest nonce has been used too often; answer the new challenge")
                e.stale = True
                raise e
            counts.add(nc)
