"""Schedules of automated runs per head (spec sections 7 and 8), run-now, and the verification history."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Body, Path, Query, status

from ...schemas import ErrorOut, RunOut
from ..deps import AdminDep, ControlDep, HeadDep, ViewerDep

router = APIRouter(tags=["schedules"])
ERR = {404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut}, 503: {"model": ErrorOut}}

EXAMPLE = [{"kind": "verify", "every": "6h", "stations": 7, "on_drift": "recalibrate", "drift_px": 1.0},
           {"kind": "verify", "after": "reset"}, {"kind": "calibrate", "cron": "0 3 * * sun"}]


@router.get("/heads/{head_id}/schedules", response_model=list[dict[str, Any]], responses=ERR,
            summary="the head's schedules (section 7's keys), each with its index and status")
def get_schedules(control: ControlDep, head: HeadDep, _who: ViewerDep):
    return control.schedules(head.id)


@router.put("/heads/{head_id}/schedules", response_model=list[dict[str, Any]], responses=ERR,
            summary="replace the head's schedules (stored: they outlast a restart; [] turns them off)",
            description="A JSON list of objects with the keys of `[[heads.schedules]]`: `kind` (verify | "
                        "calibrate), `every` (\"90m\", \"6h\", \"7d\") or `cron` (\"m h dom mon dow\", local time), "
                        "`after` (\"reset\"), `stations`, `on_drift` (notify | recalibrate), `drift_px`, `quiet` "
                        "(how long after an operator's move a due run waits, default \"5m\"), `board_free`, "
                        "`pan_range_deg`/`tilt_range_deg`/`calibrate_stations` (the calibration a recalibration "
                        "runs), `enabled`. What GET adds (`index`, `status`) is ignored.")
async def put_schedules(control: ControlDep, head: HeadDep, who: AdminDep,
                        body: Annotated[Any, Body(openapi_examples={"schedules": {"value": EXAMPLE}})]):
    return await asyncio.get_running_loop().run_in_executor(None, control.put_schedules, head.id, body, who)


@router.post("/heads/{head_id}/schedules/{index}/run", status_code=status.HTTP_202_ACCEPTED, response_model=RunOut,
             responses=ERR, summary="start a schedule now (its first run; what it finds is acted on as scheduled)")
async def run_schedule(index: Annotated[int, Path(ge=0, le=1000)], control: ControlDep, head: HeadDep,
                       who: AdminDep):
    out = await asyncio.get_running_loop().run_in_executor(None, control.run_schedule, head.id, index, who)
    return out["run_view"]


@router.get("/heads/{head_id}/verifications", response_model=list[dict[str, Any]], responses=ERR,
            summary="the head's verifications, newest first (verdict, median pointing error, drift)")
def verifications(control: ControlDep, head: HeadDep, _who: ViewerDep,
                  limit: Annotated[int, Query(ge=1, le=1000)] = 200):
    return control.verifications(head.id, limit)
