"""Roles, ranked viewer < operator < admin: the one check every door and the core use.

What each command needs is :func:`pantilt_service.core.commands.required_role`; whether a caller
(a ``Principal``: a REST token, an ONVIF user, an MQTT account's service, the CLI) holds it is
:func:`require_role`, here and nowhere else.
"""

from __future__ import annotations

from ..config import ROLES
from .errors import Forbidden

RANK: dict[str, int] = {r: i for i, r in enumerate(ROLES)}


def allows(role: str | None, need: str) -> bool:
    """Whether ``role`` is ``need`` or above (an unknown role is none)."""
    return RANK.get(role, -1) >= RANK[need]


def require_role(who, need: str, holder: str | None = None):
    """``who`` when it holds ``need`` or above, else Forbidden naming both (``holder``: who "has" the role
    in the message, e.g. "the token", "user nvr")."""
    role = getattr(who, "role", None)
    if who is None or not allows(role, need):
        raise Forbidden(f"this needs the {need} role; {holder or 'the caller'} has {role or 'none'}")
    return who
