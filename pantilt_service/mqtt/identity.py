"""A site's MQTT client id: ``pantilt-<site>-<random>``, the random part made once and kept on disk.

Nobody can take over a site's session by guessing its id (the broker disconnects the older of two
connections with one id: the site would flap offline and its halts go to the intruder), and the
same id after a restart keeps the persistent session the broker holds for it. The shipped broker
configuration also binds an id to its account (``use_username_as_clientid``); this is the part
that holds on a broker configured without it.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

SECRET_BYTES = 16


def site_client_id(site: str, database: str | None) -> str:
    """The id for ``site``, its random part kept beside ``database`` (a new one per process without a file)."""
    if not database or database == ":memory:":
        return f"pantilt-{site}-{secrets.token_hex(SECRET_BYTES)}"
    path = Path(f"{database}.mqtt-{site}.id")
    try:
        token = path.read_text().strip()
    except FileNotFoundError:
        token = ""
    if len(token) != 2 * SECRET_BYTES or not all(c in "0123456789abcdef" for c in token):
        token = secrets.token_hex(SECRET_BYTES)
        tmp = path.with_name(path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)   # whole or not at all: a crash never leaves half an id
    return f"pantilt-{site}-{token}"
