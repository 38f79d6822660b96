"""Registrations: re-tie moved heads to the board as it lies now (a registration run per head).

Parse, authorise, one core call (``Control.execute(None, Register(...))``), render.
"""

from __future__ import annotations

from fastapi import APIRouter, status
from pydantic import BaseModel, Field

from ...core.commands import Register
from ...schemas import ERRORS, RunOut, StrictIn
from ..deps import AdminDep, ControlDep

router = APIRouter(tags=["calibrations"])
MAX_HEADS = 32


class RegistrationsIn(StrictIn):
    heads: list[str] = Field(..., min_length=1, max_length=MAX_HEADS, description="the heads to register")
    stations: int | None = Field(None, description="stations per head, 3 to 6 (default 4)")
    activate: bool = Field(False, description="activate each new calibration when its run succeeds")
    settle_s: float | None = Field(None, ge=0.0, le=10.0, allow_inf_nan=False)
    min_corners: int | None = Field(None, ge=6, le=10000)


class HeadRegistrationOut(BaseModel):
    head: str
    accepted: bool
    run: RunOut | None = None
    error: str | None = None
    detail: str | None = None


class RegistrationsOut(BaseModel):
    heads: list[HeadRegistrationOut]


@router.post("/registrations", status_code=status.HTTP_202_ACCEPTED, response_model=RegistrationsOut,
             responses=ERRORS, summary="start a registration run on each head: T_base_world re-estimated "
                                       "from a few stations on the board, everything else of the active "
                                       "calibration kept")
async def start_registrations(body: RegistrationsIn, control: ControlDep, who: AdminDep):
    cmd = Register(tuple(body.heads), body.stations, body.activate, body.settle_s, body.min_corners)
    return (await control.execute(None, cmd, who)).as_dict()
