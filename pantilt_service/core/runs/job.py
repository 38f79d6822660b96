"""The job base every run kind's job extends, and what every run needs before it starts.

A run is one :class:`RunJob` in a background thread under the head's lease. A kind (calibrate, verify,
register: one module each beside this one, listed in :mod:`.registry`) gives its ``work``; the base keeps
its state and events, releases the lease on every path, and ends it on any halt, in whatever phase.
"""

from __future__ import annotations

import logging
import threading

from calibration.result import jsonable

from ..errors import CalibrationCancelled, CalibrationError, ConfigError, PanTiltError, UnavailableError
from ..leased import OWN_HALTS, LeasedUnit, RunHalted
from ..thumbnails import station_thumbnail

log = logging.getLogger("pantilt.runs")
MAX_NESTING = 32   # a section 4 result is a few levels deep; far deeper can't even be served back (pydantic)


def check_runnable(w) -> None:
    """What every run needs before the head is leased or moved: a camera, a unit reached once."""
    if w.config.camera is None:
        raise ConfigError(f"head {w.id} has no camera configured: a calibration run needs one "
                          "(heads.camera: a snapshot URL, a stream URL or a V4L2 index)", "heads.camera")
    if w.resolution is None or w.limits is None:
        raise UnavailableError(f"head {w.id} has not been reached yet ({w.state().error}); can't plan a run")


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


def check_result(result: dict) -> None:
    """A calibration result (spec section 4) fit to be stored or kept: ConfigError/CalibrationError naming why not."""
    from calibration.result import validate_result
    if _nesting(result) > MAX_NESTING:
        raise ConfigError(f"the calibration result is nested more than {MAX_NESTING} levels deep: not a section 4 "
                          "result (nor one it could be stored and served back as)", "calibration")
    try:   # it names a missing field itself; what it didn't foresee is still a refusal, not a crash
        validate_result(result)
    except (ConfigError, CalibrationError):
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        raise ConfigError(f"not a calibration result: {e}", "calibration") from None


class RunJob:
    """One run in a background thread under the head's lease: the job base every run kind's job extends.

    A kind's job gives :meth:`work` (drive the leased unit, store the outcome, return what the
    "finished" event adds) and, when it says more at its start, :meth:`started_event`. The base keeps
    what every kind must do alike: the run's state and events, the lease released on every path (a
    database error included), and a halt from any door ending the run in whatever phase it is.
    """

    def __init__(self, service, rid: str, head: str, plan, activate: bool,
                 intrinsics: tuple[str, dict] | None = None, *, settle_s: float | None = None,
                 min_corners: int | None = None):
        self.service, self.id, self.head, self.plan, self.activate = service, rid, head, plan, activate
        self.intrinsics = intrinsics   # (calibration id, its result): keep its K and distortion
        self.options = {k: v for k, v in (("settle_s", settle_s), ("min_corners", min_corners)) if v is not None}
        self.cancel = threading.Event()
        self.shutdown = False
        self.thread: threading.Thread | None = None
        self.progress = 0.0
        self.halted: str | None = None      # the reason of the halt that ended the run (any door's)
        self.halts_from = 0                 # the head's halt count when the run began
        self._halt_phase = ""               # what the run was doing when the halt came
        self._station = 0                   # stations captured so far (the one it is at or going to: next)
        self._solving = False
        self._unit: LeasedUnit | None = None
        self._unlisten = None
        self.ended: tuple[str, str | None, bool] | None = None   # (state, error, halted) once the job is over

    @property
    def stations_planned(self) -> int | None:
        return None if self.plan is None else len(self.plan)

    def start(self) -> None:
        w = self.service.worker(self.head)
        self._unlisten = w.on_halt(self._on_halt)
        self.halts_from = w.halt_count
        self.thread = threading.Thread(target=self._run, name=f"run-{self.id}", daemon=True)
        self.thread.start()

    def _on_halt(self, reason: str) -> None:
        """From the halting thread, under the worker's lock: note it and stop the run; nothing that waits."""
        if reason in OWN_HALTS or self.halted is not None or self.cancel.is_set():
            return
        unit = self._unit
        n = self.stations_planned
        at = f"station {self._station + 1}" + (f" of {n}" if n else "")
        if self._solving:
            self._halt_phase = "while the run was solving"
        elif unit is not None and unit.moving_to is not None:
            self._halt_phase = f"during the move to {at}"
        else:
            self._halt_phase = f"while the head rested at {at}"
        self.halted = reason
        self.cancel.set()

    def _emit(self, event: dict) -> None:
        store = self.service.store
        seq = store.add_run_event(self.id, event)
        if "progress" in event and isinstance(event["progress"], (int, float)):
            self.progress = float(event["progress"])
            store.update_run(self.id, progress=self.progress)
        self.service.bus.publish({"type": "calibration", "head": self.head, "run": self.id, "seq": seq,
                                  "event": event})

    def on_event(self, event: dict) -> None:
        kind = event.get("type")
        if kind in ("station", "skipped"):
            self._station = int(event.get("index", self._station)) + 1
        elif kind in ("solving", "verifying"):
            self._solving = True
        clean = jsonable({k: v for k, v in event.items() if k not in ("image", "detection")})
        if kind == "skipped":
            clean["rejected"] = True   # its image is kept too: the operator sees why (its "reason")
        if kind in ("station", "skipped") and event.get("image") is not None:
            try:
                jpeg = station_thumbnail(event["image"], event.get("detection"), self.service.worker(self.head)
                                         .config.board)
                self.service.store.put_station_image(self.id, int(event.get("index", 0)), jpeg)
                clean["image_url"] = f"/api/v1/calibrations/{self.id}/stations/{int(event.get('index', 0))}/image"
            except Exception:
                log.exception("run %s: station thumbnail failed", self.id)
        self._emit(clean)
        if self.halted is not None and kind in ("solving", "verifying"):
            # the solve has no moves to refuse: its progress reports are where it stops
            raise RunHalted(f"halted {self._halt_phase}")

    def started_event(self) -> dict:
        """The run's first event (a kind adds what it starts from)."""
        return {"type": "started", "progress": 0.0}

    def work(self, unit, w) -> dict:
        """The run's work on the leased ``unit`` (each kind's own); stores its outcome and returns what its
        "finished" event adds."""
        raise NotImplementedError

    def _run(self) -> None:
        w = self.service.worker(self.head)
        try:
            try:
                self.service.store.update_run(self.id, state="running")
                self._emit(self.started_event())
                self._unit = LeasedUnit(w, self.id, self.cancel, halts_from=self.halts_from)
                finished = self.work(self._unit, w)
                self.ended = ("succeeded", None, False)
                self.service.store.update_run(self.id, state="succeeded", progress=1.0)
                self._emit({"type": "finished", "state": "succeeded", "progress": 1.0, **finished})
            except BaseException as e:
                self._end(e)
        finally:   # whatever failed above (the database too), the head is the operators' again
            if self._unlisten is not None:
                self._unlisten()
            w.release(self.id)

    def _end(self, e: BaseException) -> None:
        """Record how the run ended: interrupted (the service stopped), halted, cancelled or failed."""
        halted = self.halted is not None and not self.shutdown
        cancelled = self.cancel.is_set() or isinstance(e, CalibrationCancelled)
        if not cancelled and not isinstance(e, PanTiltError):
            log.error("run %s failed", self.id, exc_info=e)
        state = "interrupted" if self.shutdown else "cancelled" if cancelled else "failed"
        if self.shutdown:
            msg = "the service stopped during the run"
        elif halted:
            msg = (f"halted ({self.halted}) {self._halt_phase}: the run ends there and stores nothing; the head "
                   "stays where the halt left it (start a new run to calibrate)")
        else:
            msg = "cancelled" if cancelled else (str(e) or type(e).__name__)
        self.ended = (state, msg, halted)
        try:
            self.service.store.update_run(self.id, state=state, error=msg, halted=halted)
        except Exception:
            log.exception("run %s: its end (%s) could not be stored", self.id, state)
        try:
            self._emit({"type": "finished", "state": state, "error": msg, "halted": halted})
        except Exception:
            log.exception("run %s: its finished event could not be stored", self.id)
