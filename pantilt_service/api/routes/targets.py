"""Several heads, one world (spec section 8): ``triangulate`` a target from their pixels, ``look`` at a point.

Parse, authorise, one core call (``Control.execute(None, ...)``), render; the core checks everything else.
"""

from __future__ import annotations

from fastapi import APIRouter, status

from ...core.commands import StopTrackTogether
from ...schemas import ERRORS
from ...target_schemas import LookIn, LookOut, RayIn, RayOut, TriangulateIn, TriangulationOut
from ...track_schemas import TogetherDetectionIn, TrackTogetherIn, TrackTogetherOut
from ..deps import ControlDep, OperatorDep, ViewerDep

router = APIRouter(tags=["targets"])

@router.post("/targets/ray", response_model=RayOut, responses=ERRORS,
             summary="one head's pixel as a curve in other heads' images (the epipolar curve), and where to look")
async def ray(body: RayIn, control: ControlDep, who: ViewerDep):
    return (await control.execute(None, body.command(), who)).as_dict()


@router.post("/targets/triangulate", response_model=TriangulationOut, responses=ERRORS,
             summary="the world point two or more heads see at their pixels, with its covariance")
async def triangulate(body: TriangulateIn, control: ControlDep, who: ViewerDep):
    return (await control.execute(None, body.command(), who)).as_dict()


@router.post("/targets/look", status_code=status.HTTP_202_ACCEPTED, response_model=LookOut, responses=ERRORS,
             summary="every named head centres the world point, in parallel; answered per head")
async def look(body: LookIn, control: ControlDep, who: OperatorDep):
    return (await control.execute(None, body.command(), who)).as_dict()


@router.post("/targets/track", status_code=status.HTTP_202_ACCEPTED, response_model=TrackTogetherOut,
             responses=ERRORS, summary="several heads follow one target: triangulated where two or more see it")
async def track(body: TrackTogetherIn, control: ControlDep, who: OperatorDep):
    return (await control.execute(None, body.command(), who)).as_dict()


@router.get("/targets/track", response_model=TrackTogetherOut, responses=ERRORS,
            summary="the several-heads track: the world point, its covariance, each head's state")
async def get_track(control: ControlDep, who: ViewerDep):
    return control.together.current().view()


@router.delete("/targets/track", response_model=TrackTogetherOut, responses=ERRORS,
               summary="stop the several-heads track; its heads come to rest")
async def stop_track(control: ControlDep, who: OperatorDep):
    return (await control.execute(None, StopTrackTogether(), who)).as_dict()


@router.post("/targets/track/detections", status_code=status.HTTP_202_ACCEPTED, response_model=TrackTogetherOut,
             responses=ERRORS, summary="an external detector's sighting in one head's frame, with its exposure time")
async def detection(body: TogetherDetectionIn, control: ControlDep, who: OperatorDep):
    return (await control.execute(None, body.command(), who)).as_dict()
