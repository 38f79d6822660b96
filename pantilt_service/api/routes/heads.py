"""Heads: list, state, snapshot, raw frames."""

from __future__ import annotations

from typing import Annotated

import cv2
import numpy as np
from fastapi import APIRouter, Query, Response
from starlette.concurrency import run_in_threadpool

from calibration.errors import CalibrationError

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


@router.get("/heads/{head_id}/snapshot", response_class=Response, summary="the current camera image (JPEG)",
            responses={200: {"content": {"image/jpeg": {}}}, 503: {"model": ErrorOut}, 404: {"model": ErrorOut}})
async def snapshot(head: HeadDep, _who: ViewerDep):
    img = await run_in_threadpool(head.snapshot)
    jpeg = await run_in_threadpool(encode_jpeg, img)
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise CalibrationError("the camera image could not be encoded as JPEG")
    return buf.tobytes()


@router.get("/heads/{head_id}/frames", response_model=list[FrameOut],
            summary="recent raw frames on the head's serial line (diagnostics)")
def frames(head: HeadDep, _who: ViewerDep, n: Annotated[int, Query(ge=1, le=1000)] = 100):
    return head.frames(n)
