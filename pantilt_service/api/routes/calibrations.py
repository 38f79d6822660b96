"""Calibrations: runs as background jobs, their events (SSE), stored results and the active one."""

from __future__ import annotations

import json
import time
from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, Path, Request, Response, status
from fastapi.responses import StreamingResponse

from calibration.errors import CalibrationError, ConfigError
from calibration.result import validate_result

from ...heads import Service
from ...schemas import ActivatedOut, CalibrationStartIn, ErrorOut, HistoryOut, RunOut
from ...store import FINISHED, NotFound
from ..deps import AdminDep, HeadDep, ServiceDep, ViewerDep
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


def run_out(svc: Service, rid: str) -> dict:
    run = svc.store.get_run(rid)
    job = svc.runs.get(rid)
    if job is not None and run["state"] == "running":
        run["progress"] = max(run["progress"], job.progress)
    result = None
    if run["calibration"] is not None:
        result = svc.store.get_calibration(run["calibration"])["result"]
    return {**{k: run[k] for k in ("id", "head", "state", "progress", "error", "calibration", "created",
                                   "finished", "params")}, "result": result}


@router.get("/heads/{head_id}/calibrations", response_model=HistoryOut, responses=ERR,
            summary="history: stored calibrations and runs, newest first")
def history(svc: ServiceDep, head: HeadDep, _who: ViewerDep):
    active = svc.active_calibration(head.id)
    runs = [{k: r[k] for k in ("id", "head", "state", "progress", "error", "calibration", "created", "finished")}
            for r in svc.store.list_runs(head.id)]
    return {"active": None if active is None else active["id"], "calibrations": svc.store.list_calibrations(head.id),
            "runs": runs}


@router.post("/heads/{head_id}/calibrations", status_code=status.HTTP_202_ACCEPTED, response_model=RunOut,
             responses=ERR, summary="start an automated calibration run (the head is leased to it)",
             description="`intrinsics_from` (a stored calibration id such as `c-17`, of the same head and "
                         "image size) keeps that calibration's K and distortion instead of estimating them "
                         "from this run's views: after one long calibration (60+ stations), use it for "
                         "re-calibrations after the camera is remounted; the camera-to-tilt rotation comes "
                         "out several times more precise. Unknown id: 404; another head's calibration or "
                         "another image size: 422; nothing moves then.")
def start_run(body: CalibrationStartIn, svc: ServiceDep, head: HeadDep, who: AdminDep):
    from pantilt_service.calibration_run import default_ranges_deg, plan_from_ranges
    if head.config.camera is None:   # refused before the head is leased or moved, as `pantilt calibrate` does
        raise ConfigError(f"head {head.id} has no camera configured: a calibration run needs one "
                          "(heads.camera: a snapshot URL, a stream URL or a V4L2 index)", "heads.camera")
    if head.resolution is None or head.limits is None:
        from drivers.errors import UnavailableError
        raise UnavailableError(f"head {head.id} has not been reached yet ({head.state().error}); can't plan a run")
    default_pan, default_tilt = default_ranges_deg(head.limits, head.resolution)
    params = {**body.model_dump(), "pan_range_deg": list(body.pan_range_deg or default_pan),
              "tilt_range_deg": list(body.tilt_range_deg or default_tilt)}
    if params["intrinsics_from"] is None:
        del params["intrinsics_from"]
    try:
        plan = plan_from_ranges(tuple(params["pan_range_deg"]), tuple(params["tilt_range_deg"]),
                                body.stations, resolution=head.resolution)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"the plan can't be made: {e}", "stations") from None
    plan.check_limits(head.limits)   # a station outside the limits: 422 now, before anything moves
    intrinsics = None
    if body.intrinsics_from is not None:
        intrinsics = _stored_intrinsics(svc, head, body.intrinsics_from)
    rid = svc.start_run(head.id, params, who.name, plan, activate=body.activate,
                        intrinsics=None if intrinsics is None else (body.intrinsics_from, intrinsics))
    svc.store.audit(who.name, head.id, "calibrate", {"run": rid, **params})
    out = run_out(svc, rid)
    if out["state"] == "queued":
        out["state"] = "running"
    return out


def _stored_intrinsics(svc: Service, head, cid: str) -> dict:
    """The stored calibration ``cid`` whose K and distortion a run keeps, refused (4xx) unless usable here.

    Unknown id: 404, as activating one is. Another head's calibration: 422 (a camera moved to another
    head would have to be uploaded to it). Its image size must be the camera's: checked on a snapshot
    now when the camera answers, else by the run on its first image (the run fails naming both sizes).
    """
    from pantilt_service.calibration_run import _intrinsics_size
    try:
        row = svc.store.get_calibration(cid)
    except NotFound as e:
        known = ", ".join(c["id"] for c in svc.store.list_calibrations(head.id)) or "none"
        raise NotFound(f"intrinsics_from: {e} (head {head.id}'s stored calibrations: {known})") from None
    if row["head"] != head.id:
        raise ConfigError(f"intrinsics_from: calibration {cid} is of head {row['head']!r}, not {head.id!r}; "
                          "keep the intrinsics of one of this head's calibrations (or upload the other one to "
                          f"this head with PUT /heads/{head.id}/calibration first)", "intrinsics_from")
    result = row["result"]
    try:   # stored before uploads were checked for plausibility, or by an older version
        _validate(result)
    except (ConfigError, CalibrationError) as e:
        raise ConfigError(f"intrinsics_from: calibration {cid}'s intrinsics can't be used: {e}",
                          "intrinsics_from") from None
    size = _intrinsics_size(result)
    try:
        image = head.snapshot()
        actual = (int(image.shape[1]), int(image.shape[0]))
    except Exception:   # the camera doesn't answer now: the run checks its first image instead
        actual = None
    if actual is not None and actual != size:
        raise ConfigError(f"intrinsics_from: calibration {cid} is for {size[0]}x{size[1]} images, but head "
                          f"{head.id}'s camera gives {actual[0]}x{actual[1]}: estimate the intrinsics from the "
                          "run's views (omit intrinsics_from), or pick a calibration made at this image size",
                          "intrinsics_from")
    return result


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
def put_active(svc: ServiceDep, head: HeadDep, who: AdminDep,
               body: Annotated[dict[str, Any], Body(openapi_examples={
                   "by id": {"value": {"id": "c-17"}}, "a result": {"value": RESULT_EXAMPLE}})]):
    if "id" in body and "K" not in body:
        if set(body) != {"id"}:
            raise ConfigError(f"activation takes only 'id'; unexpected: {sorted(set(body) - {'id'})}", "id")
        if not isinstance(body["id"], str):
            raise ConfigError("id must be a calibration id such as 'c-17'", "id")
        row = svc.activate(head.id, body["id"])
        svc.store.audit(who.name, head.id, "activate", {"calibration": row["id"]})
        return row
    result = {k: v for k, v in body.items() if k != "id"}
    _validate(result)
    if result.get("head") not in (None, "", head.id):   # another head's model would point this one wrong
        raise ConfigError(f"this calibration is for head {result['head']!r}, not {head.id!r} "
                          "(its 'head' field); calibrate this head, or correct the field", "head")
    try:
        from calibration.result import model_from_result
        model_from_result(result)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ConfigError(f"the calibration can't be used: {e}", "calibration") from None
    cid = svc.store_calibration(head.id, result, source="upload", activate=True)
    svc.store.audit(who.name, head.id, "activate", {"calibration": cid, "uploaded": True})
    return svc.store.get_calibration(cid)


MAX_NESTING = 32   # a section 4 result is a few levels deep; far deeper can't even be served back (pydantic)


def _nesting(obj) -> int:
    """How deep lists and objects nest in ``obj`` (iteratively: no recursion limit to hit)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, (dict, list)):
            deepest = max(deepest, d)
            if d <= MAX_NESTING:
                stack.extend((v, d + 1) for v in (x.values() if isinstance(x, dict) else x))
    return deepest


def _validate(result: dict) -> None:
    if _nesting(result) > MAX_NESTING:
        raise ConfigError(f"the calibration result is nested more than {MAX_NESTING} levels deep: not a section 4 "
                          "result (nor one it could be stored and served back as)", "calibration")
    try:   # it names a missing field itself; what it didn't foresee still gets a 422, not a 500
        validate_result(result)
    except (ConfigError, CalibrationError):
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        raise ConfigError(f"not a calibration result: {e}", "calibration") from None


@router.get("/calibrations/{run_id}", response_model=RunOut, responses=ERR, summary="a run's state, progress, result")
def get_run(run_id: RunId, svc: ServiceDep, _who: ViewerDep):
    return run_out(svc, run_id)


@router.post("/calibrations/{run_id}/cancel", response_model=RunOut, responses=ERR, summary="cancel a run")
def cancel_run(run_id: RunId, svc: ServiceDep, who: AdminDep):
    run = svc.cancel_run(run_id)
    svc.store.audit(who.name, run["head"], "cancel", {"run": run_id})
    return run_out(svc, run_id)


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
