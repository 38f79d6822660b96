"""Following a moving target (spec section 12): start, read, stop a head's track; external detections.

Parse, authorise, one core call (``Control.execute``), render; the tracker is the core's (``core/tracking.py``).
"""

from __future__ import annotations

from fastapi import APIRouter, status

from ...core.commands import StopTrack
from ...schemas import ERRORS
from ...track_schemas import DetectionIn, MarkersOut, TrackIn, TrackOut
from ..deps import ControlDep, HeadDep, OperatorDep, ViewerDep

router = APIRouter(tags=["track"])


@router.post("/heads/{head_id}/track", status_code=status.HTTP_202_ACCEPTED, response_model=TrackOut,
             responses=ERRORS, summary="follow a moving target; a halt or any newer move ends it")
async def start_track(body: TrackIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, body.command(), who)).as_dict()


@router.get("/heads/{head_id}/track", response_model=TrackOut, responses=ERRORS,
            summary="the head's track: its state, where the target is, the commanded rate")
async def get_track(control: ControlDep, head: HeadDep, who: ViewerDep):
    return control.track_view(head.id)


@router.get("/heads/{head_id}/track/markers", response_model=MarkersOut, responses=ERRORS,
            summary="the ArUco markers the head's camera sees now: what a marker track can follow")
async def markers_seen(control: ControlDep, head: HeadDep, who: ViewerDep):
    return await control.markers_seen(head.id)


@router.delete("/heads/{head_id}/track", response_model=TrackOut, responses=ERRORS,
               summary="stop following; the head comes to rest")
async def stop_track(control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, StopTrack(), who)).as_dict()


@router.post("/heads/{head_id}/track/detections", status_code=status.HTTP_202_ACCEPTED, response_model=TrackOut,
             responses=ERRORS, summary="an external detector's sighting of the target, with its exposure time")
async def detection(body: DetectionIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, body.command(), who)).as_dict()
