"""Server-Sent Events framing, the same for every HTTP door that streams events (REST, the fleet front)."""

from __future__ import annotations

import json

KEEPALIVE_S = 15.0   # a comment line at least this often when nothing else was sent (proxies' read timeouts)


def sse_format(data: dict, event_id: int | None = None) -> str:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}data: {json.dumps(data, separators=(',', ':'))}\n\n"
