"""The calibrate kind: a run that fits a calibration (spec sections 4 and 6), started by ``StartRun(kind="calibrate")``.

:func:`start` checks what the run needs before the head is leased or moved (a camera, a reachable unit,
a plan from the ranges that fits the limits, usable kept intrinsics) and hands the plan to the service,
which runs a :class:`CalibrateJob`; its procedure is :mod:`.calibration_procedure`.
"""

from __future__ import annotations

from calibration.result import jsonable

from ..errors import CalibrationCancelled, CalibrationError, ConfigError, NotFound
from .calibration_procedure import default_ranges_deg, intrinsics_size, plan_from_ranges, run_calibration
from .job import RunJob, check_result, check_runnable

NAME = "calibrate"
DEFAULT_STATIONS = 25


def start(svc, head_id: str, cmd, who: str, *, extra: dict | None = None) -> str:
    """Start a calibration run (``cmd`` a ``StartRun``) on ``head_id``; its id. Refusals raise first."""
    w = svc.worker(head_id)
    check_runnable(w)   # refused before the head is leased or moved
    default_pan, default_tilt = default_ranges_deg(w.limits, w.resolution)
    stations = DEFAULT_STATIONS if cmd.stations is None else cmd.stations
    params = {"pan_range_deg": list(cmd.pan_range_deg or default_pan),
              "tilt_range_deg": list(cmd.tilt_range_deg or default_tilt),
              "stations": stations, "activate": cmd.activate, **(extra or {})}
    if cmd.intrinsics_from is not None:
        params["intrinsics_from"] = cmd.intrinsics_from
    for k in ("settle_s", "min_corners"):
        if getattr(cmd, k) is not None:
            params[k] = getattr(cmd, k)
    try:
        plan = plan_from_ranges(tuple(params["pan_range_deg"]), tuple(params["tilt_range_deg"]), stations,
                                resolution=w.resolution)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"the plan can't be made: {e}", "stations") from None
    plan.check_limits(w.limits)   # a station outside the limits: refused now, before anything moves
    intrinsics = None
    if cmd.intrinsics_from is not None:
        intrinsics = (cmd.intrinsics_from, stored_intrinsics(svc, w, cmd.intrinsics_from))
    def make_job(service, rid, head):
        return CalibrateJob(service, rid, head, plan, cmd.activate, intrinsics, settle_s=cmd.settle_s,
                            min_corners=cmd.min_corners)
    return svc.start_run(w.id, params, who, make_job=make_job)


def stored_intrinsics(svc, w, cid: str) -> dict:
    """The stored calibration ``cid`` whose K and distortion a run keeps, refused unless usable here.

    Unknown id: NotFound, as activating one is. Another head's calibration: ConfigError (a camera moved
    to another head would have to be uploaded to it). Its image size must be the camera's: checked on a
    snapshot now when the camera answers, else by the run on its first image (the run fails naming both).
    """
    try:
        row = svc.store.get_calibration(cid)
    except NotFound as e:
        known = ", ".join(c["id"] for c in svc.store.list_calibrations(w.id)) or "none"
        raise NotFound(f"intrinsics_from: {e} (head {w.id}'s stored calibrations: {known})") from None
    if row["head"] != w.id:
        raise ConfigError(f"intrinsics_from: calibration {cid} is of head {row['head']!r}, not {w.id!r}; "
                          "keep the intrinsics of one of this head's calibrations (or upload the other one to "
                          f"this head with PUT /heads/{w.id}/calibration first)", "intrinsics_from")
    result = row["result"]
    try:   # stored before uploads were checked for plausibility, or by an older version
        check_result(result)
    except (ConfigError, CalibrationError) as e:
        raise ConfigError(f"intrinsics_from: calibration {cid}'s intrinsics can't be used: {e}",
                          "intrinsics_from") from None
    size = intrinsics_size(result)
    try:
        image = w.snapshot()
        actual = (int(image.shape[1]), int(image.shape[0]))
    except Exception:   # the camera doesn't answer now: the run checks its first image instead
        actual = None
    if actual is not None and actual != size:
        raise ConfigError(f"intrinsics_from: calibration {cid} is for {size[0]}x{size[1]} images, but head "
                          f"{w.id}'s camera gives {actual[0]}x{actual[1]}: estimate the intrinsics from the "
                          "run's views (omit intrinsics_from), or pick a calibration made at this image size",
                          "intrinsics_from")
    return result


def result(svc, run: dict) -> dict | None:
    """The run's result as GET /calibrations/{run} shows it: its calibration (section 4), once there is one."""
    return None if run["calibration"] is None else svc.store.get_calibration(run["calibration"])["result"]


class CalibrateJob(RunJob):
    """One calibration run: the plan's stations, then the fit, stored (and activated when asked)."""

    def work(self, unit, w) -> dict:
        """The run's work on the leased ``unit``; stores its outcome and returns what its "finished" event adds."""
        svc = self.service
        result = run_calibration(unit, w.camera, w.config.board, self.plan, head_id=self.head,
                                 intrinsics=None if self.intrinsics is None else self.intrinsics[1],
                                 on_event=self.on_event, cancel=self.cancel, soft_limits=w.config.limits,
                                 approach_steps=w.config.approach_steps, **self.options)
        if self.cancel.is_set():
            raise CalibrationCancelled("cancelled")
        result = jsonable(result)
        if self.intrinsics is not None:   # where K and dist came from (spec section 4: an extra field)
            result["intrinsics_from"] = self.intrinsics[0]
        result.setdefault("head", self.head)
        cid = svc.store_calibration(self.head, result, source=self.id, activate=self.activate)
        svc.store.update_run(self.id, state="succeeded", progress=1.0, calibration=cid)
        return {"calibration": cid, "activated": self.activate}

