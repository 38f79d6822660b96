"""Heads: list, state, raw frames (camera images: video.py)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response

from ...schemas import ErrorOut, FrameOut, HeadOut
from ..deps import ControlDep, HeadDep, ViewerDep

router = APIRouter(tags=["heads"])


class HeadJson:
    """Each head's ``HeadOut`` JSON, rendered again only when its view changed.

    A dashboard (or forty) polling a head's state asks far more often than the state changes (a poll
    every 50 ms while it moves, every 0.6 s idle); validating and serialising the view through the
    response model each time was most of a state read's cost, on the event loop a halt shares.
    Used from the app's event loop only.
    """

    def __init__(self):
        self._made: dict[str, tuple[dict, bytes]] = {}
        self.rendered = 0   # views rendered so far

    def __call__(self, view: dict) -> bytes:
        hit = self._made.get(view["id"])
        if hit is not None and hit[0] == view:
            return hit[1]
        self.rendered += 1
        data = HeadOut.model_validate(view).model_dump_json().encode()
        self._made[view["id"]] = (view, data)
        return data


def _json(body: bytes) -> Response:
    return Response(body, media_type="application/json")


# async: the views come from memory, so these answer on the event loop instead of queueing for (and
# contending with) the thread pool
@router.get("/heads", response_model=list[HeadOut], summary="every configured head with its state")
async def list_heads(request: Request, control: ControlDep, _who: ViewerDep):
    render: HeadJson = request.app.state.head_json
    return _json(b"[" + b",".join(render(control.head_view(h)) for h in control.head_ids()) + b"]")


@router.get("/heads/{head_id}", response_model=HeadOut, responses={404: {"model": ErrorOut}},
            summary="a head's state, from memory (polled in the background)")
async def get_head(request: Request, control: ControlDep, head: HeadDep, _who: ViewerDep):
    return _json(request.app.state.head_json(control.head_view(head.id)))


@router.get("/heads/{head_id}/frames", response_model=list[FrameOut],
            summary="recent raw frames on the head's serial line (diagnostics)")
def frames(head: HeadDep, _who: ViewerDep, n: Annotated[int, Query(ge=1, le=1000)] = 100):
    return head.frames(n)
