"""Verification runs in the service: start one, run it under the head's lease, record what it found.

A verification (``StartRun(kind="verify")``, spec section 8) checks a stored calibration (the active
one by default) at 5-9 stations planned from it (:func:`calibration.verify.plan_verification`),
fitting nothing; the run is stored like any run, with its events, and its result in the
``verifications`` table. Each verification of the head's active calibration sets the head's
``verification`` summary (``GET /heads/{id}``), the Prometheus gauges and a ``verification`` event.

The board-free check (:mod:`calibration.rotation_check`) rides along when asked (``board_free``) or when
no board is in view: views of the scene at :func:`~calibration.rotation_check.check_steps` about a
pose turned a quarter turn in pan from the board, compared with a baseline of the same views. The
baseline is taken by the first board-free verification of a calibration that the board finds ``ok``.
"""

from __future__ import annotations

import logging
import math
import threading

import cv2
import numpy as np

from calibration.result import at_resolution, jsonable, model_from_result

from ..errors import CalibrationCancelled, CalibrationError, ConfigError, NoCalibration
from .job import RunJob, check_runnable

NAME = "verify"
log = logging.getLogger("pantilt.verification")

DEFAULT_STATIONS = 7
DEFAULT_DRIFT_PX = 1.0
#: a dead-band measurement turns back at least this far on each side of its station (degrees)
BACKLASH_PROBE_DEG = 0.5
#: verifications looked through for the head's earlier dead band
BACKLASH_HISTORY = 200
#: the board-free check's centre: this far in pan from the pose that centres the board
BOARD_FREE_TURN_RAD = math.pi / 2


def default_drift_px(svc, head_id: str) -> float:
    """The head's threshold: its first verify schedule's drift_px, else 1 px (spec section 7)."""
    for s in svc.scheduler.schedules(head_id):
        if s.kind == "verify":
            return s.drift_px
    return DEFAULT_DRIFT_PX


def limits_range(w) -> dict:
    return {"pan": tuple(w.limits.pan), "tilt": tuple(w.limits.tilt)}


def calibration_to_verify(svc, w, cid: str | None) -> dict:
    """The stored calibration row a verification checks: ``cid`` (of this head), or the active one."""
    if cid is None:
        row = svc.active_calibration(w.id)
        if row is None:
            raise NoCalibration(f"head {w.id} has no active calibration to verify; run or activate one first "
                                f"(POST /heads/{w.id}/calibrations, PUT /heads/{w.id}/calibration)")
        return row
    row = svc.store.get_calibration(cid)
    if row["head"] != w.id:
        raise ConfigError(f"calibration {cid} is of head {row['head']!r}, not {w.id!r}", "calibration")
    return row


def start_verification(svc, head_id: str, cmd, who: str, *, extra: dict | None = None,
                       stations_at: list | None = None) -> str:
    """Start a verification run (``cmd`` a ``StartRun`` of kind "verify"); its id. Refusals raise first.

    ``stations_at``: visit these (pan_steps, tilt_steps) instead of a plan from the calibration (a scheduled
    recalibration checks the new calibration where the drifted one was checked, so the two compare).
    """
    from calibration.verify import plan_verification
    w = svc.worker(head_id)
    check_runnable(w)
    row = calibration_to_verify(svc, w, cmd.calibration)
    try:
        model = model_from_result(at_resolution(row["result"], w.resolution))
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ConfigError(f"calibration {row['id']} can't be used: {e}", "calibration") from None
    stations = DEFAULT_STATIONS if cmd.stations is None else cmd.stations
    # ConfigError naming "stations" outside 5..9; CalibrationError when the board is in no view
    if stations_at is not None:
        plan = [(int(p), int(t)) for p, t in stations_at]
        stations = len(plan)
        for p, t in plan:
            w.check_target(p, t)   # LimitError before anything moves
    else:
        plan = plan_verification(model, w.config.board, stations, pan_limits=w.limits.pan,
                                 tilt_limits=w.limits.tilt)
    drift_px = cmd.drift_px if cmd.drift_px is not None else default_drift_px(svc, w.id)
    params = {"kind": "verify", "stations": stations, "calibration": row["id"], "drift_px": drift_px,
              "board_free": bool(cmd.board_free), **(extra or {})}
    for k in ("settle_s", "min_corners"):
        if getattr(cmd, k) is not None:
            params[k] = getattr(cmd, k)
    options = {k: v for k, v in (("settle_s", cmd.settle_s), ("min_corners", cmd.min_corners)) if v is not None}

    def job(service, rid, head):
        return VerifyJob(service, rid, head, calibration=row, plan=plan, drift_px=drift_px,
                         board_free=bool(cmd.board_free), options=options)
    return svc.start_run(w.id, params, who, make_job=job)


def result(svc, run: dict) -> dict | None:
    """The run's result as GET /calibrations/{run} shows it: spec section 8's, once it is stored."""
    row = svc.store.run_verification(run["id"])
    return None if row is None else row["result"]


def stations_of(result: dict) -> list[tuple[int, int]]:
    """Where a verification looked (every station it visited, in order)."""
    return [(int(r["pan_steps"]), int(r["tilt_steps"])) for r in result.get("stations_detail") or []]


def median_on_common_stations(new: dict, old: dict) -> tuple[float, float, int] | None:
    """(new median, old median, stations): the medians of the per-station pointing errors over the stations both
    verifications used; None when they share fewer than three (their medians would not compare)."""
    def used(result):
        return {(int(r["pan_steps"]), int(r["tilt_steps"])): float(r["pointing_median_px"])
                for r in result.get("stations_detail") or [] if r.get("used") and r.get("pointing_median_px") is not None}
    a, b = used(new), used(old)
    common = sorted(set(a) & set(b))
    if len(common) < 3:
        return None
    return (float(np.median([a[k] for k in common])), float(np.median([b[k] for k in common])), len(common))


def activation_refusal(result: dict | None, *, intrinsics_of: dict | None = None) -> str | None:
    """Why a scheduled recalibration's calibration must not replace the active one, or None: its model check,
    and the coverage of the detections its lens model rests on: its own, or, when it kept the intrinsics of
    another calibration (``intrinsics_of``, that calibration's result), that one's."""
    check = (result or {}).get("model_check") or {}
    if not check.get("ok", True):
        return f"its model check failed ({check.get('message') or check})"
    lens = check if (result or {}).get("intrinsics_from") is None or intrinsics_of is None else \
        (intrinsics_of.get("model_check") or {})
    if lens.get("coverage_ok") is False:
        whose = "its detections don't" if lens is check else "the detections of the calibration whose lens it kept don't"
        return f"{whose} cover the image ({lens.get('coverage_message') or 'coverage check failed'})"
    return None


class VerifyJob(RunJob):
    """One verification run in a background thread (a :class:`RunJob` whose work fits nothing)."""

    def __init__(self, service, rid: str, head: str, *, calibration: dict, plan, drift_px: float, board_free: bool,
                 options: dict):
        super().__init__(service, rid, head, plan, activate=False)
        self.calibration, self.drift_px, self.board_free = calibration, drift_px, board_free
        self.options = options

    def work(self, unit, w) -> dict:
        from .verification_procedure import run_verification
        svc, cid = self.service, self.calibration["id"]
        cal = self.calibration["result"]
        result, no_board = run_verification(unit, w.camera, w.config.board, cal, self.plan, calibration_id=cid,
                                            drift_px=self.drift_px, range_steps=limits_range(w),
                                            on_event=self.on_event, cancel=self.cancel, allow_no_board=True,
                                            approach_steps=w.config.approach_steps, **self.options)
        bf = None
        if self.board_free or result is None:
            bf = self._board_free(unit, w, result, no_board)
        if self.cancel.is_set():
            raise CalibrationCancelled("cancelled")
        if result is None:   # no board in view: the board-free check gives the verdict
            result = {"kind": "verify", "calibration": cid, "stations": 0, "pointing_error_px": None,
                      "reprojection_rms_px": None, "drift": None, "verdict": bf["verdict"], "method": "board_free",
                      "reasons": list(bf.get("reasons", [])), "drift_px": self.drift_px,
                      "message": f"no board in view ({no_board}); board-free check: {bf['message']}"}
        else:
            result["method"] = "board"
        if bf is not None:
            result["board_free"] = bf
        if result["method"] == "board" and w.config.approach_steps is not None:   # a head whose play is managed
            result["backlash"] = self._backlash(unit, w)
            if result["backlash"].get("grown") or result["backlash"].get("covered") is False:
                result["message"] = f"{result['message']}; backlash: {result['backlash']['message']}"
        if self.cancel.is_set():
            raise CalibrationCancelled("cancelled")
        result = jsonable(result)
        svc.store.add_verification(self.id, self.head, cid, result)
        svc.verifications.recorded(self.head, self.id, cid, result)
        median = (result.get("pointing_error_px") or {}).get("median")
        self._emit({"type": "done", "progress": 1.0, "verdict": result["verdict"], "median_px": median,
                    "message": result.get("message")})
        return {"verdict": result["verdict"], "median_px": median, "verified": cid}

    # -- backlash --------------------------------------------------------------------------------------
    def _backlash(self, unit, w) -> dict:
        """The dead band at the first station (the board centred), approached from both sides, judged against the
        head's earlier figure (:func:`backlash_reference`); {"measured": False, "message"} when it can't be read."""
        from calibration.verify import backlash_finding, dead_band
        from .verification_procedure import capture_both_sides
        model = model_from_result(at_resolution(self.calibration["result"], w.resolution))
        approach = w.config.approach_steps
        station = tuple(int(v) for v in self.plan[0])
        try:
            below, above = capture_both_sides(unit, w.camera, w.config.board, station,
                                              probe_excursion(model, approach), w.limits, cancel=self.cancel,
                                              settle_s=self.options.get("settle_s", 0.3))
            band = dead_band(model, below, above, *station)
        except CalibrationCancelled:
            raise
        except CalibrationError as e:
            return {"measured": False, "message": str(e)}
        reference = backlash_reference(self.service, self.head, self.calibration["id"])
        return {"measured": True, **backlash_finding(band, reference, growth_deg=w.config.backlash_growth_deg,
                                                     approach_steps=approach)}

    # -- the board-free check ------------------------------------------------------------------------
    def _board_free(self, unit, w, board_result, no_board) -> dict:
        """Compare views now with the calibration's baseline; without one, take it (when the board says ok)."""
        from calibration.rotation_check import View, check_steps, rotation_change, rotation_check
        from .verification_procedure import capture_views
        svc, cid = self.service, self.calibration["id"]
        model = model_from_result(at_resolution(self.calibration["result"], w.resolution))
        stored = svc.store.get_baseline(cid)
        opts = {"settle_s": self.options.get("settle_s", 0.3), "approach_steps": w.config.approach_steps}
        if stored is None:
            if board_result is None:
                raise CalibrationError(f"{no_board}; and calibration {cid} has no board-free baseline to compare views "
                                       "of the scene with (a verification with board_free true takes one while the "
                                       "board is in view and the calibration holds)")
            if board_result["verdict"] != "ok":
                return {"verdict": None, "baseline_taken": False,
                        "message": "no baseline for the board-free check: it is taken only while the board says the "
                                   "calibration holds"}
            steps = check_steps(model, self._centre(model, w), pan_limits=w.limits.pan, tilt_limits=w.limits.tilt)
            views = capture_views(unit, w.camera, steps, on_event=self.on_event, cancel=self.cancel, **opts)
            base = rotation_check(model, [(views[0], v) for v in views[1:]], drift_px=self.drift_px,
                                  range_steps=limits_range(w),
                                  uncertainty=self.calibration["result"].get("uncertainty"))
            base = jsonable({**base, "steps": [list(s) for s in steps]})
            ok, png = cv2.imencode(".png", views[0].image)
            svc.store.put_baseline(cid, self.id, base, [png.tobytes()])
            return {"verdict": None, "baseline_taken": True, "steps": base["steps"],
                    "drift": base["drift"], "drift_std": base["drift_std"],
                    "message": f"board-free baseline taken: {len(steps)} views about pan {steps[0][0]}, "
                               f"tilt {steps[0][1]} steps"}
        baseline, images = stored
        steps = [tuple(s) for s in baseline["steps"]]
        ref_image = cv2.imdecode(np.frombuffer(images[0], np.uint8), cv2.IMREAD_UNCHANGED)
        reference = View(ref_image, int(steps[0][0]), int(steps[0][1]))
        views = capture_views(unit, w.camera, steps, on_event=self.on_event, cancel=self.cancel, **opts)
        r = rotation_change(model, reference, views, baseline, drift_px=self.drift_px, range_steps=limits_range(w))
        return {"verdict": r["verdict"], "baseline_taken": False, "baseline": baseline.get("run"),
                "change": r["change"], "change_std": r["change_std"], "significant": r["significant"],
                "implied_px": r["implied_px"], "reasons": r["reasons"], "message": r["message"],
                "pairs": len(r["now"]["pairs"])}

    def _centre(self, model, w) -> tuple[int, int]:
        """A pose looking away from the board: the first station's turned a quarter turn in pan, to the side the
        pan limits leave room on (the board's parallax would spoil the rotation between views)."""
        p0, t0 = self.plan[0]
        turn = int(round(BOARD_FREE_TURN_RAD / abs(model.pan_scale)))
        lo, hi = w.limits.pan
        p = p0 + turn if hi - p0 >= p0 - lo else p0 - turn
        return int(np.clip(p, lo, hi)), int(t0)


def probe_excursion(model, approach_steps) -> tuple[int, int]:
    """How far (pan, tilt steps) a dead-band measurement turns back on each side: ``BACKLASH_PROBE_DEG``, and at
    least twice the head's approach (a band grown past the approach is still measured whole)."""
    out = []
    for i, scale in enumerate((model.pan_scale, model.tilt_scale)):
        probe = int(math.ceil(math.radians(BACKLASH_PROBE_DEG) / abs(scale)))
        out.append(max(probe, 2 * int(approach_steps[i]) if approach_steps is not None else 0))
    return tuple(out)


def backlash_reference(svc, head_id: str, cid: str) -> dict | None:
    """The head's earlier dead band to compare with: the first one measured while calibration ``cid`` was verified
    (the head as it was calibrated), else the latest of any calibration; None before the first."""
    latest = first = None
    for row in svc.store.list_verifications(head_id, limit=BACKLASH_HISTORY, with_result=True):
        band = (row.get("result") or {}).get("backlash") or {}
        if not band.get("measured"):
            continue
        figure = {"run": row["run"], "pan_deg": band["pan_deg"], "tilt_deg": band["tilt_deg"]}
        latest = latest or figure
        if row["calibration"] == cid:
            first = figure     # newest first: the last one seen is the first measured
    return first or latest


class Verifications:
    """The head's last verification of its active calibration: ``GET /heads/{id}``'s ``verification`` and the gauges."""

    def __init__(self, service):
        self.service = service
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[str | None, dict | None]] = {}

    def latest(self, head_id: str) -> dict | None:
        """{"verdict", "median_px", "time", "run", "calibration", "drift_px", "message"} or None."""
        row = self.service.active_calibration(head_id)
        cid = None if row is None else row["id"]
        with self._lock:
            cached = self._latest.get(head_id)
        if cached is not None and cached[0] == cid:
            return cached[1]
        summary = None
        if cid is not None:
            rows = self.service.store.list_verifications(head_id, limit=1, calibration=cid, with_result=True)
            if rows:
                summary = _summary(rows[0], rows[0]["result"])
        with self._lock:
            self._latest[head_id] = (cid, summary)
        self._gauge(head_id, summary)
        return summary

    def recorded(self, head_id: str, rid: str, cid: str, result: dict) -> None:
        row = self.service.active_calibration(head_id)
        active = row is not None and row["id"] == cid
        summary = _summary({"run": rid, "time": None, "calibration": cid}, result)
        if active:
            with self._lock:
                self._latest[head_id] = (cid, summary)
            self._gauge(head_id, summary)
        ev = {"type": "verification", "head": head_id, "run": rid, "calibration": cid, "active": active,
              **{k: summary[k] for k in ("verdict", "median_px", "max_px", "message", "method")},
              "drift": result.get("drift")}
        if isinstance(result.get("backlash"), dict) and result["backlash"].get("measured"):
            bl = result["backlash"]
            ev["backlash"] = {k: bl.get(k) for k in ("pan_deg", "tilt_deg", "grown", "covered", "message")}
        if isinstance(result.get("board_free"), dict):
            bf = result["board_free"]
            ev["board_free"] = {k: bf.get(k) for k in ("verdict", "change", "baseline_taken", "message")}
        self.service.bus.publish(ev)

    def refresh_gauges(self) -> None:
        for h in self.service.workers:
            self.latest(h)

    def _gauge(self, head_id: str, summary: dict | None) -> None:
        metrics = getattr(self.service, "metrics", None)
        gauge = getattr(metrics, "verification_error", None)
        if gauge is None:
            return
        if summary is None or summary.get("median_px") is None:
            gauge.labels(head_id).set(float("nan"))
            metrics.verification_drifted.labels(head_id).set(float("nan"))
            return
        gauge.labels(head_id).set(summary["median_px"])
        metrics.verification_drifted.labels(head_id).set(1.0 if summary["verdict"] == "drifted" else 0.0)


def _summary(row: dict, result: dict) -> dict:
    from ..ports import now_iso
    pe = result.get("pointing_error_px") or {}
    return {"verdict": result.get("verdict"), "median_px": pe.get("median"), "max_px": pe.get("max"),
            "time": row.get("time") or now_iso(), "run": row.get("run"), "calibration": row.get("calibration"),
            "drift_px": result.get("drift_px"), "message": result.get("message"), "method": result.get("method")}
