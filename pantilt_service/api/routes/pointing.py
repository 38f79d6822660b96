"""Pointing through the active calibration: ``point`` (a world point to a pixel) and ``center``."""

from __future__ import annotations

from fastapi import APIRouter, status

from ...core.commands import Center, Point
from ...schemas import ERRORS, CenterIn, PointIn, PointOut
from ..deps import ControlDep, HeadDep, OperatorDep

router = APIRouter(tags=["pointing"])


@router.post("/heads/{head_id}/point", status_code=status.HTTP_202_ACCEPTED, response_model=PointOut,
             responses=ERRORS, summary="bring a world point to a pixel (the principal point by default)")
async def point(body: PointIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    cmd = Point(tuple(body.world), None if body.pixel is None else tuple(body.pixel), body.move)
    return (await control.execute(head.id, cmd, who)).as_dict()


@router.post("/heads/{head_id}/center", status_code=status.HTTP_202_ACCEPTED, response_model=PointOut,
             responses=ERRORS, summary="bring what is at a pixel to the image centre")
async def center(body: CenterIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    cmd = Center(tuple(body.pixel), body.depth, body.move)
    return (await control.execute(head.id, cmd, who)).as_dict()
