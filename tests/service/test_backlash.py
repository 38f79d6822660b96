"""Pointing and presets finish from below on a geared head (issue 22): the service on a simulated PTU with
0.1 degree of backlash per axis, over TCP, its camera served over HTTP and the board found in its images
here (independently of the service).

The same count lands on two angles on such a head, one per side it was approached from; with the head's
``approach_steps`` every absolute move, preset and pointing command turns back below its target when it
would arrive from above, so a point command lands on the same pixel from either side.
"""

from __future__ import annotations

import dataclasses

import cv2
import httpx
import numpy as np
import pytest

from calibration.board import detect
from pantilt_service.auth import Principal
from pantilt_service.core.commands import CancelRun, Meta, StartRun
from tests.harness import truth_result, wait_for
from tests.small_rigs import small_rig_table

HEAD = "ptu1"
ADMIN = Principal("admin", "admin-test")
PLAY = 0.1 * 3600 / 185.1428         # 0.1 degree of the D46's half steps: 1.94 steps
APPROACH = (5, 5)
FAST_HEAD = {"max_speed": 12000, "acceleration": 48000, "baudrate": 38400}


@pytest.fixture(scope="module")
def geared(module_harness):
    sim = module_harness.sim(rig=small_rig_table(), backlash=[PLAY, PLAY], **FAST_HEAD)

    def configure(config):
        config.heads[0] = dataclasses.replace(config.heads[0], approach_steps=APPROACH)
    stack = module_harness.stack(sims=[sim], configure=configure)
    r = stack.client.put(f"/heads/{HEAD}/calibration", json=truth_result(sim, HEAD))
    assert r.status_code == 200, r.text
    return stack


def corner_pixel(stack, corner: int) -> np.ndarray:
    """Where the board's ``corner`` is in the camera's image now (the simulator's own camera server)."""
    png = httpx.get(stack.sim.camera_url, timeout=10).content
    det = detect(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), stack.sim.rig.board)
    hit = np.flatnonzero(det.ids == corner)
    assert hit.size, f"corner {corner} not seen"
    return det.pixels[hit[0]]


def move(stack, **body) -> dict:
    r = stack.client.post(f"/heads/{HEAD}/move", json=body)
    assert r.status_code == 202, r.text
    stack.live.wait_idle(HEAD)
    return r.json()


def test_a_point_command_and_a_preset_land_on_the_same_pixel_from_either_side(geared):
    corner = 40
    world = geared.sim.rig.board.corners_world()[corner].tolist()
    landed, answers, preset = [], [], []
    for start in (+300, -300):            # from above, then from below the solution, on both axes
        move(geared, pan_steps=start, tilt_steps=start)
        r = geared.client.post(f"/heads/{HEAD}/point", json={"world": world, "pixel": [300.0, 250.0]})
        assert r.status_code == 202, r.text
        geared.live.wait_idle(HEAD)
        answers.append(r.json())
        landed.append(corner_pixel(geared, corner))
        if start > 0:
            assert geared.client.post(f"/heads/{HEAD}/presets", json={"name": "door"}).status_code == 201
        move(geared, pan_steps=-start, tilt_steps=-start)   # and the preset from the other side
        r = geared.client.post(f"/heads/{HEAD}/presets/door/goto")
        assert r.status_code == 202, r.text
        geared.live.wait_idle(HEAD)
        preset.append(geared.sim.sim.head.angles())
    target = (answers[0]["pan"]["steps"], answers[0]["tilt"]["steps"])
    assert (answers[1]["pan"]["steps"], answers[1]["tilt"]["steps"]) == target
    # straight, the two would be a dead band apart: 0.1 deg per axis, ~1.3 px diagonally on this lens
    assert np.linalg.norm(landed[0] - landed[1]) < 0.15, landed
    assert preset[0] == pytest.approx(preset[1], abs=1e-9)     # the gears' output, not only the count
    # from above it turned back below the target first; from 300 below it came straight up
    assert answers[0]["approach"]["via_steps"] == [target[0] - APPROACH[0], target[1] - APPROACH[1]]
    turn_back_deg = answers[0]["pan"]["deg"] - answers[0]["approach"]["via_deg"][0]       # degrees beside steps
    assert abs(turn_back_deg) == pytest.approx(np.degrees(APPROACH[0] * abs(geared.sim.rig.head.pan_scale)), abs=1e-5)
    assert answers[1].get("approach") is None


def test_a_halt_during_the_turn_back_leaves_the_final_leg_unsent(geared):
    move(geared, pan_steps=2000, tilt_steps=0)
    r = geared.client.post(f"/heads/{HEAD}/move", json={"pan_steps": -2000, "tilt_steps": 0})
    assert r.json()["approach"]["via_steps"][0] == -2000 - APPROACH[0]
    assert geared.client.post(f"/heads/{HEAD}/halt").status_code == 200
    geared.live.wait_idle(HEAD)
    pan = geared.service.worker(HEAD).state().pan_steps
    # stopped on the way down: neither at the turn-back nor sent on to the target (the move has ended)
    assert -2000 - APPROACH[0] < pan < 2000 and pan != -2000
    assert geared.sim.sim.head.steps()[0] == pytest.approx(pan, abs=0.5)


def test_near_the_lower_limit_the_move_says_its_approach_was_cut(geared):
    lo = geared.service.worker(HEAD).limits.tilt[0]
    out = move(geared, pan_steps=0, tilt_steps=lo + 2)
    assert out["approach"]["short_steps"] == [0, APPROACH[1] - 2]
    assert "tilt target is within 5 steps of its lower limit" in out["approach"]["note"]
    assert geared.service.worker(HEAD).state().tilt_steps == lo + 2


def test_velocity_and_relative_moves_are_untouched(geared):
    move(geared, pan_steps=0, tilt_steps=0)
    out = move(geared, pan_steps=-10, relative=True)
    assert out.get("approach") is None and geared.service.worker(HEAD).state().pan_steps == -10


def assert_from_below(starts, stations) -> None:
    """Each station (pan, tilt) was come to from at least the approach below on both axes: in ``starts`` (where
    the head was, then every move's target, in order), the last other value of each axis before it."""
    for station in stations:
        i = starts.index(list(station))
        for axis in (0, 1):
            came = next((t[axis] for t in reversed(starts[:i]) if t[axis] != station[axis]), None)
            assert came is not None and came <= station[axis] - APPROACH[axis], (axis, came, station, starts[:i + 1])


def watch(stack):
    """(move targets from the head's position on, station events' (pan, tilt)) as the bus publishes them."""
    s = stack.service.worker(HEAD).state()
    starts, stations = [[s.pan_steps, s.tilt_steps]], []

    def on(e):
        if e.get("type") == "move_started" and e.get("target_steps"):
            starts.append(e["target_steps"])
        elif e.get("type") == "calibration" and e["event"].get("type") in ("station", "skipped"):
            stations.append((e["event"]["pan_steps"], e["event"]["tilt_steps"]))
    stack.control.listen(on)
    return starts, stations


def test_a_calibration_run_of_the_service_comes_to_its_stations_from_below(geared):
    starts, stations = watch(geared)
    out = geared.control.execute_sync(HEAD, StartRun(kind="calibrate", stations=9, settle_s=0.0), ADMIN, Meta())
    wait_for(lambda: len(stations) >= 4, 60, 0.05, "four stations")
    geared.control.execute_sync(HEAD, CancelRun(out.run_id), ADMIN, Meta())
    wait_for(lambda: geared.client.get(f"/calibrations/{out.run_id}").json()["state"] not in ("queued", "running"),
             30, 0.05, "the run's end")
    assert_from_below(starts, stations[:4])
    geared.live.wait_idle(HEAD)


def verify(stack) -> dict:
    """A verification run of five stations without settling (the simulator's camera renders the pose at rest)."""
    out = stack.control.execute_sync(HEAD, StartRun(kind="verify", stations=5, settle_s=0.0), ADMIN, Meta())
    run = wait_for(lambda: (lambda j: j if j["state"] not in ("queued", "running") else None)(
        stack.client.get(f"/calibrations/{out.run_id}").json()), 60, 0.1, "the verification run's end")
    assert run["state"] == "succeeded", run
    return run["result"]


def test_verification_reaches_its_stations_from_below_and_says_when_the_backlash_grew(geared):
    """With no dead band the run measures none; worn gears (0.3 deg more per axis) between two runs: "grown",
    and the approach of 5 steps no longer covers it."""
    starts, _ = watch(geared)
    sim = geared.sim.sim
    sim.disturb(pan_backlash_steps=-PLAY, tilt_backlash_steps=-PLAY)          # gears without play
    try:
        first = verify(geared)
        # every station (the last target before the next turn-back) was come to from below on both axes
        stations = [(r["pan_steps"], r["tilt_steps"]) for r in first["stations_detail"]]
        assert_from_below(starts, stations)
        band = first["backlash"]
        assert band["measured"] and not band["grown"] and band["covered"]
        assert abs(band["pan_deg"]) < 0.01 and abs(band["tilt_deg"]) < 0.01, band

        worn = 0.3 * 3600 / 185.1428       # steps
        sim.disturb(pan_backlash_steps=worn, tilt_backlash_steps=worn)
        second = verify(geared)["backlash"]
        assert second["pan_deg"] == pytest.approx(0.3, abs=0.02) and second["tilt_deg"] == pytest.approx(0.3, abs=0.02)
        assert second["grown"] and second["grown_axes"] == ["pan", "tilt"] and not second["covered"]
        assert second["reference"]["run"] != second.get("run") and "GROWN on pan" in second["message"]
        assert "approach_steps [5, 5] is shorter than the band" in second["message"]
    finally:
        sim.restore()
