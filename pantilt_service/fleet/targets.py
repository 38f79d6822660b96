"""The fleet front's several-heads routes (spec sections 8, 11 and 12): ``/targets/triangulate``, ``/targets/ray``,
``/targets/look`` and ``/targets/track`` for heads ``<site>:<head>`` on any host.

The same bodies and answers as a host's own (the models are the host's), one call into
:class:`.world.FleetWorld` each: the core's target code over what the hosts publish.
"""

from __future__ import annotations

from fastapi import APIRouter, status
from fastapi.responses import JSONResponse

from ..schemas import ERRORS
from ..core.commands import StopTrackTogether
from ..target_schemas import LookIn, LookOut, RayIn, RayOut, TriangulateIn, TriangulationOut
from ..track_schemas import FleetTrackOut, TogetherDetectionIn, TrackTogetherIn
from ..edge.who import OperatorDep, ViewerDep
from .together import FleetTogether
from .world import FleetWorld


def targets_router(world: FleetWorld, together: FleetTogether) -> APIRouter:
    r = APIRouter(tags=["targets"])

    @r.post("/targets/triangulate", response_model=TriangulationOut, responses=ERRORS,
            summary="the world point heads on any hosts see at their pixels, from their published calibrations")
    async def triangulate(body: TriangulateIn, _who: ViewerDep):
        return (await world.triangulate(body.command())).as_dict()

    @r.post("/targets/ray", response_model=RayOut, responses=ERRORS,
            summary="one head's pixel as a curve in other heads' images, on any hosts")
    async def ray(body: RayIn, _who: ViewerDep):
        return (await world.ray(body.command())).as_dict()

    @r.post("/targets/look", status_code=status.HTTP_202_ACCEPTED, response_model=LookOut, responses=ERRORS,
            summary="every named head centres the world point: each one's point forwarded to its host")
    async def look(body: LookIn, who: OperatorDep):
        return (await world.look(body.command(), who.name)).as_dict()

    @r.post("/targets/track", status_code=status.HTTP_202_ACCEPTED, response_model=FleetTrackOut, responses=ERRORS,
            summary="several heads on any hosts follow one target: each host tracks it, the front triangulates")
    async def track(body: TrackTogetherIn, who: OperatorDep):
        return (await together.execute(body.command(), who.name))[1]

    @r.get("/targets/track", response_model=FleetTrackOut, responses=ERRORS,
           summary="the several-heads track: the world point, its covariance, each head's part")
    async def get_track(_who: ViewerDep):
        return together.now().view()

    @r.delete("/targets/track", response_model=FleetTrackOut, responses=ERRORS,
              summary="stop the several-heads track on every host")
    async def stop_track(who: OperatorDep):
        return (await together.execute(StopTrackTogether(), who.name))[1]

    @r.post("/targets/track/detections", status_code=status.HTTP_202_ACCEPTED, response_model=FleetTrackOut,
            responses=ERRORS, summary="an external detection in one head's frame, forwarded to its host's track")
    async def detection(body: TogetherDetectionIn, who: OperatorDep):
        code, out = await together.execute(body.command(), who.name)
        return out if code < 300 else JSONResponse(out, status_code=code)

    return r
