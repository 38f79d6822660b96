"""Camera images over HTTP: a snapshot, and the live MJPEG stream, both from the head's shared feed."""

from __future__ import annotations

import logging
import re
import time

from fastapi import APIRouter, Request, Response
from fastapi.responses import StreamingResponse

from drivers.errors import UnavailableError

from ...camera_feed import CameraFeed, Frame
from ...schemas import ErrorOut
from ...store import NotFound
from ..deps import HeadDep, ViewerDep

router = APIRouter(tags=["heads"])

BOUNDARY = "frame"
FIRST_FRAME_TIMEOUT_S = 10.0   # the camera's own timeout (drivers.camera: 5 s) answers first, naming why
STALL_S = 10.0                 # a stream with no frame for this long ends (the viewer reconnects)

_IMAGE_ERRORS = {404: {"model": ErrorOut}, 503: {"model": ErrorOut, "description": "the camera gives no image"}}


def _feed(request: Request, head) -> CameraFeed:
    if head.config.camera is None:
        # not an outage: there is no such image (404), so don't answer as if a server failed
        raise NotFound(f"head {head.id} has no camera configured (heads.camera)")
    return request.app.state.feeds.get(head.id)


@router.get("/heads/{head_id}/snapshot", response_class=Response, summary="the current camera image (JPEG)",
            description="A frame whose capture began after the request arrived. Concurrent requests share "
                        "the head's one camera reader (and an open `stream.mjpeg`'s frames).",
            responses={200: {"content": {"image/jpeg": {}}}, **_IMAGE_ERRORS})
async def snapshot(request: Request, head: HeadDep, _who: ViewerDep):
    frame = await _feed(request, head).frame(started_after=time.monotonic(), timeout=FIRST_FRAME_TIMEOUT_S)
    return Response(frame.jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


def _part(frame: Frame) -> bytes:
    return (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(frame.jpeg)}\r\n\r\n".encode()
            + frame.jpeg + b"\r\n")


@router.get("/heads/{head_id}/stream.mjpeg", response_class=StreamingResponse,
            summary="the live camera as multipart/x-mixed-replace JPEG (MJPEG), one connection",
            description="Frames at the camera's rate (at most 25 per second), each part with its "
                        "`Content-Type` and `Content-Length`; a viewer that can't keep up gets the newest "
                        "frame, not a backlog. The stream ends when the camera has given no frame for "
                        f"{STALL_S:g} s. Viewer role; a browser `<img>` may pass the token as `?token=`.",
            responses={200: {"content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {}}},
                       **_IMAGE_ERRORS})
async def stream(request: Request, head: HeadDep, _who: ViewerDep):
    feed = _feed(request, head)
    # the first frame before the 200: a camera that is down is a 503 naming why, not an empty stream
    first = await feed.frame(started_after=time.monotonic(), timeout=FIRST_FRAME_TIMEOUT_S)

    async def parts():
        # watching starts inside the generator, so whatever ends it (the client going away cancels it)
        # also ends the watch, and the reader thread stops once nobody else watches
        with feed.watching():
            yield _part(first)
            last, last_ok = first, time.monotonic()
            while not feed.closed:
                try:
                    frame = await feed.frame(after_seq=last.seq, timeout=STALL_S)
                except UnavailableError:
                    if time.monotonic() - last_ok >= STALL_S:
                        return
                    continue
                yield _part(frame)
                last, last_ok = frame, time.monotonic()

    return _ClosingStream(parts(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                          headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


class _ClosingStream(StreamingResponse):
    """Closes its generator however the response ends: a client gone while a write was blocked leaves
    it suspended at a ``yield``, and its watch would otherwise last until the garbage collector ran."""

    async def __call__(self, scope, receive, send):
        try:
            await super().__call__(scope, receive, send)
        finally:
            await self.body_iterator.aclose()


# -- the access log ----------------------------------------------------------------------------------

_QUIET = re.compile(r"^/api/v1/heads/[^/?]+/snapshot(?:\?|$)")


class QuietSnapshotPolls(logging.Filter):
    """Drop the uvicorn access line of each successful snapshot: a polling viewer writes one every frame.

    A stream is one request, so it is logged once, when it opens; failures are always logged.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if not isinstance(args, tuple) or len(args) < 5:
            return True
        _client, method, path, _version, status = args[:5]
        ok = isinstance(status, int) and status < 400
        return not (ok and method == "GET" and isinstance(path, str) and _QUIET.match(path))


def install_access_log_filter() -> None:
    logger = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, QuietSnapshotPolls) for f in logger.filters):
        logger.addFilter(QuietSnapshotPolls())
