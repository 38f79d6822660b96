"""A schedule's chain of runs, after its first: what the scheduler does with what a run found.

- verify, ``on_drift = "notify"``: the verification's event and gauges (core/runs/verify.py) and a
  ``drift`` event;
- verify, ``on_drift = "recalibrate"``, or a ``calibrate`` schedule: a calibration run keeping the active
  calibration's intrinsics (not activated), then a verification of the new calibration at the drifted
  one's stations; the new one is activated only when its model and coverage checks pass and its median
  pointing error on the stations both used is lower; otherwise the old one stays and a ``recalibration``
  event says why. A halt of the head since the chain began ends it before its next run.

:class:`ScheduleChains` is the part of :class:`~pantilt_service.core.scheduler.Scheduler` that follows a
chain on its own thread; the scheduler gives it ``_start``, ``_set_status`` and the halt count.
"""

from __future__ import annotations

import logging
import math

from .commands import StartRun
from .errors import PanTiltError
from .runs.verify import activation_refusal, median_on_common_stations, stations_of
from .schedules import Schedule

log = logging.getLogger("pantilt.scheduler")
WHO = "schedule"


class ScheduleChains:
    def _verify_cmd(self, s: Schedule, calibration: str | None = None) -> StartRun:
        return StartRun(kind="verify", stations=s.stations if s.kind == "verify" else None, drift_px=s.drift_px,
                        board_free=s.board_free, calibration=calibration)

    def _calibrate_cmd(self, head_id: str, s: Schedule, keep: str | None) -> StartRun:
        """A calibration run like the active one's (its plan's ranges and stations), keeping ``keep``'s intrinsics."""
        pan, tilt, stations = s.pan_range_deg, s.tilt_range_deg, s.calibrate_stations
        if s.kind == "calibrate" and s.stations is not None:
            stations = s.stations
        active = self.service.active_calibration(head_id)
        plan = (active or {}).get("result", {}).get("plan") if active else None
        w = self.service.worker(head_id)
        if isinstance(plan, dict) and isinstance(plan.get("stations"), list) and plan["stations"] and w.resolution:
            try:
                ps = [int(p) for p, _ in plan["stations"]]
                ts = [int(t) for _, t in plan["stations"]]
                deg = (math.degrees(w.resolution.pan), math.degrees(w.resolution.tilt))
                pan = pan or (min(ps) * deg[0], max(ps) * deg[0])
                tilt = tilt or (min(ts) * deg[1], max(ts) * deg[1])
                stations = stations or len(plan["stations"])
            except (TypeError, ValueError):
                pass
        return StartRun(kind="calibrate", pan_range_deg=pan, tilt_range_deg=tilt, stations=stations,
                        activate=False, intrinsics_from=keep)

    def _wait(self, rid: str) -> dict:
        """The run's view once it has finished (or the scheduler stops)."""
        job = self.service.runs.get(rid)
        while job is not None and job.thread is not None and job.thread.is_alive():
            job.thread.join(0.5)
            if self._stop.is_set():
                break
        from .runs import run_view
        return run_view(self.service, rid)

    def _chain(self, head_id, i, s: Schedule, extra, who, first: str, step: str, halts: int) -> None:
        try:
            self._follow(head_id, i, s, extra, who, first, step, halts)
        except Exception as e:
            log.exception("scheduled runs of head %s, schedule %d", head_id, i)
            self._set_status(head_id, i, "failed", f"{type(e).__name__}: {e}")

    def _halted_since(self, head_id: str, halts: int) -> bool:
        return self._halt_count(head_id) != halts

    def _follow(self, head_id, i, s: Schedule, extra, who, first: str, step: str, halts: int) -> None:
        svc = self.service
        run = self._wait(first)
        if self._stop.is_set():
            return
        if run.get("halted") or (run["state"] == "succeeded" and self._halted_since(head_id, halts)):
            why = (f"run {first} was halted ({run['error']})" if run.get("halted")
                   else f"the head was halted after run {first}")
            self._set_status(head_id, i, "idle", f"{why}; the schedule's runs stop there until it is next due",
                             run=first, halted=True)
            return
        if run["state"] != "succeeded":
            self._set_status(head_id, i, "failed", f"run {first} {run['state']}: {run['error']}", run=first)
            return
        if step == "calibrate":   # no calibration to compare with: activate on the model check alone
            self._activate_fresh(head_id, i, run)
            return
        v = run["result"]
        summary = {"verdict": v["verdict"], "median_px": (v.get("pointing_error_px") or {}).get("median"),
                   "run": first, "calibration": v.get("calibration")}
        recalibrate = s.kind == "calibrate" or (v["verdict"] == "drifted" and s.on_drift == "recalibrate")
        if v["verdict"] == "drifted":
            svc.bus.publish({"type": "drift", "head": head_id, "schedule": i, "run": first,
                             "calibration": v.get("calibration"), "median_px": summary["median_px"],
                             "action": "recalibrate" if recalibrate else "notify", "message": v.get("message")})
        if not recalibrate:
            self._set_status(head_id, i, "idle", f"run {first}: {v['verdict']} ({v.get('message')})", run=first,
                             last=summary)
            return
        outcome = self._recalibrate(head_id, i, s, extra, who, v, first, halts)
        self._set_status(head_id, i, "idle", outcome["message"], run=outcome.get("run", first), last=summary,
                         recalibration=outcome)

    def _recalibrate(self, head_id, i, s: Schedule, extra, who, drifted: dict, vrun: str, halts: int) -> dict:
        """Calibrate keeping the intrinsics, verify the new calibration, activate it only if it is better."""
        svc = self.service
        old = drifted.get("calibration")
        runs = [vrun]

        def kept(why: str, state: str = "kept", **more) -> dict:
            msg = f"calibration {old} stays active: {why}"
            out = {"state": state, "calibration": old, "runs": runs, "message": msg, **more}
            svc.bus.publish({"type": "recalibration", "head": head_id, "schedule": i, **out})
            return out

        def halted(run_id: str, run: dict | None = None, **more) -> dict | None:
            """The chain's end when the head was halted since it began (the run ``run_id`` halted, or after it)."""
            if run is not None and run.get("halted"):
                return kept(f"run {run_id} was halted ({run['error']}); the recalibration stops there", "halted",
                            **more)
            if self._halted_since(head_id, halts):
                return kept(f"the head was halted after run {run_id}; the recalibration stops there", "halted",
                            **more)
            return None

        active = svc.active_calibration(head_id)
        if active is None or active["id"] != old:
            return kept(f"the active calibration changed meanwhile (now {None if active is None else active['id']})")
        stop = halted(vrun)
        if stop is not None:
            return stop
        try:
            crid = self._start(head_id, self._calibrate_cmd(head_id, s, old), who, {**extra, "after": vrun})
        except PanTiltError as e:
            return kept(f"the calibration run could not start: {e}")
        runs.append(crid)
        self._set_status(head_id, i, "running", f"recalibrating: run {crid} (after {vrun} said drifted)", run=crid)
        svc.bus.publish({"type": "recalibration", "head": head_id, "schedule": i, "state": "started", "run": crid,
                         "calibration": old})
        crun = self._wait(crid)
        if self._stop.is_set():
            return {"state": "stopped", "message": "the service stopped", "runs": runs}
        stop = halted(crid, crun)
        if stop is not None:
            return stop
        if crun["state"] != "succeeded":
            return kept(f"the calibration run {crid} {crun['state']}: {crun['error']}")
        new = crun["calibration"]
        refusal = activation_refusal(crun["result"], intrinsics_of=active["result"])
        if refusal is not None:
            return kept(f"the new calibration {new} is not used: {refusal}", candidate=new)
        try:   # where the drifted one was checked: the two verifications compare on the same stations
            nrid = self._start(head_id, self._verify_cmd(s, new), who, {**extra, "after": crid},
                               stations_at=stations_of(drifted) or None)
        except PanTiltError as e:
            return kept(f"the new calibration {new} could not be verified: {e}", candidate=new)
        runs.append(nrid)
        self._set_status(head_id, i, "running", f"verifying the new calibration {new}: run {nrid}", run=nrid)
        nrun = self._wait(nrid)
        if self._stop.is_set():
            return {"state": "stopped", "message": "the service stopped", "runs": runs}
        stop = halted(nrid, nrun, candidate=new)
        if stop is not None:
            return stop
        if nrun["state"] != "succeeded":
            return kept(f"the verification {nrid} of the new calibration {new} {nrun['state']}: {nrun['error']}",
                        candidate=new)
        nv = nrun["result"]
        if drifted.get("pointing_error_px") is None or nv.get("pointing_error_px") is None:
            return kept("a board-based verification of both is needed to compare them", candidate=new)
        common = median_on_common_stations(nv, drifted)
        if common is None:
            return kept(f"the verifications of {old} and {new} share fewer than three stations that saw the board, "
                        "so they don't compare", candidate=new)
        after, before, n_common = common
        if nv.get("verdict") != "ok" or not after < before:
            return kept(f"the new calibration {new} is no better: its verification says {nv['verdict']} with a median "
                        f"pointing error of {after:.2f} px, against {before:.2f} px ({drifted['verdict']}) for "
                        f"{old} at the same {n_common} stations", candidate=new, median_px_before=before,
                        median_px_after=after)
        active = svc.active_calibration(head_id)
        if active is None or active["id"] != old:
            return kept(f"the active calibration changed meanwhile (now {None if active is None else active['id']})",
                        candidate=new)
        svc.activate(head_id, new)
        svc.verifications.latest(head_id)
        try:
            svc.store.audit(WHO, head_id, "activate", {"calibration": new, "origin": "schedule", "replaced": old,
                                                       "runs": runs})
        except Exception:
            log.exception("audit of the activation of %s", new)
        out = {"state": "activated", "calibration": new, "replaced": old, "runs": runs, "run": nrid,
               "median_px_before": before, "median_px_after": after, "stations_compared": n_common,
               "message": f"calibration {new} activated in place of {old}: median pointing error {after:.2f} px "
                          f"(verification {nrid}) against {before:.2f} px before, at the same {n_common} stations"}
        svc.bus.publish({"type": "recalibration", "head": head_id, "schedule": i, **out})
        return out

    def _activate_fresh(self, head_id: str, i: int, run: dict) -> None:
        new = run["calibration"]
        check = (run["result"] or {}).get("model_check") or {}
        if not check.get("ok", True):   # a head without any calibration: its coverage warning is no reason to wait
            msg = f"calibration {new} is not activated: its model check failed ({check.get('message') or check})"
            state = "kept"
        elif self.service.active_calibration(run["head"]) is not None:
            msg, state = f"calibration {new} is not activated: another was activated meanwhile", "kept"
        else:
            self.service.activate(head_id, new)
            msg, state = f"calibration {new} activated (the head had none)", "activated"
        self.service.bus.publish({"type": "recalibration", "head": head_id, "schedule": i, "state": state,
                                  "calibration": new, "runs": [run["id"]], "message": msg})
        self._set_status(head_id, i, "idle", msg, run=run["id"])

