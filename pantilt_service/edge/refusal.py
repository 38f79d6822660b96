"""How the edge answers a request it refuses before the door sees it: in the door's own wire form.

The edge's middlewares refuse for reasons every door shares (a rebound Host, a foreign Origin, a
body too large, a bug) and name its kind; each door says how a refusal of that kind looks on its
wire (REST and the fleet: JSON ``{"detail", "error"}`` with the table's HTTP status; ONVIF: the
table's SOAP fault) by giving a :data:`Render`. The status, too, is the one error table's
(``error_table.py``), never the middleware's own.
"""

from __future__ import annotations

import json
from typing import Callable

from .error_table import wire

# (error kind, detail in the operator's words) -> (HTTP status, content type, body)
Render = Callable[[str, str], tuple[int, str, bytes]]


def json_refusal(kind: str, detail: str) -> tuple[int, str, bytes]:
    return wire(kind).http, "application/json", json.dumps({"detail": detail, "error": kind}).encode()


async def send_refusal(send, render: Render, kind: str, detail: str) -> None:
    status, content_type, payload = render(kind, detail)
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", content_type.encode("latin-1")),
                            (b"content-length", str(len(payload)).encode())]})
    await send({"type": "http.response.body", "body": payload})
