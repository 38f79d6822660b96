"""Presets: named positions stored in the database (save, list, go to, delete)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response, status

from ...core.commands import DeletePreset, GotoPreset
from ...schemas import ERRORS, ErrorOut, MoveOut, PresetIn, PresetOut
from ..deps import ControlDep, HeadDep, OperatorDep, ViewerDep

router = APIRouter(tags=["presets"])

# any name a preset is stored under: one saved under a rule since tightened can still be gone to and deleted
PresetName = Annotated[str, Path(min_length=1)]


@router.get("/heads/{head_id}/presets", response_model=list[PresetOut], responses={404: {"model": ErrorOut}})
def list_presets(control: ControlDep, head: HeadDep, _who: ViewerDep):
    return [p.as_dict() for p in control.presets(head.id)]


@router.post("/heads/{head_id}/presets", status_code=status.HTTP_201_CREATED, response_model=PresetOut,
             responses=ERRORS, summary="save a preset: the given position, or the current one")
async def save_preset(body: PresetIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, body.command(), who)).as_dict()


@router.post("/heads/{head_id}/presets/{name}/goto", status_code=status.HTTP_202_ACCEPTED, response_model=MoveOut,
             responses=ERRORS, summary="move to a preset")
async def goto_preset(name: PresetName, control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, GotoPreset(name), who)).as_dict()


@router.delete("/heads/{head_id}/presets/{name}", status_code=status.HTTP_204_NO_CONTENT,
               response_class=Response, responses={404: {"model": ErrorOut}})
async def delete_preset(name: PresetName, control: ControlDep, head: HeadDep, who: OperatorDep):
    await control.execute(head.id, DeletePreset(name), who)
    return Response(status_code=204)
