"""Registrations: re-tie moved heads to the board as it lies now (a registration run per head).

Parse, authorise, one core call (``Control.execute(None, Register(...))``; the models are in ``schemas``, shared with the
fleet front and the MQTT door), render.
"""

from __future__ import annotations

from fastapi import APIRouter, status

from ...schemas import ERRORS, RegistrationsIn, RegistrationsOut
from ..deps import AdminDep, ControlDep

router = APIRouter(tags=["calibrations"])


@router.post("/registrations", status_code=status.HTTP_202_ACCEPTED, response_model=RegistrationsOut,
             responses=ERRORS, summary="start a registration run on each head: T_base_world re-estimated "
                                       "from a few stations on the board, everything else of the active "
                                       "calibration kept")
async def start_registrations(body: RegistrationsIn, control: ControlDep, who: AdminDep):
    return (await control.execute(None, body.command(), who)).as_dict()
