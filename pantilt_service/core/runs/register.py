"""Registration runs (``StartRun(kind="register")``): re-tie a moved head to the board as it lies now.

The run keeps the active calibration's lens, step maps and T8 and re-estimates T_base_world alone
(:mod:`calibration.registration`) from a few stations: the first where the head stands (the operator
has it looking at the board), else where the active calibration last saw the board; the rest put the
board across the image as that first station's provisional T6 predicts. The result is the active
calibration with the new T6 and ``"registered_from": <its id>``, stored, and activated when asked.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from calibration.errors import CalibrationError, ConfigError, PanTiltError
from calibration.registration import check_station_count, plan_registration, register, registered_result
from calibration.result import jsonable, model_from_result, validate_result

from ..errors import CalibrationCancelled, NoCalibration, UnavailableError
from ..guard import narrow_limits
from .approach import FromBelow
from .job import RunJob, check_result

NAME = "register"
#: Fraction of the progress bar spent moving and capturing.
CAPTURE_SHARE = 0.9
SETTLE_S, MIN_CORNERS = 0.3, 12


def start_registration(svc, head_id: str, cmd, who: str, *, extra: dict | None = None) -> str:
    """Start a registration run on ``head_id``; its id. Refused (nothing leased or moved) without a camera,
    an unreached unit, an active calibration, or with options a registration doesn't take."""
    w = svc.worker(head_id)
    if w.config.camera is None:
        raise ConfigError(f"head {w.id} has no camera configured: a registration run needs one "
                          "(heads.camera: a snapshot URL, a stream URL or a V4L2 index)", "heads.camera")
    for name in ("pan_range_deg", "tilt_range_deg", "intrinsics_from"):
        if getattr(cmd, name) is not None:
            raise ConfigError(f"a registration run takes no {name}: it keeps the active calibration and plans its "
                              "stations where the board is seen", name)
    if w.resolution is None or w.limits is None:
        raise UnavailableError(f"head {w.id} has not been reached yet ({w.state().error}); can't plan a run")
    active = svc.active_calibration(w.id)
    if active is None:
        raise NoCalibration(f"head {w.id} has no active calibration to register: calibrate it first "
                            f"(POST /heads/{w.id}/calibrations)")
    check_result(active["result"])
    stations = check_station_count(cmd.stations)
    params = {"kind": "register", "stations": stations, "activate": cmd.activate, "registered_from": active["id"],
              **(extra or {})}
    for k in ("settle_s", "min_corners"):
        if getattr(cmd, k) is not None:
            params[k] = getattr(cmd, k)

    def make_job(service, rid, _head_id):
        return RegistrationJob(service, rid, w.id, active["id"], active["result"], stations, cmd.activate,
                               settle_s=SETTLE_S if cmd.settle_s is None else cmd.settle_s,
                               min_corners=MIN_CORNERS if cmd.min_corners is None else cmd.min_corners)
    return svc.start_run(w.id, params, who, make_job=make_job)


def result(svc, run: dict) -> dict | None:
    """The run's result: the registered calibration (section 4 with ``registration``), once stored."""
    return None if run["calibration"] is None else svc.store.get_calibration(run["calibration"])["result"]


class RegistrationJob(RunJob):
    """One registration run in a background thread (events, cancel and lease as a calibration run's)."""

    def __init__(self, service, rid: str, head: str, from_id: str, from_result: dict, stations: int,
                 activate: bool, *, settle_s: float, min_corners: int):
        super().__init__(service, rid, head, None, activate)
        self.from_id, self.from_result, self.n = from_id, from_result, stations
        self.settle_s, self.min_corners = float(settle_s), int(min_corners)
        self.mover = None   # the stations reached from below, as the calibration saw its own (.approach)

    def _capture(self, unit, w, index: int, ps: int, ts: int):
        """Move to (ps, ts), settle, take an image and detect the board; the Station, or None when too few corners."""
        from calibration.board import detect
        from calibration.solve import Station
        if self.cancel.is_set():
            raise CalibrationCancelled("cancelled")
        if self.mover is None or self.mover.unit is not unit:
            self.mover = FromBelow(unit, w.config.approach_steps, unit.limits(), 120.0)
        pos = self.mover.go(ps, ts)
        if abs(pos[0] - ps) > 1 or abs(pos[1] - ts) > 1:
            raise CalibrationError(f"station {index}: the head stopped at ({pos[0]}, {pos[1]}) instead of ({ps}, {ts})")
        if self.settle_s > 0 and self.cancel.wait(self.settle_s):
            raise CalibrationCancelled("cancelled")
        try:
            image = np.asarray(w.camera.snapshot())
        except (PanTiltError, OSError) as e:
            raise CalibrationError(f"station {index}: no image from the camera ({e}): check the camera source") from e
        det = detect(image, w.config.board)
        event = {"index": index, "pan_steps": int(ps), "tilt_steps": int(ts), "corners": int(len(det.ids)),
                 "progress": CAPTURE_SHARE * (index + 1) / (self.n + 1), "image": image, "detection": det}
        if len(det.ids) < self.min_corners:
            self.on_event({"type": "skipped", **event,
                           "reason": f"{len(det.ids)} board corners seen, fewer than {self.min_corners}"})
            return None
        self.on_event({"type": "station", **event})
        return Station(int(ps), int(ts), det)

    def _stations(self, unit, w, model, limits):
        """The first station (where the head stands, else where the calibration saw the board), then the plan."""
        pan_lim, tilt_lim = limits.pan, limits.tilt
        here = unit.position()
        first = self._capture(unit, w, 0, int(here[0]), int(here[1]))
        tried = [(int(here[0]), int(here[1]))]
        index = 1
        if first is None:
            try:
                nominal = plan_registration(model, w.config.board, 1, pan_limits=pan_lim, tilt_limits=tilt_lim)[0]
            except CalibrationError:
                nominal = None
            if nominal is not None and nominal not in tried:
                first = self._capture(unit, w, index, *nominal)
                tried.append(nominal)
                index += 1
        if first is None:
            raise CalibrationError(
                f"the board is not in view at ({tried[0][0]}, {tried[0][1]}) steps"
                + (f" nor where the calibration last saw it ({tried[1][0]}, {tried[1][1]})" if len(tried) > 1 else "")
                + f" (fewer than {self.min_corners} corners): point the head at the board and start again")
        provisional = register(model, [first], min_stations=1).model
        plan = plan_registration(provisional, w.config.board, self.n - 1, pan_limits=pan_lim, tilt_limits=tilt_lim)
        stations = [first]
        for ps, ts in plan:
            s = self._capture(unit, w, index, ps, ts)
            index += 1
            if s is not None:
                stations.append(s)
        return stations, tried + list(plan)

    @property
    def stations_planned(self) -> int:
        return self.n

    def started_event(self) -> dict:
        return {"type": "started", "progress": 0.0, "kind": "register", "registered_from": self.from_id}

    def work(self, unit, w) -> dict:
        t0 = time.monotonic()
        model = model_from_result(self.from_result)
        limits = narrow_limits(unit.limits(), w.config.limits)
        stations, visited = self._stations(unit, w, model, limits)
        self.on_event({"type": "solving", "progress": CAPTURE_SHARE,
                       "message": f"registering from {len(stations)} stations"})
        reg = register(model, stations)
        result = jsonable(registered_result(self.from_result, reg, registered_from=self.from_id))
        result["head"] = self.head
        result["registration"].update({"visited": [list(s) for s in visited],
                                       "duration_s": round(time.monotonic() - t0, 3)})
        try:
            validate_result(result)
        except ConfigError as e:
            raise CalibrationError(f"the registration gave an implausible T_base_world: {e}") from None
        if self.cancel.is_set():
            raise CalibrationCancelled("cancelled")
        cid = self.service.store_calibration(self.head, result, source=self.id, activate=self.activate)
        self.service.store.update_run(self.id, state="succeeded", progress=1.0, calibration=cid)
        return {"calibration": cid, "activated": self.activate, "rms_px": reg.rms_px, "moved_deg": reg.moved_deg,
                "moved_m": reg.moved_m}


# -- several heads at once -----------------------------------------------------------------

@dataclass(frozen=True)
class HeadRegistration:
    """One head's part of a ``Register``: its run (RunOut), or why it was refused."""
    head: str
    run: dict | None = None
    error: str | None = None
    detail: str | None = None

    def as_dict(self) -> dict:
        return {"head": self.head, "accepted": self.run is not None, "run": self.run, "error": self.error,
                "detail": self.detail}


@dataclass(frozen=True)
class RegistrationsOutcome:
    heads: tuple[HeadRegistration, ...]

    def as_dict(self) -> dict:
        return {"heads": [h.as_dict() for h in self.heads]}


async def register_heads(control, cmd, who, meta) -> RegistrationsOutcome:
    """Start a registration run on every head of ``cmd`` (a ``Register``): each head as one ``StartRun``
    (its own role, lease and refusals); an unknown head refuses the whole command before any run starts."""
    import asyncio

    from ..errors import error_kind
    for h in cmd.heads:
        control.service.worker(h)        # NotFound before any head is leased
    run = cmd.run()

    async def one(head):
        try:
            return HeadRegistration(head, (await control.execute(head, run, who, meta)).as_dict())
        except PanTiltError as e:
            return HeadRegistration(head, None, error_kind(e), str(e) or type(e).__name__)
    return RegistrationsOutcome(tuple(await asyncio.gather(*(one(h) for h in cmd.heads))))
