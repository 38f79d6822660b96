"""Calibrations: runs as background jobs, their events (SSE), stored results and the active one."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, Path, Request, Response, status
from fastapi.responses import StreamingResponse

from ...core.commands import CancelRun, StartRun
from ...core.errors import ConfigError, NotFound
from ...schemas import ActivatedOut, CalibrationStartIn, ErrorOut, HistoryOut, RunOut
from ...store import FINISHED
from ..deps import AdminDep, ControlDep, HeadDep, ServiceDep, ViewerDep
from .events import sse_format

router = APIRouter(tags=["calibrations"])

RunId = Annotated[str, Path(description="a run id such as r-3", max_length=32)]
ERR = {404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut}, 503: {"model": ErrorOut}}

RESULT_EXAMPLE = {"format": "pantilt-calibration/1", "head": "ptu1", "created": "2026-12-13T10:00:00Z",
                  "image_size": [1280, 960], "K": [[1100, 0, 645], [0, 1100, 478], [0, 0, 1]],
                  "dist": [-0.08, 0.03, 0, 0, 0], "pan": {"scale": 8.976e-4, "offset": 0.0},
                  "tilt": {"scale": 8.976e-4, "offset": 0.0},
                  "T_tilt_cam": [[1, 0, 0, 0.02], [0, 0, 1, -0.01], [0, -1, 0, 0.03], [0, 0, 0, 1]],
                  "T_base_world": [[1, 0, 0, -0.7], [0, 0, 1, 2.0], [0, -1, 0, 0.5], [0, 0, 0, 1]],
                  "rms_px": 0.12, "stations": 23, "method": "joint"}


@router.get("/heads/{head_id}/calibrations", response_model=HistoryOut, responses=ERR,
            summary="history: stored calibrations and runs, newest first")
def history(svc: ServiceDep, head: HeadDep, _who: ViewerDep):
    active = svc.active_calibration(head.id)
    runs = [{k: r[k] for k in ("id", "head", "state", "progress", "error", "calibration", "created", "finished")}
            for r in svc.store.list_runs(head.id)]
    return {"active": None if active is None else active["id"], "calibrations": svc.store.list_calibrations(head.id),
            "runs": runs}


@router.post("/heads/{head_id}/calibrations", status_code=status.HTTP_202_ACCEPTED, response_model=RunOut,
             responses=ERR, summary="start an automated calibration or verification run (the head is leased to it)",
             description="`intrinsics_from` (a stored calibration id such as `c-17`, of the same head and "
                         "image size) keeps that calibration's K and distortion instead of estimating them "
                         "from this run's views: after one long calibration (60+ stations), use it for "
                         "re-calibrations after the camera is remounted; the camera-to-tilt rotation comes "
                         "out several times more precise. Unknown id: 404; another head's calibration or "
                         "another image size: 422; nothing moves then. `\"kind\": \"verify\"` checks the active "
                         "calibration (or `calibration`) at 5-9 stations without fitting anything (409 without "
                         "one); its result is spec section 8's, in GET /calibrations/{run}.")
async def start_run(body: CalibrationStartIn, control: ControlDep, head: HeadDep, who: AdminDep):
    cmd = StartRun(kind=body.kind, pan_range_deg=None if body.pan_range_deg is None else tuple(body.pan_range_deg),
                   tilt_range_deg=None if body.tilt_range_deg is None else tuple(body.tilt_range_deg),
                   stations=body.stations, activate=body.activate, intrinsics_from=body.intrinsics_from,
                   calibration=body.calibration, drift_px=body.drift_px, board_free=body.board_free)
    return (await control.execute(head.id, cmd, who)).as_dict()


@router.get("/heads/{head_id}/calibration", responses=ERR, summary="the active calibration (section 4 format)",
            response_model=dict[str, Any])
def get_active(svc: ServiceDep, head: HeadDep, _who: ViewerDep):
    row = svc.active_calibration(head.id)
    if row is None:
        raise NotFound(f"head {head.id} has no active calibration")
    return {**row["result"], "id": row["id"]}


@router.get("/heads/{head_id}/calibrations/{cal_id}", responses=ERR, response_model=dict[str, Any],
            summary="one stored calibration (section 4 format)")
def get_stored(cal_id: Annotated[str, Path(max_length=32)], svc: ServiceDep, head: HeadDep, _who: ViewerDep):
    row = svc.store.get_calibration(cal_id)
    if row["head"] != head.id:
        raise NotFound(f"calibration {cal_id} belongs to head {row['head']}, not {head.id}")
    return {**row["result"], "id": row["id"]}


@router.put("/heads/{head_id}/calibration", response_model=ActivatedOut, responses=ERR,
            summary="activate a stored calibration ({\"id\": \"c-17\"}), or store and activate a section 4 result")
def put_active(control: ControlDep, head: HeadDep, who: AdminDep,
               body: Annotated[dict[str, Any], Body(openapi_examples={
                   "by id": {"value": {"id": "c-17"}}, "a result": {"value": RESULT_EXAMPLE}})]):
    if "id" in body and "K" not in body:
        if set(body) != {"id"}:
            raise ConfigError(f"activation takes only 'id'; unexpected: {sorted(set(body) - {'id'})}", "id")
        if not isinstance(body["id"], str):
            raise ConfigError("id must be a calibration id such as 'c-17'", "id")
        return control.activate_calibration(head.id, body["id"], who)
    return control.upload_calibration(head.id, {k: v for k, v in body.items() if k != "id"}, who)


@router.get("/calibrations/{run_id}", response_model=RunOut, responses=ERR, summary="a run's state, progress, result")
def get_run(run_id: RunId, control: ControlDep, _who: ViewerDep):
    return control.run_view(run_id)


@router.post("/calibrations/{run_id}/cancel", response_model=RunOut, responses=ERR, summary="cancel a run")
async def cancel_run(run_id: RunId, control: ControlDep, who: AdminDep):
    return (await control.execute(None, CancelRun(run_id), who)).as_dict()


@router.get("/calibrations/{run_id}/events", responses={**ERR, 200: {"content": {"text/event-stream": {}}}},
            response_class=StreamingResponse, summary="a run's progress as Server-Sent Events (replayed, then live)")
async def run_events(run_id: RunId, request: Request, svc: ServiceDep, _who: ViewerDep,
                     last_event_id: Annotated[str | None, Header(max_length=32, include_in_schema=False)] = None):
    svc.store.get_run(run_id)   # 404 before the stream starts
    try:   # a reconnecting EventSource says what it has: replay from there, not from the start
        after = 0 if last_event_id is None else max(0, int(last_event_id))
    except ValueError:
        raise ConfigError(f"Last-Event-ID must be a run event's seq (an integer), not {last_event_id!r}",
                          "Last-Event-ID") from None
    sub = svc.bus.subscribe()

    async def gen():
        try:
            last = after
            for seq, ev in svc.store.run_events(run_id, after=after):
                last = seq
                yield sse_format({**ev, "run": run_id, "seq": seq}, seq)
                if ev.get("type") == "finished":
                    return
            if svc.store.get_run(run_id)["state"] in FINISHED:
                # the run stores its state before its "finished" event: replay what came in between,
                # and if the event isn't stored yet, wait for it below (the periodic check ends a
                # run that finished without one, e.g. interrupted by a crash)
                for seq, e in svc.store.run_events(run_id, after=last):
                    last = seq
                    yield sse_format({**e, "run": run_id, "seq": seq}, seq)
                    if e.get("type") == "finished":
                        return
                if any(e.get("type") == "finished" for _, e in svc.store.run_events(run_id)):
                    return   # resumed after its last event (Last-Event-ID): nothing more will come
            checked = time.monotonic()
            while True:
                ev = await sub.get(timeout=5.0)
                # every 5 s, however busy the bus is with other events: did the run finish meanwhile?
                if ev is None or time.monotonic() - checked >= 5.0:
                    checked = time.monotonic()
                    yield ": keep-alive\n\n"
                    if svc.store.get_run(run_id)["state"] in FINISHED:
                        for seq, e in svc.store.run_events(run_id, after=last):
                            yield sse_format({**e, "run": run_id, "seq": seq}, seq)
                        return
                    if ev is None:
                        continue
                if ev.get("type") != "calibration" or ev.get("run") != run_id or ev.get("seq", 0) <= last:
                    continue
                last = ev["seq"]
                yield sse_format({**ev["event"], "run": run_id, "seq": last}, last)
                if ev["event"].get("type") == "finished":
                    return
        finally:
            sub.close()
    return StreamingResponse(gen(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})


@router.get("/calibrations/{run_id}/stations/{index}/image", response_class=Response, responses={
    **ERR, 200: {"content": {"image/jpeg": {}}}}, summary="a station's image with its detection drawn (JPEG)")
def station_image(run_id: RunId, index: Annotated[int, Path(ge=0, le=100000)], svc: ServiceDep, _who: ViewerDep):
    svc.store.get_run(run_id)
    return Response(svc.store.station_image(run_id, index), media_type="image/jpeg")
