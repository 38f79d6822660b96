"""The fleet front's several-heads routes (spec sections 8 and 11): ``/targets/triangulate``, ``/targets/ray``,
``/targets/look`` for heads ``<site>:<head>`` on any host.

The same bodies and answers as a host's own (the models are the host's), one call into
:class:`.world.FleetWorld` each: the core's target code over what the hosts publish.
"""

from __future__ import annotations

from fastapi import APIRouter, status

from ..schemas import ERRORS
from ..target_schemas import LookIn, LookOut, RayIn, RayOut, TriangulateIn, TriangulationOut
from ..edge.who import OperatorDep, ViewerDep
from .world import FleetWorld


def targets_router(world: FleetWorld) -> APIRouter:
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

    return r
