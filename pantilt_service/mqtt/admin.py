"""A site's admin commands over MQTT: ``<prefix>/_admin/<site>/<verb>`` (``Topics.admin_command``), today
only ``register``.

``register`` takes the REST body of ``POST /registrations`` (plus ``request_id`` and ``expires_at``, or
an MQTT 5 expiry interval, as every command) and starts a registration run on each named head of the
site; it is answered as REST's 202 (``{"heads": [{"head", "accepted", "run", "error", "detail"}]}``) on
the message's response topic (in the site's reply area) and on ``<prefix>/<site>/_admin/reply``.

Who is admin is the broker's word, not the payload's: the topic is outside ``<prefix>/+/+/cmd/#``
(what operator accounts may publish), and the shipped ACL (``deploy/mosquitto/pantilt.acl``,
:func:`.broker.acl_text`) lets only fleet accounts publish under ``<prefix>/_admin/``; a viewer's or
an operator's publication there is refused by the broker and never reaches a site. The adapter then
acts as the admin principal ``mqtt:<who>`` (the fleet front's caller, its ``who`` user property) and
the core checks the role, the leases and the heads as for REST.
"""

from __future__ import annotations

from ..auth import Principal
from ..schemas import RegistrationsIn
from . import wire

AREA = "_admin"        # the lane's and the reply topic's name: never a head (those start with a letter or digit)
VERBS = ("register",)
DEFAULT_WHO = "fleet"


def principal(caller: Principal | None) -> Principal:
    """The admin a message on an admin topic stands for: the name its publisher gave, if any."""
    name = caller.name if caller is not None else f"mqtt:{DEFAULT_WHO}"
    return Principal("admin", name)


def command_for(verb: str, body: dict, rid=None):
    if verb == "register":
        return wire.validated(RegistrationsIn, body, rid).command()
    raise wire.Refused("unknown_verb", f"no admin command {verb!r}; the admin verbs are {', '.join(VERBS)}", rid)
