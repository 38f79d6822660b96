"""Heads: list, state, raw frames (camera images: video.py)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from ...schemas import ErrorOut, FrameOut, HeadOut
from ..deps import ControlDep, HeadDep, ViewerDep

router = APIRouter(tags=["heads"])


@router.get("/heads", response_model=list[HeadOut], summary="every configured head with its state")
def list_heads(control: ControlDep, _who: ViewerDep):
    return [control.head_view(h) for h in control.head_ids()]


@router.get("/heads/{head_id}", response_model=HeadOut, responses={404: {"model": ErrorOut}},
            summary="a head's state, from memory (polled in the background)")
def get_head(control: ControlDep, head: HeadDep, _who: ViewerDep):
    return control.head_view(head.id)


@router.get("/heads/{head_id}/frames", response_model=list[FrameOut],
            summary="recent raw frames on the head's serial line (diagnostics)")
def frames(head: HeadDep, _who: ViewerDep, n: Annotated[int, Query(ge=1, le=1000)] = 100):
    return head.frames(n)
