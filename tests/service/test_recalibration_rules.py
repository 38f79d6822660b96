"""What a scheduled recalibration must show before its calibration replaces the drifted one (core/runs/verify.py):
its own model and coverage checks, and a better median pointing error on the stations both verifications used."""

from __future__ import annotations

from pantilt_service.core.runs.verify import activation_refusal, median_on_common_stations, stations_of


def station(p, t, median, used=True):
    return {"pan_steps": p, "tilt_steps": t, "used": used, "pointing_median_px": median if used else None}


def test_a_calibration_whose_detections_dont_cover_the_image_is_not_activated():
    ok = {"model_check": {"ok": True, "coverage_ok": True}}
    assert activation_refusal(ok) is None
    assert activation_refusal({"model_check": {"ok": True}}) is None          # stored before coverage was checked
    thin = {"model_check": {"ok": True, "coverage_ok": False, "coverage_message": "top-left corner reached 60%"}}
    assert "top-left corner reached 60%" in activation_refusal(thin)
    assert "model check failed" in activation_refusal({"model_check": {"ok": False, "message": "fold"}})
    # a recalibration that kept another calibration's lens: that lens's coverage is what counts
    kept = {"intrinsics_from": "c-1", "model_check": {"ok": True, "coverage_ok": False}}
    assert activation_refusal(kept, intrinsics_of={"model_check": {"ok": True, "coverage_ok": True}}) is None
    assert "whose lens it kept" in activation_refusal(ok | {"intrinsics_from": "c-1"}, intrinsics_of=thin)


def test_medians_compare_on_the_stations_both_verifications_used():
    old = {"stations_detail": [station(0, 0, 2.0), station(100, 0, 2.2), station(0, 50, 1.8), station(-100, 0, 9.0)]}
    # the new verification missed the board at (-100, 0), where the old one pointed worst, and saw one more
    new = {"stations_detail": [station(0, 0, 0.1), station(100, 0, 0.2), station(0, 50, 0.1),
                               station(-100, 0, None, used=False), station(50, 50, 0.1)]}
    after, before, n = median_on_common_stations(new, old)
    assert n == 3 and before == 2.0 and after == 0.1
    assert median_on_common_stations({"stations_detail": new["stations_detail"][:2]}, old) is None
    assert stations_of(old) == [(0, 0), (100, 0), (0, 50), (-100, 0)]


def test_the_run_kinds_are_one_table_the_schemas_and_commands_agree_with():
    from pantilt_service.core.commands import RUN_KINDS
    from pantilt_service.core.runs import KIND_NAMES, KINDS
    from pantilt_service.schemas import CalibrationStartIn, RunOut
    assert set(KIND_NAMES) == set(RUN_KINDS) == set(KINDS)
    for model in (CalibrationStartIn, RunOut):
        assert model.model_json_schema()["properties"]["kind"]["enum"] == list(KIND_NAMES)
