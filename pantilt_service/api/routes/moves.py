"""Moves: absolute/relative, continuous (velocity, with a dead-man), jog over WebSocket, halt, home, speed."""

from __future__ import annotations

import asyncio
import json
import logging

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect, status
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from calibration.errors import PanTiltError

from ...auth import Forbidden, Unauthorized
from ...heads import COMMAND_WAIT_S, HeadWorker, Service, Superseded
from ...schemas import ErrorOut, HaltOut, JogMessage, MoveIn, MoveOut, SpeedIn, SpeedOut, VelocityIn, VelocityOut
from ..deps import HeadDep, OperatorDep, ServiceDep
from ..units import JOG_MAX_DEG_S, Angles

log = logging.getLogger("pantilt.api")
router = APIRouter(tags=["moves"])

JOG_DEADMAN_S = 0.5

ERRORS = {404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut},
          503: {"model": ErrorOut}, 504: {"model": ErrorOut}}


async def sent(fut, timeout: float = COMMAND_WAIT_S):
    """Wait (without blocking the loop) until the worker has put the command on the wire."""
    from drivers.errors import CommandTimeout
    try:
        return await asyncio.wait_for(asyncio.wrap_future(fut), timeout)
    except asyncio.TimeoutError:
        raise CommandTimeout(f"the command was not sent within {timeout:.0f} s") from None


def _target(a: Angles, pan, tilt) -> dict:
    return {"pan": a.axis("pan", pan), "tilt": a.axis("tilt", tilt)}


async def move_steps(svc: Service, head: HeadWorker, who, pan, tilt, *, relative=False, action="move",
                     detail=None) -> dict:
    """Send an absolute (or relative) step move through the head's queue; the MoveOut reply."""
    a = Angles(svc, head)
    fut = head.submit("move_by" if relative else "move_to", pan, tilt)
    try:
        res = await sent(fut)
    except Superseded:
        svc.store.audit(who.name, head.id, action, {**(detail or {}), "superseded": True})
        return {"accepted": True, "superseded": True, "target": _target(a, pan, tilt)}
    svc.store.audit(who.name, head.id, action, {**(detail or {}), **res})
    return {"accepted": True, "target": _target(a, res["pan_steps"], res["tilt_steps"])}


@router.post("/heads/{head_id}/move", status_code=status.HTTP_202_ACCEPTED, response_model=MoveOut,
             responses=ERRORS, summary="absolute or relative move, degrees or steps; returns once sent")
async def move(body: MoveIn, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    head._check_lease(None)
    a = Angles(svc, head)
    if body.relative:
        pan = body.pan_steps if body.pan_steps is not None else (
            a.dsteps("pan", body.pan_deg) if body.pan_deg is not None else 0)
        tilt = body.tilt_steps if body.tilt_steps is not None else (
            a.dsteps("tilt", body.tilt_deg) if body.tilt_deg is not None else 0)
    else:
        pan = body.pan_steps if body.pan_steps is not None else (
            a.steps("pan", body.pan_deg) if body.pan_deg is not None else None)
        tilt = body.tilt_steps if body.tilt_steps is not None else (
            a.steps("tilt", body.tilt_deg) if body.tilt_deg is not None else None)
    return await move_steps(svc, head, who, pan, tilt, relative=body.relative,
                            detail=body.model_dump(exclude_none=True))


@router.post("/heads/{head_id}/velocity", status_code=status.HTTP_202_ACCEPTED, response_model=VelocityOut,
             responses=ERRORS, summary="continuous move; stops by itself after timeout_s without a newer one")
async def velocity(body: VelocityIn, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    head._check_lease(None)
    a = Angles(svc, head)
    # signed through the active calibration: positive degrees per second turn towards positive degrees
    p = a.steps_per_s("pan", body.pan_deg_s)
    t = a.steps_per_s("tilt", body.tilt_deg_s)
    p, t = round(p, 3), round(t, 3)
    try:
        res = await sent(head.submit("velocity", p, t, body.timeout_s))
    except Superseded:
        res = {"stopped": False}
    svc.store.audit(who.name, head.id, "velocity", body.model_dump())
    return {"accepted": True, "stopped": res["stopped"], "pan_steps_s": p, "tilt_steps_s": t,
            "timeout_s": body.timeout_s}


@router.post("/heads/{head_id}/halt", response_model=HaltOut, responses=ERRORS,
             summary="stop now; never queued behind other commands, works during a calibration run")
async def halt(svc: ServiceDep, head: HeadDep, who: OperatorDep):
    await run_in_threadpool(head.halt)
    svc.store.audit(who.name, head.id, "halt")
    return {"halted": True}


@router.post("/heads/{head_id}/home", status_code=status.HTTP_202_ACCEPTED, response_model=MoveOut,
             responses=ERRORS, summary="move to step (0, 0)")
async def home(svc: ServiceDep, head: HeadDep, who: OperatorDep):
    head._check_lease(None)
    return await move_steps(svc, head, who, 0, 0, action="home")


@router.put("/heads/{head_id}/speed", response_model=SpeedOut, responses=ERRORS,
            summary="top speed of position moves")
async def speed(body: SpeedIn, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    head._check_lease(None)
    a = Angles(svc, head)
    p = None if body.pan_deg_s is None else round(a.speed_steps_per_s("pan", body.pan_deg_s), 3)
    t = None if body.tilt_deg_s is None else round(a.speed_steps_per_s("tilt", body.tilt_deg_s), 3)
    await sent(head.submit("speed", p, t))
    svc.store.audit(who.name, head.id, "speed", body.model_dump(exclude_none=True))
    return {"accepted": True, "pan_steps_s": p, "tilt_steps_s": t}


@router.websocket("/heads/{head_id}/jog")
async def jog(ws: WebSocket, head_id: str):
    """Jog: ``{"pan": -1..1, "tilt": -1..1, "speed": 0..1}`` at least every 250 ms.

    Each message is a velocity command with a 500 ms dead-man, so the head
    stops by itself 500 ms after the last message; closing stops it at once.
    """
    app = ws.app
    svc: Service = app.state.service
    auth = app.state.auth
    head = svc.workers.get(head_id)
    await ws.accept()   # a close before accepting reaches the client as a bare HTTP 403, not as 4404
    if head is None:
        await ws.close(code=4404, reason=f"no head {head_id!r}"[:120])
        return
    try:   # a header or ?ticket= (or ?token=); without either, the first message's token
        who = auth.require_from(ws.headers, ws.query_params, "operator", url_ok=True)
    except (Unauthorized, Forbidden) as e:
        await ws.close(code=4401 if isinstance(e, Unauthorized) else 4403, reason=str(e)[:120])
        return
    moving = False
    mine = None   # the worker's number of our last velocity move: closing stops it while it is the newest
    try:
        while True:
            try:
                frame = await asyncio.wait_for(ws.receive(), JOG_DEADMAN_S)
            except asyncio.TimeoutError:
                # keep-alive stopped: the worker's dead-man stops the head; say so and keep listening
                if moving:
                    moving = False
                    await ws.send_json({"type": "stopped", "reason": "keep-alive timeout"})
                continue
            if frame["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(frame.get("code", 1000), frame.get("reason"))
            raw = frame.get("text")
            if raw is None:
                await ws.send_json({"type": "error", "error": "validation",
                                    "detail": "send each jog message as a JSON text message, not a binary one"})
                continue
            try:
                msg = JogMessage.model_validate(json.loads(raw))
            except (ValueError, ValidationError) as e:
                await ws.send_json({"type": "error", "error": "validation", "detail": _short(e)})
                continue
            except RecursionError:
                await ws.send_json({"type": "error", "error": "validation",
                                    "detail": "the message is nested too deeply to be a jog message"})
                continue
            if who is None:
                try:
                    who = auth.require(msg.token, "operator")
                except (Unauthorized, Forbidden) as e:
                    await ws.close(code=4401 if isinstance(e, Unauthorized) else 4403, reason=str(e))
                    return
                svc.store.audit(who.name, head.id, "jog", {})
            a = Angles(svc, head)
            try:
                head._check_lease(None)
                p = a.steps_per_s("pan", JOG_MAX_DEG_S * msg.speed * msg.pan)
                t = a.steps_per_s("tilt", JOG_MAX_DEG_S * msg.speed * msg.tilt)
                if p == 0 and t == 0 and not moving:
                    await ws.send_json({"type": "ok", "pan_steps_s": 0.0, "tilt_steps_s": 0.0})
                    continue
                try:
                    res = await sent(head.submit("velocity", round(p, 3), round(t, 3), JOG_DEADMAN_S))
                    mine = res.get("move_seq")
                except Superseded:
                    pass
                moving = not (p == 0 and t == 0)
                await ws.send_json({"type": "ok", "pan_steps_s": round(p, 3), "tilt_steps_s": round(t, 3)})
            except PanTiltError as e:
                await ws.send_json({"type": "error", "error": type(e).__name__, "detail": str(e)})
    except WebSocketDisconnect:
        pass
    finally:
        if moving:
            try:   # not when another client's newer move replaced ours: the newest move wins
                await run_in_threadpool(head.halt_if_newest, mine, "jog closed")
            except PanTiltError:
                pass


def _short(e: Exception) -> str:
    if isinstance(e, ValidationError):
        return "; ".join(f"{'.'.join(str(x) for x in err['loc']) or 'body'}: {err['msg']}" for err in e.errors())
    return str(e)
