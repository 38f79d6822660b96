"""Refusals as JSON over HTTP: ``install_error_handlers(app)`` for REST and the fleet front.

Every refusal is ``{"detail": reason, "error": kind}`` with the status the one error table
(:mod:`.error_table`) gives its kind; a 422 from request validation adds ``errors`` (each with
its ``loc``, for programs) while its ``detail`` is in the words of what the caller sent.
"""

from __future__ import annotations

import logging
import sqlite3

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..core.errors import PanTiltError
from .error_table import INTERNAL_DETAIL, error_body, wire
from .validation import clip, validation_body

log = logging.getLogger("pantilt.app")

MAX_DETAIL = 2000

#: Starlette's own refusals (no route, wrong method, ...) by status
_HTTP_KINDS = {404: "not_found", 405: "method_not_allowed", 413: "too_large", 401: "unauthorized",
               403: "forbidden", 421: "misdirected", 400: "bad_request"}


def status_for(e: BaseException) -> tuple[int, str]:
    """The HTTP status and kind of a refusal (or a bug: 500, "internal")."""
    kind, _ = error_body(e)
    return wire(kind).http, kind


def refusal(e: BaseException) -> JSONResponse:
    kind, body = error_body(e)
    body["detail"] = clip(body["detail"], MAX_DETAIL)
    code = wire(kind).http
    headers = {"WWW-Authenticate": "Bearer"} if code == 401 else None
    response = JSONResponse(body, status_code=code, headers=headers)
    if code == 401 and getattr(e, "digest_challenge", None):
        # an image route's (api/deps.py): the Digest challenge an NVR answers, first, since some clients
        # (aiohttp's DigestAuthMiddleware) read only the first WWW-Authenticate
        response.headers["WWW-Authenticate"] = e.digest_challenge
        response.headers.append("WWW-Authenticate", "Bearer")
    return response


def internal_response() -> JSONResponse:
    return JSONResponse({"detail": INTERNAL_DETAIL, "error": "internal"}, status_code=wire("internal").http)


def install_error_handlers(app: FastAPI) -> None:
    async def domain(request: Request, e: Exception):
        return refusal(e)

    for cls in (PanTiltError, sqlite3.Error):
        app.add_exception_handler(cls, domain)

    async def validation(request: Request, e: RequestValidationError):
        return JSONResponse(validation_body(e.errors(), drop=("body",)), status_code=wire("validation").http)
    app.add_exception_handler(RequestValidationError, validation)

    async def http(request: Request, e: StarletteHTTPException):
        detail, kind = str(e.detail), _HTTP_KINDS.get(e.status_code, "http")
        if e.status_code == 400 and e.__cause__ is not None:
            # FastAPI's "There was an error parsing the body" hides why the JSON parser gave up: say it
            detail, kind = _unparsable(e.__cause__), "invalid_json"
        return JSONResponse({"detail": clip(detail, MAX_DETAIL), "error": kind},
                            status_code=e.status_code, headers=getattr(e, "headers", None))
    app.add_exception_handler(StarletteHTTPException, http)

    async def bug(request: Request, e: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return internal_response()
    # the last resort, for a bug in a middleware outside ContainBugs (Starlette re-raises after it answers,
    # and uvicorn then closes the connection)
    app.add_exception_handler(Exception, bug)


def _unparsable(cause: BaseException) -> str:
    if isinstance(cause, RecursionError):
        why = "it is nested too deeply"
    elif isinstance(cause, UnicodeDecodeError):
        why = f"it is not UTF-8 text (byte {cause.start})"
    elif isinstance(cause, ValueError) and "digits" in str(cause):
        why = "a number in it has too many digits"
    else:
        why = f"{type(cause).__name__}: {str(cause)[:200]}"
    return f"the request body can't be parsed as JSON: {why}"
