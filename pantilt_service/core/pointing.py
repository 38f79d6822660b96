"""Pointing commands of the core: ``Point``, ``Center`` and ``CenterFov`` (a mixin of :class:`Control`).

The rules every door gets the same:

- **How far away** the thing seen at a pixel is, when the command gives no depth
  (:func:`seen_at`): where the pixel's ray meets the board plane (world z = 0), distortion
  included; a ray that never meets it in front of the camera (the head looks away from the
  board) is taken ``heads.default_depth_m`` along the ray.
- **FOV-space moves** (``CenterFov``): with an active calibration, ``Center`` at that pixel of
  the calibration's image size; without one, a turn through the nominal lens of
  :mod:`pantilt_service.core.nominal` from the head's current position, whose outcome says
  ``uncalibrated`` (``Point`` and ``Center`` still need a calibration: ``NoCalibration``).
"""

from __future__ import annotations

import asyncio

import numpy as np

from . import commands as C
from . import nominal
from .angles import Angles
from .errors import NoCalibration, PanTiltError, PointingError, Superseded, UnavailableError
from .outcomes import AxisValue, PointOutcome, approach_of

FOV_IMAGE_WAIT_S = 2.0     # how long an uncalibrated FOV move waits for the camera's first image (its aspect)


def seen_at(model, pixel, pan_steps, tilt_steps, *, depth: float | None, default_depth: float):
    """(world point (3,), where its distance came from) of what ``pixel`` sees at these steps.

    ``depth`` given: that far along the ray ("given"). Else where the ray meets the board plane
    z = 0 in front of the camera ("board"), else ``default_depth`` metres along it ("default_depth").
    """
    from calibration.reposition import center_target, ray_world_at
    if depth is not None:
        return center_target(model, pixel, pan_steps, tilt_steps, depth=depth), "given"
    origin, d = ray_world_at(model, pixel, pan_steps, tilt_steps)
    # the plane is met at s = -origin_z / d_z along the ray: only in front of the camera, and not at infinity
    meets = abs(float(d[2])) > 1e-12 and -float(origin[2]) / float(d[2]) > 0
    if meets:
        return center_target(model, pixel, pan_steps, tilt_steps, plane="board"), "board"
    return center_target(model, pixel, pan_steps, tilt_steps, depth=default_depth), "default_depth"


def _plain(x):
    if isinstance(x, (np.generic,)):
        return x.item()
    return x if isinstance(x, (int, float, str, type(None))) else str(x)


class Pointing:
    """Point, Center and CenterFov handlers; :class:`Control` supplies ``service``, ``_sent``,
    ``_audit``, ``_speed_first`` and ``head_info_async``."""

    def _model(self, w):
        model = self.service.model(w.id)
        if model is None:
            raise NoCalibration(f"head {w.id} has no active calibration; run or activate one first "
                                "(POST/PUT /heads/{id}/calibration)")
        return model

    async def _solved(self, w, fn):
        """``fn()`` in a thread; the numbers of an absurd (e.g. uploaded) calibration blowing up are refused."""
        svc = self.service

        def guarded():
            try:
                return fn()
            except PanTiltError:
                raise
            except (ArithmeticError, ValueError, np.linalg.LinAlgError) as e:
                row = svc.active_calibration(w.id)
                cid = None if row is None else row["id"]
                raise PointingError(f"the active calibration {cid} of head {w.id} gives no usable answer here "
                                    f"({type(e).__name__}: {e}); its numbers may be absurd: check or recalibrate "
                                    "it") from None
        return await asyncio.get_running_loop().run_in_executor(None, guarded)

    @staticmethod
    def _current(w):
        s = w.state()
        if s.pan_steps is None or s.position_source != "unit":
            return None
        return (s.pan_steps, s.tilt_steps)

    def _known_position(self, w):
        cur = self._current(w)
        if cur is None:
            raise UnavailableError(f"head {w.id}'s position is unknown; can't tell what the pixel looks at")
        return cur

    async def _to(self, w, who, meta, pan: int, tilt: int, do_move: bool, speed, action: str, detail: dict):
        """Send the move (after its speed, if any), finishing from below (the head's ``approach_steps``);
        (superseded, speed outcome, approach) and the audit record."""
        superseded, sp, approach = False, None, None
        if do_move:
            w.check_lease(None)
            try:
                a = Angles.of(self.service, w.id)
                sp = await self._speed_first(w, a, speed)
                approach = approach_of(await self._sent(w.submit("approach_to", pan, tilt)), a)
            except Superseded:   # as for any move: accepted, then replaced by a newer one or a halt
                superseded = True
        await self._record(who, w.id, action, {**detail, "pan_steps": pan, "tilt_steps": tilt, "moved": do_move,
                                        **({"superseded": True} if superseded else {}), **(approach or {})}, meta)
        return superseded, sp, approach

    async def _go(self, w, who, meta, sol, action, detail, do_move: bool, world, outside=False, *,
                  depth_from=None, speed=None) -> PointOutcome:
        a = Angles.of(self.service, w.id)
        pan, tilt = int(sol.pan_steps), int(sol.tilt_steps)
        superseded, sp, approach = await self._to(w, who, meta, pan, tilt, do_move, speed, action,
                                        {**detail, **({"depth_from": depth_from} if depth_from else {})})
        pp = [float(x) for x in np.asarray(sol.predicted_pixel, float).ravel()[:2]]
        err = getattr(sol, "error_px", None)
        tp = getattr(sol, "target_pixel", None)
        return PointOutcome(
            accepted=True, superseded=superseded, pan=AxisValue(pan, a.deg("pan", pan)),
            tilt=AxisValue(tilt, a.deg("tilt", tilt)),
            predicted_pixel=[x if np.isfinite(x) else None for x in pp],
            error_px=None if err is None or not np.isfinite(err) else float(err),
            branch=_plain(getattr(sol, "branch", None)),
            outside_coverage=bool(getattr(sol, "outside_coverage", False)) or outside,
            world=[float(x) if np.isfinite(x) else None for x in np.asarray(world, float).ravel()],
            target_pixel=None if tp is None else [float(x) for x in np.asarray(tp, float).ravel()[:2]],
            depth_from=depth_from, speed=sp, approach=approach)

    async def _point(self, w, cmd: C.Point, who, meta) -> PointOutcome:
        from calibration.reposition import solve
        model = self._model(w)
        P = np.asarray(cmd.world, float)
        pixel = None if cmd.pixel is None else np.asarray(cmd.pixel, float)
        cur = self._current(w)
        sol = await self._solved(w, lambda: solve(model, P, pixel, current_steps=cur, limits=w.limits))
        detail = {"world": list(cmd.world), "pixel": None if cmd.pixel is None else list(cmd.pixel), "move": cmd.move}
        return await self._go(w, who, meta, sol, "point", detail, cmd.move, P)

    async def _centre_pixel(self, w, pixel, depth, do_move, who, meta, action, detail, speed=None) -> PointOutcome:
        from calibration.reposition import pixel_outside_coverage, solve
        model = self._model(w)
        cur = self._known_position(w)
        px = np.asarray(pixel, float)
        default = float(w.config.default_depth_m)

        def work():
            P, how = seen_at(model, px, cur[0], cur[1], depth=depth, default_depth=default)
            return P, how, solve(model, np.asarray(P, float), None, current_steps=cur, limits=w.limits)
        P, how, sol = await self._solved(w, work)
        # what the pixel sees is read through the distortion there, extrapolated past the views
        return await self._go(w, who, meta, sol, action, detail, do_move, P,
                              outside=bool(pixel_outside_coverage(model, px)), depth_from=how, speed=speed)

    async def _center(self, w, cmd: C.Center, who, meta) -> PointOutcome:
        detail = {"pixel": list(cmd.pixel), "depth": cmd.depth, "move": cmd.move}
        return await self._centre_pixel(w, cmd.pixel, cmd.depth, cmd.move, who, meta, "center", detail)

    async def _center_fov(self, w, cmd: C.CenterFov, who, meta) -> PointOutcome:
        detail = {"fov": [cmd.x, cmd.y], "depth": cmd.depth, "move": cmd.move}
        if self.service.model(w.id) is not None:
            size = self.head_info(w.id).image_size
            if not size:
                raise UnavailableError(f"head {w.id}'s active calibration gives no image size, so the FOV point "
                                       "names no pixel")
            u, v = nominal.fov_pixel(cmd.x, cmd.y, *size)
            return await self._centre_pixel(w, (u, v), cmd.depth, cmd.move, who, meta, "center_fov",
                                            {**detail, "pixel": [u, v]}, speed=cmd.speed)
        return await self._center_fov_nominal(w, cmd, who, meta, detail)

    async def _center_fov_nominal(self, w, cmd: C.CenterFov, who, meta, detail) -> PointOutcome:
        """No calibration: turn by the angles the nominal lens puts the point at, from where the head is."""
        a = Angles.of(self.service, w.id)
        cur = self._known_position(w)
        fov = w.config.fov_deg
        size = None
        if fov is None:   # the default lens takes the image's aspect: wait a moment for a first image
            size = (await self.head_info_async(w.id, FOV_IMAGE_WAIT_S)).image_size
        else:
            size = self.head_info(w.id).image_size
        fov = nominal.nominal_fov_deg(size, fov)
        sense_pan, sense_tilt = nominal.view_sense(w.config)
        tilt_deg = a.deg("tilt", cur[1])
        if tilt_deg is None:
            raise UnavailableError(f"head {w.id}: the tilt resolution is not known yet (the unit has not been "
                                   "reached)")
        dpan, dtilt = nominal.fov_turn(cmd.x, cmd.y, sense_tilt * tilt_deg, fov)
        pan = int(cur[0]) + sense_pan * a.dsteps("pan", dpan)
        tilt = int(cur[1]) + sense_tilt * a.dsteps("tilt", dtilt)
        w.check_target(pan, tilt)   # a turn past the limits is refused before anything is sent
        superseded, sp, approach = await self._to(w, who, meta, pan, tilt, cmd.move, cmd.speed, "center_fov",
                                        {**detail, "uncalibrated": True, "nominal_fov_deg": list(fov)})
        centre = [size[0] / 2.0, size[1] / 2.0] if size else [None, None]
        return PointOutcome(
            accepted=True, superseded=superseded, pan=AxisValue(pan, a.deg("pan", pan)),
            tilt=AxisValue(tilt, a.deg("tilt", tilt)), predicted_pixel=centre, error_px=None, branch=None,
            outside_coverage=False, world=None, uncalibrated=True,
            target_pixel=None if not size else [float(v) for v in nominal.fov_pixel(cmd.x, cmd.y, *size)],
            nominal_fov_deg=(round(fov[0], 6), round(fov[1], 6)), note=nominal.NOTE, speed=sp, approach=approach)
