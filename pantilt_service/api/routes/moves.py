"""Moves: absolute/relative, continuous (velocity, with a dead-man), jog over WebSocket, halt, home, speed."""

from __future__ import annotations

import asyncio
import json
import logging
import uuid

from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from pydantic import ValidationError

from ...core.commands import Halt, Home, Meta, Velocity, required_role
from ...core.control import Control
from ...core.errors import Forbidden, PanTiltError, Unauthorized, error_kind
from ...edge.validation import validation_body
from ...schemas import ERRORS, HaltOut, JogMessage, MoveIn, MoveOut, SpeedIn, SpeedOut, VelocityIn, VelocityOut
from ..deps import ControlDep, HeadDep, OperatorDep
from ...core.angles import JOG_MAX_DEG_S

log = logging.getLogger("pantilt.api")
router = APIRouter(tags=["moves"])

JOG_DEADMAN_S = 0.5



@router.post("/heads/{head_id}/move", status_code=status.HTTP_202_ACCEPTED, response_model=MoveOut,
             responses=ERRORS, summary="absolute or relative move, degrees or steps, optionally at a speed; returns once sent")
async def move(body: MoveIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, body.command(), who)).as_dict()


@router.post("/heads/{head_id}/velocity", status_code=status.HTTP_202_ACCEPTED, response_model=VelocityOut,
             responses=ERRORS, summary="continuous move; stops by itself after timeout_s without a newer one")
async def velocity(body: VelocityIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    cmd = Velocity(body.pan_deg_s, body.tilt_deg_s, body.timeout_s)
    return (await control.execute(head.id, cmd, who)).as_dict()


@router.post("/heads/{head_id}/halt", response_model=HaltOut, responses=ERRORS,
             summary="stop now; never queued behind other commands, works during a calibration run")
async def halt(control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, Halt(), who)).as_dict()


@router.post("/heads/{head_id}/home", status_code=status.HTTP_202_ACCEPTED, response_model=MoveOut,
             responses=ERRORS, summary="move to step (0, 0)")
async def home(control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, Home(), who)).as_dict()


@router.put("/heads/{head_id}/speed", response_model=SpeedOut, responses=ERRORS,
            summary="top speed of position moves")
async def speed(body: SpeedIn, control: ControlDep, head: HeadDep, who: OperatorDep):
    return (await control.execute(head.id, body.command(), who)).as_dict()


@router.websocket("/heads/{head_id}/jog")
async def jog(ws: WebSocket, head_id: str):
    """Jog: ``{"pan": -1..1, "tilt": -1..1, "speed": 0..1}`` at least every 250 ms.

    Each message is a velocity command with a 500 ms dead-man, so the head
    stops by itself 500 ms after the last message; closing stops it at once.
    An adapter over the core: it parses, authorises, calls ``control.execute``
    and answers each message with the outcome or the refusal's error kind.
    """
    control: Control = ws.app.state.control
    auth = ws.app.state.auth
    await ws.accept()   # a close before accepting reaches the client as a bare HTTP 403, not as 4404
    if head_id not in control.head_ids():
        await ws.close(code=4404, reason=f"no head {head_id!r}"[:120])
        return
    role = required_role(Velocity())
    try:   # a header or ?ticket= (or ?token=); without either, the first message's token
        who = auth.require_from(ws.headers, ws.query_params, role, url_ok=True, path=ws.url.path)
    except (Unauthorized, Forbidden) as e:
        await ws.close(code=4401 if isinstance(e, Unauthorized) else 4403, reason=str(e)[:120])
        return
    meta = Meta(origin="jog", session=f"jog-{uuid.uuid4().hex}")
    moving = False
    mine = None   # the core's number of our last velocity move: closing stops it while it is the newest
    try:
        while True:
            try:
                frame = await asyncio.wait_for(ws.receive(), JOG_DEADMAN_S)
            except asyncio.TimeoutError:
                # keep-alive stopped: the core's dead-man stops the head; say so and keep listening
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
                    who = auth.require(msg.token, role)
                except (Unauthorized, Forbidden) as e:
                    await ws.close(code=4401 if isinstance(e, Unauthorized) else 4403, reason=str(e))
                    return
            pan, tilt = JOG_MAX_DEG_S * msg.speed * msg.pan, JOG_MAX_DEG_S * msg.speed * msg.tilt
            if pan == 0 and tilt == 0 and not moving:   # nothing to stop: nothing is sent
                await ws.send_json({"type": "ok", "pan_steps_s": 0.0, "tilt_steps_s": 0.0})
                continue
            try:
                out = await control.execute(head_id, Velocity(pan, tilt, JOG_DEADMAN_S), who, meta)
            except PanTiltError as e:
                await ws.send_json({"type": "error", "error": error_kind(e), "detail": str(e)})
                continue
            if out.move_seq is not None:
                mine = out.move_seq
            moving = not (pan == 0 and tilt == 0)
            await ws.send_json({"type": "ok", "pan_steps_s": out.pan_steps_s, "tilt_steps_s": out.tilt_steps_s})
    except WebSocketDisconnect:
        pass
    finally:
        if moving:
            try:   # not when another client's newer move replaced ours: the newest move wins
                await control.stop_if_newest_async(head_id, mine, "jog closed")
            except PanTiltError:
                pass


def _short(e: Exception) -> str:
    if isinstance(e, ValidationError):   # worded as REST's 422 and MQTT's replies are (edge/validation.py)
        return validation_body(e.errors(), fallback="invalid message")["detail"]
    return str(e)
