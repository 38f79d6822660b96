"""Commands over several heads: ``Triangulate`` (a world point from their pixels) and ``Look`` (all centre it).

Reached through :meth:`Control.execute(None, command, who, meta) <pantilt_service.core.control.Control.execute>`;
the heads are named inside the command. Every head is checked to exist before anything happens, so a
typo in one name moves no head. ``Look`` is each head's own ``Point`` (limits, leases, branches,
newest-move-wins and the audit as for one head), run in parallel; a head that refuses is reported
beside the others, not as the whole command's failure.

The geometry reads the heads through :class:`Heads` (its calibration, its world frame, where it
stands), so the same code serves one host's heads (:class:`LocalHeads`) and the fleet front's, held
from what every host publishes (:mod:`pantilt_service.fleet.world`). Heads whose calibrations are in
different world frames are never combined: a point in one frame means nothing in another.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Awaitable, Callable, Protocol

import numpy as np

from calibration import epipolar, head_views
from calibration import triangulation as tri

from . import commands as C
from .errors import ConfigError, Expired, NoCalibration, PanTiltError, PointingError, UnavailableError, error_kind
from .outcomes import HeadLook, LookOutcome, RayOutcome, TriangulationOutcome


@dataclass(frozen=True)
class Position:
    """Where a head stands as its host last read it."""
    connected: bool
    pan_steps: int | None
    tilt_steps: int | None
    position_source: str | None
    moving: bool


@dataclass(frozen=True)
class Calibrated:
    """A head's active calibration: its id, its result (section 4), the model, its world frame's name."""
    id: str
    result: dict
    model: object
    world: str


class Heads(Protocol):
    def check(self, head: str) -> str:
        """``head``'s id, or NotFound naming the heads there are."""

    def calibrated(self, head: str) -> Calibrated | None:
        """Its active calibration, None without one."""

    def position(self, head: str) -> Position:
        """Where it stands now."""


class LocalHeads:
    """One service's own heads: one world frame (the board they were calibrated on)."""

    WORLD = "local"

    def __init__(self, svc):
        self.svc = svc

    def check(self, head: str) -> str:
        return self.svc.worker(head).id

    def calibrated(self, head: str) -> Calibrated | None:
        row, model = self.svc.active_calibration(head), self.svc.model(head)
        if row is None or model is None:
            return None
        return Calibrated(row["id"], row["result"], model, self.WORLD)

    def position(self, head: str) -> Position:
        s = self.svc.worker(head).state()
        return Position(bool(s.connected), s.pan_steps, s.tilt_steps, s.position_source, bool(s.moving))


async def execute(control, command, who, meta: C.Meta):
    """Run a multi-head command for ``who``; the role is checked here as for any command."""
    control.authorise(who, command)
    check_expiry(meta)
    heads = LocalHeads(control.service)
    if isinstance(command, C.Triangulate):
        return await triangulate(heads, command)
    if isinstance(command, C.Look):
        async def point(head, cmd):
            return await control.execute(head, cmd, who, meta)
        return await look(heads, command, point)
    if isinstance(command, C.Ray):
        return await ray(heads, command)
    if isinstance(command, C.Register):
        from .runs.register import register_heads
        return await register_heads(control, command, who, meta)
    C.required_role(command)      # names what it got
    raise TypeError(f"not a multi-head command: {type(command).__name__}")


def check_expiry(meta: C.Meta) -> None:
    if meta.expires_at is not None and time.time() > meta.expires_at:
        raise Expired(f"the command expired {time.time() - meta.expires_at:.3f} s before it arrived "
                      f"(expires_at {meta.expires_at}); nothing was done")


def one_world(cals: dict[str, Calibrated]) -> str | None:
    """The one world frame of these heads' calibrations; refused (ConfigError) when they differ."""
    frames: dict[str, list[str]] = {}
    for head, cal in cals.items():
        frames.setdefault(cal.world, []).append(f"{head} ({cal.id})")
    if len(frames) > 1:
        named = "; ".join(f"world {w!r}: {', '.join(hs)}" for w, hs in sorted(frames.items()))
        raise ConfigError(f"these heads' calibrations are in different world frames ({named}): a point in one "
                          "frame means nothing in another, so they are not combined; calibrate them on the board "
                          "where it lies for all of them and give their hosts the same [mqtt] world", "heads")
    return next(iter(frames), None)


def _need_calibration(heads: Heads, head: str, why: str) -> Calibrated:
    cal = heads.calibrated(head)
    if cal is None:
        raise NoCalibration(f"head {head} has no active calibration, so {why}; calibrate it (or activate one) first")
    return cal


def _position(heads: Heads, head: str, ob) -> tuple[tuple[int, int], str]:
    """(steps, "given" | "current") of an observation (anything with pan_steps, tilt_steps)."""
    if ob.pan_steps is not None:
        return (ob.pan_steps, ob.tilt_steps), "given"
    s = heads.position(head)
    if s.pan_steps is None or s.tilt_steps is None or s.position_source != "unit" or not s.connected:
        why = "not connected" if not s.connected else "not read"
        raise UnavailableError(f"head {head}'s position is unknown ({why}); give pan_steps and tilt_steps of the "
                               "image its pixel is from")
    if s.moving:
        raise UnavailableError(f"head {head} is moving, so where it is now says nothing of the image its pixel is "
                               "from; give pan_steps and tilt_steps, or wait until it stops")
    return (int(s.pan_steps), int(s.tilt_steps)), "current"


async def triangulate(heads: Heads, cmd: C.Triangulate) -> TriangulationOutcome:
    ids = [heads.check(ob.head) for ob in cmd.observations]      # every name checked first
    cals = {h: _need_calibration(heads, h, "its pixel has no ray in the world") for h in ids}
    one_world(cals)
    views, pixels, steps, used = [], [], [], []
    for ob, head in zip(cmd.observations, ids):
        cal = cals[head]
        sigma = ob.sigma_px if ob.sigma_px is not None else cmd.sigma_px
        source = ob.pixel_source or cmd.pixel_source or head_views.DEFAULT_PIXEL_SOURCE
        views.append(head_views.view_from_result(head, cal.model, cal.result, sigma, source))
        st, steps_from = _position(heads, head, ob)
        pixels.append(ob.pixel)
        steps.append(st)
        used.append({"head": head, "pixel": [float(v) for v in ob.pixel], "pan_steps": st[0], "tilt_steps": st[1],
                     "steps_from": steps_from, "sigma_from": "given" if sigma is not None else source,
                     "calibration": cal.id, "camera_world": _centre(cal.model, st)})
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


async def ray(heads: Heads, cmd: C.Ray) -> RayOutcome:
    head_a = heads.check(cmd.head)
    others = [heads.check(h) for h in cmd.heads]
    cal_a = _need_calibration(heads, head_a, "it has no place in the world")
    model_a = cal_a.model
    steps_a, _ = _position(heads, head_a, cmd)
    one_world({head_a: cal_a, **{h: c for h in others if (c := heads.calibrated(h)) is not None}})

    def one(head):
        try:
            model_b = _need_calibration(heads, head, "it has no place in the world").model
            steps_b, _ = _position(heads, head, C.Observation(head, (0.0, 0.0)))
            curve, depths, _ = epipolar.epipolar_curve(model_a, cmd.pixel, steps_a, model_b, steps_b, near=cmd.near,
                                                  far=cmd.far, samples=cmd.samples)
            aim = epipolar.aim_along_ray(model_a, cmd.pixel, steps_a, model_b, steps_b, near=cmd.near, far=cmd.far)
        except PanTiltError as e:
            return {"head": head, "error": error_kind(e), "detail": str(e)}
        return {"head": head, "pan_steps": steps_b[0], "tilt_steps": steps_b[1],
                "camera_world": _centre(model_b, steps_b), "aim": [float(v) for v in aim],
                "curve": [None if not np.isfinite(p).all() else [float(p[0]), float(p[1])] for p in curve],
                "depths": [float(d) for d in depths]}

    def work():
        try:
            origin, d = epipolar.ray_world(model_a, cmd.pixel, steps_a)
            return origin, d, [one(h) for h in others]
        except PanTiltError:
            raise
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as e:
            raise PointingError(f"the active calibrations give no usable ray for head {head_a}'s pixel "
                                f"({type(e).__name__}: {e}); check or recalibrate them") from None
    origin, d, parts = await asyncio.get_running_loop().run_in_executor(None, work)
    return RayOutcome(head_a, int(steps_a[0]), int(steps_a[1]), [float(v) for v in origin], [float(v) for v in d],
                      float(cmd.near), float(cmd.far), parts)


PointOne = Callable[[str, C.Point], Awaitable[object]]


async def look(heads: Heads, cmd: C.Look, point: PointOne) -> LookOutcome:
    """Every head's own Point through ``point(head, Point)``, in parallel: its outcome, or a PanTiltError (or a
    HeadLook telling a refusal another process made), each reported beside the others.

    Every name is checked and the calibrated heads' world frames compared before any head moves; a head
    without a calibration is left to refuse its own Point."""
    ids = [heads.check(h) for h in cmd.heads]                  # NotFound before any head moves
    one_world({h: c for h in ids if (c := heads.calibrated(h)) is not None})
    target = C.Point(tuple(float(v) for v in cmd.world), None, cmd.move)

    async def one(head):
        try:
            out = await point(head, target)
            return out if isinstance(out, HeadLook) else HeadLook(head, out)
        except PanTiltError as e:
            return HeadLook(head, None, error_kind(e), str(e) or type(e).__name__)
    parts = await asyncio.gather(*(one(h) for h in ids))
    return LookOutcome([float(v) for v in cmd.world], tuple(parts))
