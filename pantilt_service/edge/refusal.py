"""How the edge answers a request it refuses before the door sees it: in the door's own wire form.

The edge's middlewares refuse for reasons every door shares (a rebound Host, a foreign Origin, a
body too large, a bug); each door says how a refusal looks on its wire (REST and the fleet: JSON
``{"detail", "error"}``; ONVIF: a SOAP fault) by giving a :data:`Render`.
"""

from __future__ import annotations

import json
from typing import Callable

# (HTTP status, error kind, detail in the operator's words) -> (content type, body)
Render = Callable[[int, str, str], tuple[str, bytes]]


def json_refusal(status: int, kind: str, detail: str) -> tuple[str, bytes]:
    return "application/json", json.dumps({"detail": detail, "error": kind}).encode()


async def send_refusal(send, render: Render, status: int, kind: str, detail: str) -> None:
    content_type, payload = render(status, kind, detail)
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", content_type.encode("latin-1")),
                            (b"content-length", str(len(payload)).encode())]})
    await send({"type": "http.response.body", "body": payload})
