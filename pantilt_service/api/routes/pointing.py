"""Pointing through the active calibration: ``point`` (a world point to a pixel) and ``center``."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, status
from starlette.concurrency import run_in_threadpool

from ...heads import NoCalibration, Superseded
from ...schemas import CenterIn, PointIn, PointOut
from ..deps import HeadDep, OperatorDep, ServiceDep
from ..units import Angles
from .moves import ERRORS, sent

router = APIRouter(tags=["pointing"])


def _model(svc, head):
    model = svc.model(head.id)
    if model is None:
        raise NoCalibration(f"head {head.id} has no active calibration; run or activate one first "
                        "(POST/PUT /heads/{id}/calibration)")
    return model


def _limits(head):
    return head.limits


async def _solved(svc, head, fn):
    """``fn()`` in a thread; the numbers of an absurd (e.g. uploaded) calibration blowing up are a 422."""
    from calibration.errors import PanTiltError, PointingError

    def guarded():
        try:
            return fn()
        except PanTiltError:
            raise
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as e:
            row = svc.active_calibration(head.id)
            cid = None if row is None else row["id"]
            raise PointingError(f"the active calibration {cid} of head {head.id} gives no usable answer here "
                                f"({type(e).__name__}: {e}); its numbers may be absurd: check or recalibrate "
                                "it") from None
    return await run_in_threadpool(guarded)


def _current(head):
    s = head.state()
    if s.pan_steps is None or s.position_source != "unit":
        return None
    return (s.pan_steps, s.tilt_steps)


async def _go(svc, head, who, sol, action, detail, do_move: bool) -> dict:
    a = Angles(svc, head)
    pan, tilt = int(sol.pan_steps), int(sol.tilt_steps)
    superseded = False
    if do_move:
        head._check_lease(None)
        try:
            await sent(head.submit("move_to", pan, tilt))
        except Superseded:   # as for any move (ONVIF): accepted, then replaced by a newer one or a halt
            superseded = True
    svc.store.audit(who.name, head.id, action, {**detail, "pan_steps": pan, "tilt_steps": tilt, "moved": do_move,
                                                **({"superseded": True} if superseded else {})})
    pp = [float(x) for x in np.asarray(sol.predicted_pixel, float).ravel()[:2]]
    err = getattr(sol, "error_px", None)
    return {"accepted": True, "pan": a.axis("pan", pan), "tilt": a.axis("tilt", tilt),
            "predicted_pixel": [x if np.isfinite(x) else None for x in pp],
            "error_px": None if err is None or not np.isfinite(err) else float(err),
            "branch": _plain(getattr(sol, "branch", None)),
            "outside_coverage": bool(getattr(sol, "outside_coverage", False)), "superseded": superseded}


def _plain(x):
    if isinstance(x, (np.generic,)):
        return x.item()
    return x if isinstance(x, (int, float, str, type(None))) else str(x)


@router.post("/heads/{head_id}/point", status_code=status.HTTP_202_ACCEPTED, response_model=PointOut,
             responses=ERRORS, summary="bring a world point to a pixel (the principal point by default)")
async def point(body: PointIn, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    model = _model(svc, head)
    from calibration.reposition import solve
    P = np.asarray(body.world, float)
    pixel = None if body.pixel is None else np.asarray(body.pixel, float)
    sol = await _solved(svc, head, lambda: solve(model, P, pixel, current_steps=_current(head),
                                                 limits=_limits(head)))
    out = await _go(svc, head, who, sol, "point", body.model_dump(), body.move)
    out["world"] = [float(x) for x in P]
    return out


@router.post("/heads/{head_id}/center", status_code=status.HTTP_202_ACCEPTED, response_model=PointOut,
             responses=ERRORS, summary="bring what is at a pixel to the image centre")
async def center(body: CenterIn, svc: ServiceDep, head: HeadDep, who: OperatorDep):
    model = _model(svc, head)
    from calibration.reposition import center_target, pixel_outside_coverage, solve
    from drivers.errors import UnavailableError
    cur = _current(head)
    if cur is None:
        raise UnavailableError(f"head {head.id}'s position is unknown; can't tell what the pixel looks at")
    pixel = np.asarray(body.pixel, float)

    def work():
        # without a depth, what the pixel sees is taken to lie on the board's plane (world z = 0)
        P = center_target(model, pixel, cur[0], cur[1], depth=body.depth,
                          plane=None if body.depth is not None else "board")
        return P, solve(model, np.asarray(P, float), None, current_steps=cur, limits=_limits(head))
    P, sol = await _solved(svc, head, work)
    out = await _go(svc, head, who, sol, "center", body.model_dump(), body.move)
    out["world"] = [float(x) if np.isfinite(x) else None for x in np.asarray(P, float).ravel()]
    # what the clicked pixel sees is read through the distortion there, extrapolated past the views
    out["outside_coverage"] = out["outside_coverage"] or pixel_outside_coverage(model, pixel)
    return out
