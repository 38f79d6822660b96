"""Commands over several heads: ``Triangulate`` (a world point from their pixels) and ``Look`` (all centre it).

Reached through :meth:`Control.execute(None, command, who, meta) <pantilt_service.core.control.Control.execute>`;
the heads are named inside the command. Every head is checked to exist before anything happens, so a
typo in one name moves no head. ``Look`` is each head's own ``Point`` (limits, leases, branches,
newest-move-wins and the audit as for one head), run in parallel; a head that refuses is reported
beside the others, not as the whole command's failure.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np

from calibration import triangulation as tri

from . import commands as C
from .errors import Expired, NoCalibration, PanTiltError, PointingError, UnavailableError, error_kind
from .outcomes import HeadLook, LookOutcome, RayOutcome, TriangulationOutcome


async def execute(control, command, who, meta: C.Meta):
    """Run a multi-head command for ``who``; the role is checked here as for any command."""
    control.authorise(who, command)
    if meta.expires_at is not None and time.time() > meta.expires_at:
        raise Expired(f"the command expired {time.time() - meta.expires_at:.3f} s before it arrived "
                      f"(expires_at {meta.expires_at}); nothing was done")
    if isinstance(command, C.Triangulate):
        return await triangulate(control, command)
    if isinstance(command, C.Look):
        return await look(control, command, who, meta)
    if isinstance(command, C.Ray):
        return await ray(control, command)
    if isinstance(command, C.Register):
        from .runs.register import register_heads
        return await register_heads(control, command, who, meta)
    C.required_role(command)      # names what it got
    raise TypeError(f"not a multi-head command: {type(command).__name__}")


def _position(control, w, ob) -> tuple[tuple[int, int], str]:
    """(steps, "given" | "current") of an observation (anything with pan_steps, tilt_steps)."""
    if ob.pan_steps is not None:
        return (ob.pan_steps, ob.tilt_steps), "given"
    s = w.state()
    if s.pan_steps is None or s.tilt_steps is None or s.position_source != "unit":
        why = "not connected" if not s.connected else "not read"
        raise UnavailableError(f"head {w.id}'s position is unknown ({why}); give pan_steps and tilt_steps of the "
                               "image its pixel is from")
    if s.moving:
        raise UnavailableError(f"head {w.id} is moving, so where it is now says nothing of the image its pixel is "
                               "from; give pan_steps and tilt_steps, or wait until it stops")
    return (int(s.pan_steps), int(s.tilt_steps)), "current"


async def triangulate(control, cmd: C.Triangulate) -> TriangulationOutcome:
    svc = control.service
    workers = [svc.worker(ob.head) for ob in cmd.observations]      # every name checked first
    views, pixels, steps, used = [], [], [], []
    for ob, w in zip(cmd.observations, workers):
        row = svc.active_calibration(w.id)
        model = svc.model(w.id)
        if row is None or model is None:
            raise NoCalibration(f"head {w.id} has no active calibration, so its pixel has no ray in the world; "
                                "calibrate it (or activate one) first")
        sigma = ob.sigma_px if ob.sigma_px is not None else cmd.sigma_px
        source = ob.pixel_source or cmd.pixel_source or tri.DEFAULT_PIXEL_SOURCE
        views.append(tri.view_from_result(w.id, model, row["result"], sigma, source))
        st, steps_from = _position(control, w, ob)
        pixels.append(ob.pixel)
        steps.append(st)
        used.append({"head": w.id, "pixel": [float(v) for v in ob.pixel], "pan_steps": st[0], "tilt_steps": st[1],
                     "steps_from": steps_from, "sigma_from": "given" if sigma is not None else source,
                     "calibration": row["id"], "camera_world": _centre(model, st)})
    min_angle = tri.MIN_ANGLE_DEG if cmd.min_angle_deg is None else cmd.min_angle_deg

    def work():
        try:
            return tri.triangulate(views, np.array(pixels, float), np.array(steps, float), min_angle_deg=min_angle)
        except PanTiltError:
            raise
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as e:
            cids = ", ".join(f"{u['head']}: {u['calibration']}" for u in used)
            raise PointingError(f"the active calibrations ({cids}) give no usable answer for these pixels "
                                f"({type(e).__name__}: {e}); check or recalibrate them") from None
    t = await asyncio.get_running_loop().run_in_executor(None, work)
    result = t.as_dict()
    if not all(math.isfinite(v) for row in result["covariance"] for v in row):
        raise PointingError(f"heads {', '.join(t.heads)} give no finite uncertainty for this point")
    return TriangulationOutcome(result, used)


def _centre(model, steps) -> list[float]:
    return [float(v) for v in np.linalg.inv(tri.T_cam_world_at(model, np.asarray(steps, float)[None])[0])[:3, 3]]


def _calibrated(svc, w):
    model = svc.model(w.id)
    if model is None:
        raise NoCalibration(f"head {w.id} has no active calibration, so it has no place in the world; calibrate it "
                            "(or activate one) first")
    return model


async def ray(control, cmd: C.Ray) -> RayOutcome:
    svc = control.service
    wa = svc.worker(cmd.head)
    others = [svc.worker(h) for h in cmd.heads]
    model_a = _calibrated(svc, wa)
    steps_a, _ = _position(control, wa, cmd)

    def one(w):
        try:
            model_b = _calibrated(svc, w)
            steps_b, _ = _position(control, w, C.Observation(w.id, (0.0, 0.0)))
            curve, depths, _ = tri.epipolar_curve(model_a, cmd.pixel, steps_a, model_b, steps_b, near=cmd.near,
                                                  far=cmd.far, samples=cmd.samples)
            aim = tri.aim_along_ray(model_a, cmd.pixel, steps_a, model_b, steps_b, near=cmd.near, far=cmd.far)
        except PanTiltError as e:
            return {"head": w.id, "error": error_kind(e), "detail": str(e)}
        return {"head": w.id, "pan_steps": steps_b[0], "tilt_steps": steps_b[1],
                "camera_world": _centre(model_b, steps_b), "aim": [float(v) for v in aim],
                "curve": [None if not np.isfinite(p).all() else [float(p[0]), float(p[1])] for p in curve],
                "depths": [float(d) for d in depths]}

    def work():
        try:
            origin, d = tri.ray_world(model_a, cmd.pixel, steps_a)
            return origin, d, [one(w) for w in others]
        except PanTiltError:
            raise
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as e:
            raise PointingError(f"the active calibrations give no usable ray for head {wa.id}'s pixel "
                                f"({type(e).__name__}: {e}); check or recalibrate them") from None
    origin, d, parts = await asyncio.get_running_loop().run_in_executor(None, work)
    return RayOutcome(wa.id, int(steps_a[0]), int(steps_a[1]), [float(v) for v in origin], [float(v) for v in d],
                      float(cmd.near), float(cmd.far), parts)


async def look(control, cmd: C.Look, who, meta: C.Meta) -> LookOutcome:
    svc = control.service
    for h in cmd.heads:
        svc.worker(h)                    # NotFound before any head moves
    point = C.Point(tuple(float(v) for v in cmd.world), None, cmd.move)

    async def one(head):
        try:
            return HeadLook(head, await control.execute(head, point, who, meta))
        except PanTiltError as e:
            return HeadLook(head, None, error_kind(e), str(e) or type(e).__name__)
    parts = await asyncio.gather(*(one(h) for h in cmd.heads))
    return LookOutcome([float(v) for v in cmd.world], tuple(parts))
