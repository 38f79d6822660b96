"""The service's wiring: heads (one worker each), the event bus, the store, calibrations and runs."""

from __future__ import annotations

import logging
import threading
from typing import Any

from pantilt_service.config import Config

from .errors import BusyError, NotFound, PanTiltError, UnavailableError
from .events import EventBus
from .ports import Store
from .worker import HeadWorker

log = logging.getLogger("pantilt.runs")


class Service:
    """Heads, runs, store and events for one app."""

    def __init__(self, config: Config, store: Store, *, metrics=None, unit_factory=None, camera_factory=None,
                 stop_found_moving: bool = True):
        self.config = config
        self.store = store
        self.metrics = metrics
        self.bus = EventBus()
        self.workers: dict[str, HeadWorker] = {
            h.id: HeadWorker(h, self.bus, metrics=metrics, unit_factory=unit_factory, camera_factory=camera_factory,
                             stop_found_moving=stop_found_moving)
            for h in config.heads}
        self.runs: dict = {}   # run id -> its job (a runs.job.RunJob)
        self._runs_lock = threading.Lock()
        self._active: dict[str, dict | None] = {}
        self._models: dict[str, Any] = {}
        from .retention import Retention
        from .scheduler import Scheduler
        from .runs.verify import Verifications
        self.verifications = Verifications(self)
        self.scheduler = Scheduler(self)
        self.retention = Retention(store, config.retention)

    def start(self) -> None:
        for w in self.workers.values():
            w.start()
        self.verifications.refresh_gauges()
        self.scheduler.start()
        self.retention.start()

    def stop(self) -> None:
        self.scheduler.stop()
        self.retention.stop()
        for job in list(self.runs.values()):
            job.shutdown = True     # recorded as interrupted, as a crash would leave it
            job.cancel.set()
        for job in list(self.runs.values()):
            if job.thread is not None:
                job.thread.join(5.0)
        for w in self.workers.values():
            w.stop()

    def worker(self, head_id: str) -> HeadWorker:
        try:
            return self.workers[head_id]
        except KeyError:
            known = ", ".join(self.workers) or "none"
            raise NotFound(f"no head {head_id!r} (known: {known})") from None

    # -- calibrations -----------------------------------------------------------------------------
    def active_calibration(self, head_id: str) -> dict | None:
        """The head's active calibration row ({"id", "result", ...}), cached in memory."""
        if head_id not in self._active:
            self._active[head_id] = self.store.active_calibration(head_id)
        return self._active[head_id]

    def activate(self, head_id: str, cid: str) -> dict:
        row = self.store.activate_calibration(head_id, cid)
        self._active[head_id] = row
        self._models.pop(head_id, None)
        self.bus.publish({"type": "calibration", "head": head_id, "event": "activated", "calibration": cid})
        return row

    def store_calibration(self, head_id: str, result: dict, *, source: str, activate: bool) -> str:
        cid = self.store.add_calibration(head_id, result, source=source, activate=activate)
        if activate:
            self._active.pop(head_id, None)
            self._models.pop(head_id, None)
            self.bus.publish({"type": "calibration", "head": head_id, "event": "activated", "calibration": cid})
        return cid

    def model(self, head_id: str):
        """The active calibration's ``HeadModel``; None without one."""
        row = self.active_calibration(head_id)
        if row is None:
            return None
        # cached with the calibration's id (an activation racing this read can't leave a stale model) and
        # the unit's resolution (a unit put in another step mode counts the same angles in other steps)
        resolution = self.worker(head_id).resolution
        key = (row["id"], resolution)
        cached = self._models.get(head_id)
        if cached is None or cached[0] != key:
            from calibration.result import at_resolution, model_from_result
            cached = self._models[head_id] = (key, model_from_result(at_resolution(row["result"], resolution)))
        return cached[1]

    def scales(self, head_id: str) -> tuple[tuple[float, float], tuple[float, float], str]:
        """((pan_scale, pan_offset), (tilt_scale, tilt_offset)) radians, and where they come from."""
        row = self.active_calibration(head_id)
        if row is not None:
            from calibration.result import at_resolution
            r = at_resolution(row["result"], self.worker(head_id).resolution)
            try:
                return ((float(r["pan"]["scale"]), float(r["pan"].get("offset", 0.0))),
                        (float(r["tilt"]["scale"]), float(r["tilt"].get("offset", 0.0))), "calibration")
            except (KeyError, TypeError, ValueError):
                pass
        res = self.worker(head_id).resolution
        if res is None:
            return (None, 0.0), (None, 0.0), "none"
        return (res.pan, 0.0), (res.tilt, 0.0), "nominal"

    # -- runs ---------------------------------------------------------------------------------------
    def start_run(self, head_id: str, params: dict, who: str, *, make_job) -> str:
        """Lease the head to a new run and start the job ``make_job(service, run_id, head_id)`` builds (a kind's
        :class:`~pantilt_service.core.runs.job.RunJob`); the run's id."""
        w = self.worker(head_id)
        with self._runs_lock:
            for job in self.runs.values():
                if job.head == head_id and job.thread is not None and job.thread.is_alive():
                    raise BusyError(f"head {head_id} already has calibration run {job.id} going")
            if w.leased_by is not None:
                raise BusyError(f"head {head_id} is in use by {w.leased_by}")
            if not w.state().connected:
                raise UnavailableError(f"head {head_id} is not connected ({w.state().error})")
            rid = self.store.create_run(head_id, params, who)
            w.lease(rid)
            try:
                job = make_job(self, rid, head_id)
                self.runs[rid] = job
                job.start()
            except BaseException as e:   # the job never ran: its lease must not outlive it
                self.runs.pop(rid, None)
                w.release(rid)
                try:
                    self.store.update_run(rid, state="failed", error=f"the run could not start: {e}")
                except Exception:
                    log.exception("run %s: its failure to start could not be stored", rid)
                raise
        return rid

    def cancel_run(self, rid: str) -> dict:
        run = self.store.get_run(rid)
        job = self.runs.get(rid)
        if job is None or run["state"] not in ("queued", "running") or job.ended is not None:
            raise BusyError(f"run {rid} is {run['state']}; only a queued or running run can be cancelled")
        job.cancel.set()
        try:
            self.worker(job.head).halt("cancel")
        except PanTiltError:
            pass
        return run
