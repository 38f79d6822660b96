"""Presets: named positions stored in the database (save, list, go to, delete)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response, status
from pydantic import AfterValidator

from drivers.errors import UnavailableError

from ...schemas import ErrorOut, MoveOut, PresetIn, PresetOut, check_preset_name
from ..deps import HeadDep, OperatorDep, ServiceDep, ViewerDep
from ..units import Angles
from .moves import ERRORS, move_steps

router = APIRouter(tags=["presets"])

PresetName = Annotated[str, Path(min_length=1, max_length=64), AfterValidator(check_preset_name)]


def _out(a: Angles, p: dict) -> dict:
    return {"name": p["name"], "pan": a.axis("pan", p["pan_steps"]), "tilt": a.axis("tilt", p["tilt_steps"]),
            "created": p["created"]}


@router.get("/heads/{head_id}/presets", response_model=list[PresetOut], responses={404: {"model": ErrorOut}})
def list_presets(svc: ServiceDep, head: HeadDep, _who: ViewerDep):
    a = Angles(svc, head)
    return [_out(a, p) for p in svc.store.list_presets(head.id)]


@router.post("/heads/{head_id}/presets", status_code=status.HTTP_201_CREATED, response_model=PresetOut,
             responses=ERRORS, summary="save a preset: the given position, or the current one")
def save_preset(body: PresetIn, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    a = Angles(svc, head)
    s = head.state()
    values = {}
    for axis in ("pan", "tilt"):
        steps, deg = getattr(body, f"{axis}_steps"), getattr(body, f"{axis}_deg")
        if steps is None and deg is not None:
            steps = a.steps(axis, deg)
        if steps is None:
            steps = getattr(s, f"{axis}_steps")
            if steps is None or s.position_source != "unit":
                raise UnavailableError(f"head {head.id}'s {axis} position is unknown; give {axis}_steps or "
                                       f"{axis}_deg")
        values[axis] = steps
    head._check_target(values["pan"], values["tilt"])   # a preset one can never go to is refused now
    p = svc.store.save_preset(head.id, body.name, values["pan"], values["tilt"])
    svc.store.audit(who.name, head.id, "preset_save", {"name": body.name, **values})
    return _out(a, p)


@router.post("/heads/{head_id}/presets/{name}/goto", status_code=status.HTTP_202_ACCEPTED, response_model=MoveOut,
             responses=ERRORS, summary="move to a preset")
async def goto_preset(name: PresetName, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    p = svc.store.get_preset(head.id, name)
    head._check_lease(None)
    return await move_steps(svc, head, who, p["pan_steps"], p["tilt_steps"], action="preset_goto",
                            detail={"name": name})


@router.delete("/heads/{head_id}/presets/{name}", status_code=status.HTTP_204_NO_CONTENT,
               response_class=Response, responses={404: {"model": ErrorOut}})
def delete_preset(name: PresetName, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    svc.store.delete_preset(head.id, name)
    svc.store.audit(who.name, head.id, "preset_delete", {"name": name})
    return Response(status_code=204)
