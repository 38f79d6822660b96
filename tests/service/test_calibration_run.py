"""The automated calibration run, end to end on the simulator (real TCP link, real HTTP camera).

Tolerances: the rendered images have grey-level noise 2 and blur 0.7 px, which
leaves the detector about 0.03 px of corner noise; over ~1500 corners that pins
the scales to ~1e-4 relative, T8's rotation to ~0.005 deg and its translation
to a few tenths of a millimetre. The result reports those 1-sigma
uncertainties from the refinement's Jacobian; a recovered parameter must lie
within 5 sigma of the truth, and the sigmas themselves must be small (so a
run that "succeeds" with useless precision fails too).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from calibration import transforms as tf
from calibration.errors import CalibrationError
from drivers.errors import LimitError
from pantilt_service.core.runs.calibration_procedure import (CalibrationCancelled, Plan, plan_from_ranges, run_calibration,
                                             summary)


class NeverCamera:
    """A camera that must not be used (the run has to refuse before capturing)."""

    def snapshot(self):
        raise AssertionError("the run captured an image although it should have refused before moving")


def open_unit_for(sim):
    from drivers.registry import open_unit
    h = sim.rig.head
    unit = open_unit({"protocol": h.protocol, "port": sim.url, "baudrate": h.baudrate, "address": h.address,
                      "timeout": 0.5})
    unit.open()
    return unit


def path_length(stations, scales):
    return sum(max(abs(a[0] - b[0]) * scales[0], abs(a[1] - b[1]) * scales[1])
               for a, b in zip(stations, stations[1:]))


# -- plans (no motion) ----------------------------------------------------------------------

def test_plan_moves_one_axis_then_both_in_short_moves():
    from calibration.plan import plan_steps
    from drivers.unit import Resolution
    res = Resolution.from_arcsec(185.1428, 185.1428)
    plan = plan_from_ranges((-35, 35), (-22, 22), 25, res)
    assert len(plan) == 25 and plan.stations[0] == plan.reference == (0, 0)
    pan_only, tilt_only = plan.pan_only, plan.tilt_only
    assert len(pan_only) >= 4 and len(tilt_only) >= 4
    # the sweeps come first, one axis at a time, then the mixed stations
    n1, n2 = len(pan_only), len(tilt_only) - 1
    assert all(t == 0 for _, t in plan.stations[:n1])
    assert all(p == 0 for p, _ in plan.stations[n1:n1 + n2])
    assert all(p != 0 and t != 0 for p, t in plan.stations[n1 + n2:])
    # each sweep is monotone (one pass), and the whole tour is shorter than the layout's own order
    for sweep, k in ((plan.stations[1:n1], 0), (plan.stations[n1:n1 + n2], 1)):
        d = np.diff([s[k] for s in sweep])
        assert np.all(d > 0) or np.all(d < 0)
    raw = plan_steps(np.radians((-35, 35)), np.radians((-22, 22)), 25, res.pan, res.tilt)
    assert sorted(raw) == sorted(plan.stations)
    assert path_length(plan.stations, (res.pan, res.tilt)) < path_length(raw, (res.pan, res.tilt))
    # the ranges are honoured
    pans = [math.degrees(p * res.pan) for p, _ in plan.stations]
    tilts = [math.degrees(t * res.tilt) for _, t in plan.stations]
    assert -35.1 <= min(pans) and max(pans) <= 35.1 and -22.1 <= min(tilts) and max(tilts) <= 22.1


def test_degenerate_plans_say_what_is_missing():
    from drivers.unit import Resolution
    res = Resolution.from_arcsec(36, 36)
    with pytest.raises(CalibrationError, match="widen the pan range"):
        plan_from_ranges((-1, 1), (-20, 20), 25, res)
    with pytest.raises(CalibrationError, match="inverted"):
        plan_from_ranges((30, -30), (-20, 20), 25, res)
    pan_only = Plan([(p, 0) for p in range(-3000, 3001, 1000)])
    with pytest.raises(CalibrationError, match="tilt axis never moves alone"):
        pan_only.check_motion(res)
    tiny = Plan([(0, 0), (100, 0), (200, 0), (0, 100), (0, 200), (100, 100)])
    with pytest.raises(CalibrationError, match=r"pan range is only 2.00 deg.*widen"):
        tiny.check_motion(res)
    no_mixed = Plan([(0, 0), (-2000, 0), (2000, 0), (0, -2000), (0, 2000)])
    with pytest.raises(CalibrationError, match="moves both axes"):
        no_mixed.check_motion(res)
    with pytest.raises(CalibrationError, match="whole steps"):
        Plan([(0.5, 0)])


def test_a_plan_beyond_the_limits_is_refused_before_anything_moves(sim_factory):
    sim = sim_factory("pelco-d", camera=False)
    unit = open_unit_for(sim)
    try:
        lim = unit.limits()
        plan = Plan([(0, 0), (-2000, 0), (2000, 0), (0, -1000), (0, 1000), (lim.pan[1] + 500, 1000),
                     (1000, -1000)])
        events = []
        with pytest.raises(LimitError, match="beyond the unit's pan limits") as e:
            run_calibration(unit, NeverCamera(), sim.rig.board, plan, head_id="p", on_event=events.append,
                            settle_s=0)
        assert e.value.axis == "pan" and e.value.requested == lim.pan[1] + 500
        assert [ev["type"] for ev in events] == ["failed"]
        # and so is one beyond the installation's soft limits (a Pelco-D unit can't report its own)
        ok_plan = Plan([(0, 0), (-2000, 0), (2000, 0), (0, -1000), (0, 1000), (1000, -1000)])
        with pytest.raises(LimitError, match="beyond the unit's tilt soft limits"):
            run_calibration(unit, NeverCamera(), sim.rig.board, ok_plan, head_id="p", settle_s=0,
                            soft_limits=((-3000, 3000), (-500, 500)))
        # a one-axis plan is refused before moving, too
        with pytest.raises(CalibrationError, match="tilt axis never moves alone"):
            run_calibration(unit, NeverCamera(), sim.rig.board, Plan([(p, 0) for p in (-2000, 0, 2000, 3000)]),
                            head_id="p", settle_s=0)
        time.sleep(0.2)
        assert not sim.sim.head.moving(time.monotonic())
        assert sim.true_steps() == pytest.approx((0, 0))
        assert unit.position() == (0, 0)
    finally:
        unit.close()


# -- runs with rendered images ----------------------------------------------------------------

def _errors(result, rig):
    true = rig.model()
    T8, T6 = np.array(result["T_tilt_cam"]), np.array(result["T_base_world"])
    return {
        "pan_scale": abs(result["pan"]["scale"] - true.pan_scale),
        "tilt_scale": abs(result["tilt"]["scale"] - true.tilt_scale),
        "T8_rot": float(tf.rotation_error_rad(T8[:3, :3], true.T_tilt_cam[:3, :3])),
        "T8_t": np.abs(T8[:3, 3] - true.T_tilt_cam[:3, 3]),
        "T6_rot": float(tf.rotation_error_rad(T6[:3, :3], true.T_base_world[:3, :3])),
        "T6_t": np.abs(T6[:3, 3] - true.T_base_world[:3, 3]),
    }


@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize("protocol, axes", [("pelco-d", {}),
                                             ("flir-ptu", {"tilt_axis_offset": 0.008, "tilt_axis_skew": 0.004})],
                         ids=["pelco-ideal-axes", "flir-axis-offset-8mm-skew-0.23deg"])
def test_a_run_recovers_the_rig(sim_factory, protocol, axes):
    from drivers.camera import open_camera
    sim = sim_factory(protocol, camera=True, **axes)
    unit = open_unit_for(sim)
    camera = open_camera(sim.camera_url)
    events = []
    try:
        plan = plan_from_ranges((-35, 35), (-22, 22), 15, unit.resolution())
        result = run_calibration(unit, camera, sim.rig.board, plan, head_id="head1", on_event=events.append,
                                 settle_s=0.1)
    finally:
        unit.close()
    kinds = [e["type"] for e in events]
    assert kinds[-1] == "done" and "solving" in kinds
    captured = [e for e in events if e["type"] in ("station", "skipped")]
    assert [e["index"] for e in captured] == list(range(len(plan)))
    for e in captured:
        assert e["image"].shape == (960, 1280) and e["corners"] == len(e["detection"].ids)
        assert (e["pan_steps"], e["tilt_steps"]) == plan.stations[e["index"]]
    prog = [e["progress"] for e in events]
    assert prog == sorted(prog) and prog[-1] == 1.0
    assert result["head"] == "head1" and result["stations"] >= 12
    assert result["model_check"]["ok"], result["model_check"]["message"]

    err, unc = _errors(result, sim.rig), result["uncertainty"]
    true = sim.rig.model()
    for axis in ("pan", "tilt"):
        assert err[f"{axis}_scale"] <= 5 * unc[f"{axis}_scale"] + 1e-12, (axis, err, unc)
        assert unc[f"{axis}_scale"] / getattr(true, f"{axis}_scale") < 5e-4
    assert np.all(err["T8_t"] <= 5 * np.array(unc["T_tilt_cam_t"]) + 1e-5), (err["T8_t"], unc["T_tilt_cam_t"])
    assert np.all(err["T6_t"] <= 5 * np.array(unc["T_base_world_t"]) + 1e-5), (err["T6_t"], unc["T_base_world_t"])
    assert max(unc["T_tilt_cam_t"]) < 2e-3 and max(unc["T_base_world_t"]) < 2e-3
    assert err["T8_rot"] <= 5 * np.linalg.norm(unc["T_tilt_cam_rotvec"]) + 1e-6
    assert err["T6_rot"] <= 5 * np.linalg.norm(unc["T_base_world_rotvec"]) + 1e-6
    assert math.degrees(err["T8_rot"]) < 0.05 and math.degrees(err["T6_rot"]) < 0.05
    if axes:
        # the extended axis model was needed and found
        assert result["axis_model"] == "extended"
        assert result["tilt_axis_offset"] == pytest.approx(axes["tilt_axis_offset"], abs=1.5e-3)
        assert result["tilt_axis_skew"] == pytest.approx(axes["tilt_axis_skew"], abs=1.5e-3)
    assert "head1" in summary(result)


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_a_run_from_ranges_plans_its_mixed_stations_to_reach_the_image_corners(sim_factory):
    """The default ranges on the typical rig: after the single-axis sweeps the run replaces the Halton
    stations by ones planned from what the sweeps saw, within the plan's box; the result then covers
    every cell of the image and reaches every corner far enough that the calibration doesn't warn."""
    from calibration.coverage import MIN_CORNER_REACH
    from drivers.camera import open_camera
    sim = sim_factory("pelco-d", camera=True)
    unit = open_unit_for(sim)
    camera = open_camera(sim.camera_url)
    events = []
    try:
        plan = plan_from_ranges((-40, 40), (-30, 30), 13, unit.resolution())
        halton = list(plan.stations)
        result = run_calibration(unit, camera, sim.rig.board, plan, head_id="p", on_event=events.append, settle_s=0)
    finally:
        unit.close()
    visited = [(e["pan_steps"], e["tilt_steps"]) for e in events if e["type"] in ("station", "skipped")]
    assert visited == plan.stations and len(plan) == 13 and result["plan"]["stations"] == [list(s) for s in visited]
    n = plan.sweeps
    assert n == 7 and plan.stations[:n] == halton[:n] and set(plan.stations[n:]) != set(halton[n:])
    box = np.min(halton, axis=0), np.max(halton, axis=0)
    assert all(np.all(box[0] <= s) and np.all(s <= box[1]) and 0 not in s for s in plan.stations[n:])
    planned = result["plan"]["coverage"]
    assert planned["planned"] and planned["message"] == "" and np.all(np.array(planned["grid"]) == 1)
    cov = result["coverage"]
    assert cov["ok"] and result["model_check"]["coverage_ok"], cov["message"]
    assert np.all(np.array(cov["grid"]) == 1) and min(cov["corner_reach"].values()) >= MIN_CORNER_REACH
    assert not any("extrapolated" in w or w.startswith("plan:") for w in result["warnings"]), result["warnings"]


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_runs_that_cant_succeed_say_why(sim_factory):
    from drivers.camera import open_camera
    sim = sim_factory("pelco-d", camera=True)
    unit = open_unit_for(sim)
    camera = open_camera(sim.camera_url)
    try:
        # aimed away from the board (it is in front at pan 0): a valid plan that never sees it
        away = Plan([(p, t) for p, t in ((12000, 0), (11000, 0), (13000, 0), (12000, -1000), (12000, 1000),
                                         (11000, 1000), (13000, -1000))])
        events = []
        with pytest.raises(CalibrationError, match="board was never seen in 7 stations: point the head"):
            run_calibration(unit, camera, sim.rig.board, away, head_id="p", on_event=events.append, settle_s=0)
        assert [e["type"] for e in events].count("skipped") == 7 and events[-1]["type"] == "failed"
        assert "never seen" in events[-1]["error"]

        # cancelled between stations: stops there, says so, solves nothing
        cancel = threading.Event()
        events = []

        def on_event(ev):
            events.append(ev)
            if ev["type"] in ("station", "skipped") and ev["index"] == 1:
                cancel.set()
        plan = plan_from_ranges((-30, 30), (-20, 20), 12, unit.resolution())
        with pytest.raises(CalibrationCancelled, match="cancelled after 2 of 12 stations"):
            run_calibration(unit, camera, sim.rig.board, plan, head_id="p", on_event=on_event, cancel=cancel,
                            settle_s=0)
        assert [e["type"] for e in events][-1] == "failed" and events[-1]["cancelled"]
        assert len([e for e in events if e["type"] in ("station", "skipped")]) == 2
        assert not any(e["type"] == "solving" for e in events)
    finally:
        unit.close()


@pytest.mark.parametrize("protocol", ["pelco-d", "flir-ptu"])
def test_a_head_that_stops_answering_fails_the_run_saying_so(sim_factory, protocol):
    sim = sim_factory(protocol, camera=False)
    unit = open_unit_for(sim)
    try:
        sim.sim.close()                      # the unit is gone (unplugged, powered off)
        events = []
        plan = Plan([(0, 0), (-2000, 0), (2000, 0), (0, -500), (0, 500), (1000, -500)])
        with pytest.raises(CalibrationError, match="station 0: the head is not answering .*check its port"):
            run_calibration(unit, NeverCamera(), sim.rig.board, plan, head_id="p", on_event=events.append,
                            settle_s=0)
        assert [e["type"] for e in events] == ["failed"] and "not answering" in events[0]["error"]
    finally:
        unit.close()


class SizedCamera:
    """A camera giving blank images of one size, counting its snapshots."""

    def __init__(self, w, h):
        self.shape, self.calls = (h, w), 0

    def snapshot(self):
        self.calls += 1
        return np.zeros(self.shape, np.uint8)


def test_intrinsics_for_another_image_size_fail_the_run_before_anything_moves(sim_factory):
    from calibration.result import result_from_model
    sim = sim_factory("pelco-d", camera=False)
    unit = open_unit_for(sim)
    try:
        plan = plan_from_ranges((-30, 30), (-20, 20), 12, unit.resolution())
        earlier = result_from_model(sim.rig.model(), head="p", rms_px=0.1, stations=60)
        camera = SizedCamera(640, 480)
        events = []
        with pytest.raises(CalibrationError, match="camera gives 640x480 images.* are for 1280x960"):
            run_calibration(unit, camera, sim.rig.board, plan, head_id="p", intrinsics=earlier,
                            on_event=events.append, settle_s=0)
        assert camera.calls == 1 and [e["type"] for e in events] == ["failed"]
        assert "640x480" in events[-1]["error"] and "1280x960" in events[-1]["error"]
        time.sleep(0.2)
        assert not sim.sim.head.moving(time.monotonic())
        assert sim.true_steps() == pytest.approx((0, 0))
    finally:
        unit.close()


def test_an_implausible_fit_fails_the_run_instead_of_becoming_a_result(sim_factory, monkeypatch):
    # the solver itself never gives one on the simulator, so its answer is swapped for a wild one:
    # what is under test is that the run refuses to hand such a result on (to be stored and activated)
    import calibration.solve as solve
    from drivers.camera import open_camera
    real = solve.calibrate

    def wild(*a, **kw):
        result = real(*a, **kw)
        result["pan"] = {**result["pan"], "scale": 1e308}
        return result
    monkeypatch.setattr(solve, "calibrate", wild)
    sim = sim_factory("pelco-d", camera=True)
    unit = open_unit_for(sim)
    camera = open_camera(sim.camera_url)
    events = []
    try:
        plan = plan_from_ranges((-30, 30), (-20, 20), 9, unit.resolution())
        with pytest.raises(CalibrationError, match=r"implausible calibration.*pan\.scale.*1e\+308"):
            run_calibration(unit, camera, sim.rig.board, plan, head_id="p", on_event=events.append, settle_s=0)
        assert events[-1]["type"] == "failed" and "pan.scale" in events[-1]["error"]
    finally:
        unit.close()
