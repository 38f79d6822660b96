"""Bearer tokens and roles (viewer < operator < admin).

Presented tokens are hashed with sha256 and compared with every configured
digest by ``hmac.compare_digest`` (constant time, no early exit), so plain
and ``token_sha256`` entries work the same. A token never appears in a log
line or an error message: the uvicorn access log is filtered for ``token=``.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
from dataclasses import dataclass

from .config import ROLES, TokenConfig
from .core.errors import Forbidden, Unauthorized

RANK = {r: i for i, r in enumerate(ROLES)}


@dataclass(frozen=True)
class Principal:
    role: str
    name: str     # what the audit log records: the token's name or its role, never the token

    def at_least(self, role: str) -> bool:
        return RANK[self.role] >= RANK[role]


class Auth:
    def __init__(self, tokens: list[TokenConfig]):
        self._entries = [(t.digest(), t.role, t.name or f"{t.role}#{i}") for i, t in enumerate(tokens)]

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

    def require(self, token: str | None, role: str) -> Principal:
        p = self.identify(token)
        if not p.at_least(role):
            raise Forbidden(f"this needs the {role} role; the token has {p.role}")
        return p


def token_from(headers, query_params) -> str | None:
    """The token from ``Authorization: Bearer`` or, for SSE/WebSocket/img clients, ``?token=``."""
    h = headers.get("authorization")
    if h:
        scheme, _, value = h.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
        return None
    q = query_params.get("token")
    return q or None


_TOKEN_RE = re.compile(r"(token=)[^&\s\"]*", re.IGNORECASE)
# uvicorn at log_level "debug" logs WebSocket request headers ("< authorization: Bearer ...")
_BEARER_RE = re.compile(r"(bearer\s+)[^\s\"',]+", re.IGNORECASE)


def _redact(s: str) -> str:
    return _BEARER_RE.sub(r"\1***", _TOKEN_RE.sub(r"\1***", s))


class RedactTokens(logging.Filter):
    """Blank ``token=...`` and ``Bearer ...`` in log lines."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(_redact(a) if isinstance(a, str) else a for a in record.args)
        if isinstance(record.msg, str):
            record.msg = _redact(record.msg)
        return True


def install_log_redaction() -> None:
    for name in ("uvicorn.access", "uvicorn.error", "pantilt"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())
