"""Station plans (calibration/plan.py): ranges, what makes a plan impossible, and the coverage planner.

The coverage planner is checked on rendered images of the simulator's rigs through the real detector:
its prediction of which corners are found, and a default plan that reaches every image corner where
the Halton spread of the same plan leaves one short.
"""

import math

import numpy as np
import pytest

from calibration import coverage
from calibration import plan as pl
from calibration.board import detect
from calibration.errors import CalibrationError
from calibration.solve import Station, calibrate, decoupled_model
from drivers.sim.camera import Renderer
from drivers.sim.rig import load_rig
from tests.conftest import RIGS


def test_ranges_are_checked_and_defaults_narrowed_to_the_limits():
    assert pl.check_range("pan", (-0.5, 0.5)) == (-0.5, 0.5)
    for bad, why in (((0.5, -0.5), "inverted"), ((0.0, math.radians(3)), "widen the tilt range"),
                     ((0.0, math.inf), "finite"), (("a", 1), "two numbers")):
        with pytest.raises(CalibrationError, match=why):
            pl.check_range("tilt", bad)

    class Limits:
        pan, tilt = (-3090, 3090), (-907, 300)
    pan, tilt = pl.default_ranges(Limits, (8.976e-4, 8.976e-4))
    assert pan == pl.DEFAULT_PAN_RANGE
    assert tilt[0] == pl.DEFAULT_TILT_RANGE[0] and tilt[1] == pytest.approx(299 * 8.976e-4)
    assert pl.scales_from_nominal({"pan": 1e-4, "tilt": 2e-4}) == pl.scales_from_nominal((1e-4, 2e-4))
    assert pl.reference_station([(5, 0), (0, 0), (-5, 0), (0, 5), (0, -5), (5, 5)]) == (0, 0)


def test_motion_problems_say_what_the_plan_lacks():
    scales = (math.radians(0.01), math.radians(0.01))
    assert pl.motion_problems(pl.plan_steps(pl.DEFAULT_PAN_RANGE, pl.DEFAULT_TILT_RANGE, 9, *scales), (0, 0),
                              scales) == []
    (p,) = pl.motion_problems([(0, 0), (-1000, 0), (1000, 0), (0, 100), (0, 200), (0, -100), (500, 500)],
                              (0, 0), scales)
    assert "tilt range is only 3.00 deg" in p and "widen the tilt range" in p
    (p,) = pl.motion_problems([(p, 0) for p in (-2000, 0, 2000)] + [(1000, 1000)], (0, 0), None)
    assert "tilt axis never moves alone" in p
    (p,) = pl.motion_problems([(0, 0), (-1000, 0), (1000, 0), (0, -1000), (0, 1000)], (0, 0), None)
    assert "moves both axes" in p


def render_stations(rig, renderer, steps, min_corners=12):
    truth = rig.model()
    out = []
    for k, (ps, ts) in enumerate(steps):
        det = detect(renderer.render(*truth.angles_from_steps(ps, ts), rng=np.random.default_rng(k)), rig.board)
        if len(det.ids) >= min_corners:
            out.append(Station(int(ps), int(ts), det))
    return out


@pytest.fixture(scope="module", params=["ptu-d46", "pelco-d"])
def rendered_rig(request):
    rig = load_rig(RIGS / f"{request.param}.toml")
    return rig, Renderer(rig, seed=1)


def test_the_predicted_detection_is_what_the_detector_finds(rendered_rig):
    """At the centre, at partial views and with the board in the image corners, the corners the planner
    expects found are the ones the ChArUco detector finds in the rendered image (the markers beside a
    corner must be whole in the image)."""
    rig, renderer = rendered_rig
    truth = rig.model()
    for pan_deg, tilt_deg in ((0, 0), (-13, 16), (-16, -32), (44, 16), (38, -29)):
        ps, ts = truth.steps_from_angles(math.radians(pan_deg), math.radians(tilt_deg))
        ps, ts = int(round(ps)), int(round(ts))
        det = detect(renderer.render(*truth.angles_from_steps(ps, ts), rng=np.random.default_rng(0)), rig.board)
        ids, px = pl.predicted_detection(truth, rig.board, ps, ts, margin_px=0.0)
        found = set(det.ids.tolist())
        assert len(found ^ set(ids.tolist())) <= max(2, 0.03 * len(found)), (pan_deg, tilt_deg, len(found), len(ids))
        common = np.isin(det.ids, ids)
        assert np.abs(det.pixels[common] - px[np.isin(ids, det.ids)]).max() < 0.5


def test_the_default_plan_reaches_every_image_corner_on_the_typical_rigs(rendered_rig):
    """The default plan's sweeps seen, the stations that move both axes are planned from their decoupled
    model: every cell of the coverage grid gets corners and each image corner is reached far enough
    that the calibration doesn't warn. The Halton spread it replaces, on the same sweeps, leaves an image
    corner short (the warning every default run gave)."""
    rig, renderer = rendered_rig
    truth = rig.model()
    scales = (truth.pan_scale, truth.tilt_scale)
    ref, pan_only, tilt_only, mixed = pl.layout(pl.DEFAULT_PAN_RANGE, pl.DEFAULT_TILT_RANGE, pl.DEFAULT_STATIONS)
    to_steps = lambda angles: [(int(round(a / scales[0])), int(round(b / scales[1]))) for a, b in angles]  # noqa: E731
    sweeps = render_stations(rig, renderer, to_steps([ref, *pan_only, *tilt_only]))
    nominal = decoupled_model(sweeps, truth.image_size)
    cp = pl.coverage_plan(nominal, rig.board, pl.DEFAULT_PAN_RANGE, pl.DEFAULT_TILT_RANGE, len(mixed), scales,
                          seen=np.concatenate([s.detection.pixels for s in sweeps]))
    assert len(cp.stations) == len(mixed) and len(set(cp.stations)) == len(mixed)
    assert cp.message == "" and cp.unreachable == [] and cp.left_out == [] and np.all(cp.grid == 1)
    lo, hi = np.array(to_steps([pl.DEFAULT_PAN_RANGE, pl.DEFAULT_TILT_RANGE])).T
    assert all(lo[0] <= p <= hi[0] and lo[1] <= t <= hi[1] and p != 0 and t != 0 for p, t in cp.stations)

    planned = calibrate(sweeps + render_stations(rig, renderer, cp.stations), truth.image_size, rig.board)
    cov = planned["coverage"]
    assert cov["ok"] and planned["model_check"]["coverage_ok"], cov["message"]
    assert np.all(np.array(cov["grid"]) == 1) and cov["corners_missing"] == []
    assert min(cov["corner_reach"].values()) >= coverage.MIN_CORNER_REACH
    assert not any("extrapolated" in w for w in planned["warnings"])

    halton = calibrate(sweeps + render_stations(rig, renderer, to_steps(mixed)), truth.image_size, rig.board)
    assert not halton["coverage"]["ok"] and "extrapolated" in halton["coverage"]["message"]
    assert min(halton["coverage"]["corner_reach"].values()) < coverage.MIN_CORNER_REACH


def test_ranges_that_cant_cover_the_image_warn_naming_the_cells():
    rig = load_rig(RIGS / "ptu-d46.toml")
    truth = rig.model()
    scales = (truth.pan_scale, truth.tilt_scale)
    narrow = (math.radians(-3), math.radians(3)), (math.radians(-3), math.radians(3))
    ref, pan_only, tilt_only, mixed = pl.layout(*narrow, 25)
    seen = np.concatenate([pl.predicted_detection(truth, rig.board, round(a / scales[0]), round(b / scales[1]))[1]
                           for a, b in [ref, *pan_only, *tilt_only]])
    cp = pl.coverage_plan(truth, rig.board, *narrow, len(mixed), scales, seen=seen)
    assert {(0, 0), (7, 0), (0, 5), (7, 5)} <= set(cp.unreachable) and cp.left_out == []
    assert len(cp.stations) == len(mixed)
    assert "(0, 0) top-left" in cp.message and "(7, 5) bottom-right" in cp.message
    assert "widen the ranges" in cp.message and "toward the top-left image corner" in cp.message
    assert "toward the bottom-right one" in cp.message
    # wide ranges but too few stations moving both axes: the cells they leave are named, and why
    ref, pan_only, tilt_only, mixed = pl.layout(pl.DEFAULT_PAN_RANGE, pl.DEFAULT_TILT_RANGE, 9)
    seen = np.concatenate([pl.predicted_detection(truth, rig.board, round(a / scales[0]), round(b / scales[1]))[1]
                           for a, b in [ref, *pan_only, *tilt_only]])
    cp = pl.coverage_plan(truth, rig.board, pl.DEFAULT_PAN_RANGE, pl.DEFAULT_TILT_RANGE, len(mixed), scales,
                          seen=seen)
    assert len(cp.stations) == 2 and cp.unreachable == [] and cp.left_out
    assert "too few" in cp.message and "add stations" in cp.message
