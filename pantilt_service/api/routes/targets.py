"""Several heads, one world (spec section 8): ``triangulate`` a target from their pixels, ``look`` at a point.

Parse, authorise, one core call (``Control.execute(None, ...)``), render; the core checks everything else.
"""

from __future__ import annotations

from fastapi import APIRouter, status

from ...core.commands import Look, Observation, Ray, Triangulate
from ...schemas import ERRORS
from ...target_schemas import LookIn, LookOut, RayIn, RayOut, TriangulateIn, TriangulationOut
from ..deps import ControlDep, OperatorDep, ViewerDep

router = APIRouter(tags=["targets"])

@router.post("/targets/ray", response_model=RayOut, responses=ERRORS,
             summary="one head's pixel as a curve in other heads' images (the epipolar curve), and where to look")
async def ray(body: RayIn, control: ControlDep, who: ViewerDep):
    cmd = Ray(body.head, tuple(body.pixel), tuple(body.heads), body.near, body.far, body.pan_steps, body.tilt_steps,
              body.samples)
    return (await control.execute(None, cmd, who)).as_dict()


@router.post("/targets/triangulate", response_model=TriangulationOut, responses=ERRORS,
             summary="the world point two or more heads see at their pixels, with its covariance")
async def triangulate(body: TriangulateIn, control: ControlDep, who: ViewerDep):
    cmd = Triangulate(tuple(Observation(o.head, tuple(o.pixel), o.pan_steps, o.tilt_steps, o.sigma_px,
                                        o.pixel_source) for o in body.observations),
                      body.sigma_px, body.min_angle_deg, body.pixel_source)
    return (await control.execute(None, cmd, who)).as_dict()


@router.post("/targets/look", status_code=status.HTTP_202_ACCEPTED, response_model=LookOut, responses=ERRORS,
             summary="every named head centres the world point, in parallel; answered per head")
async def look(body: LookIn, control: ControlDep, who: OperatorDep):
    cmd = Look(tuple(body.world), tuple(body.heads), body.move)
    return (await control.execute(None, cmd, who)).as_dict()
