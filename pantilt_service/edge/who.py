"""Who is calling an HTTP door: the caller's principal from its bearer token or URL ticket, and the
role each route needs, as FastAPI dependencies every HTTP door with tokens uses (REST, the fleet front).

All ``async`` (none does I/O): FastAPI runs a plain ``def`` dependency in the shared thread pool,
where a halt would wait behind whatever floods it (issue 17: camera snapshots). The door's app
holds its ``Auth`` (``app.state.auth``, from its ``[[tokens]]``).
"""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import Body, Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

# the routes a browser opens without being able to send a header (EventSource, WebSocket, <img>):
# only these take ?ticket= (or ?token=); everywhere else a credential in the URL is refused
# (auth.TICKET_KINDS: the same paths, by the kind a ticket is asked for)
from ..auth import URL_CREDENTIAL_PATHS, Principal, Purpose, Unauthorized
from ..schemas import TicketIn, TicketOut

# the images ONVIF hands out: an NVR opens them with HTTP Digest (edge/digest.py: an [[onvif.users]]
# account, or a plain token as the password), answering the challenge their 401 carries
DIGEST_PATHS = re.compile(r"/api/v1/heads/[^/]+/(?:snapshot|stream\.mjpeg)")

# declared so the OpenAPI docs show the scheme; the credentials themselves are read by caller()
_bearer = HTTPBearer(auto_error=False, description="a token from the configuration's [[tokens]]")


def caller(request: Request) -> Principal:
    """Who makes this request, worked out once per request (a ticket is spent by its first use)."""
    known = getattr(request.state, "principal", None)
    if isinstance(known, Unauthorized):
        raise known
    if known is not None:
        return known
    url_ok = URL_CREDENTIAL_PATHS.fullmatch(request.url.path) is not None
    digest = getattr(request.app.state, "digest", None)
    by_digest = (digest is not None and digest.enabled and request.app.state.auth.required
                 and DIGEST_PATHS.fullmatch(request.url.path) is not None)
    try:
        header = request.headers.get("authorization", "")
        if by_digest and header[:7].lower() == "digest ":
            target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
            known = digest.verify(request.method, header, target)
        else:
            known = request.app.state.auth.principal(request.headers, request.query_params, url_ok=url_ok,
                                                     path=request.url.path)
    except Unauthorized as e:
        if by_digest:   # what the 401 carries (edge/http_errors.py): the challenge an NVR answers
            e.digest_challenge = digest.challenge(stale=getattr(e, "stale", False))
        request.state.principal = e
        raise
    request.state.principal = known
    return known


def _role(role: str):
    async def dep(request: Request, _creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
                  ) -> Principal:
        return request.app.state.auth.allow(caller(request), role)
    dep.__name__ = f"require_{role}"
    return dep


ViewerDep = Annotated[Principal, Depends(_role("viewer"))]
OperatorDep = Annotated[Principal, Depends(_role("operator"))]
AdminDep = Annotated[Principal, Depends(_role("admin"))]
RoleDep = ViewerDep   # the least: anyone with a valid token (or everyone, without tokens)


def ticket_route(router, *, description: str) -> None:
    """``POST /tickets`` on ``router``: a one-use ticket for a URL a browser opens without a header,
    carrying the role of the token that asked and bound to what it was asked for (``auth.Purpose``),
    the same for every door with tokens."""
    from fastapi import status

    @router.post("/tickets", response_model=TicketOut, status_code=status.HTTP_201_CREATED,
                 summary="a one-use ticket for the URLs a browser can't send a header to", description=description)
    def ticket(request: Request, who: ViewerDep, body: Annotated[TicketIn | None, Body()] = None):
        body = body or TicketIn()
        purpose = Purpose.of(body.kind, body.path)
        tickets = request.app.state.auth.tickets
        return {"ticket": tickets.issue(who, purpose), "role": who.role, "expires_in_s": tickets.ttl_s,
                "kind": purpose.kind, "path": purpose.path}
