"""A FLIR PTU put in another step mode points with the calibration it had, rescaled (issue 22).

The real service under uvicorn, the simulated PTU over TCP: the head's configuration sets
``step_mode = "eighth"``, its active calibration was made at half step (it records the unit
resolution it was made at). Pointing through REST must land within an eighth step's rounding,
checked against the simulator's true angles.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

HALF_STEP = math.radians(185.1428 / 3600)


def test_a_half_step_calibration_points_right_at_eighth_step(sim_factory, serve_factory):
    from tests.service.conftest import make_config, truth_result
    sim = sim_factory("flir-ptu", camera=False)
    config = make_config([sim])
    config.heads[0] = dataclasses.replace(config.heads[0], options={"step_mode": "eighth"})
    live = serve_factory(config)
    live.wait_connected("ptu1")
    result = truth_result(sim, "ptu1")
    result["unit_resolution"] = {"pan": HALF_STEP, "tilt": HALF_STEP}
    r = live.client.put("/heads/ptu1/calibration", json=result)
    assert r.status_code in (200, 201), r.text

    truth = sim.rig.model()
    board = sim.rig.board
    eighth_floor = 0.5 * truth.K[0, 0] * math.hypot(truth.pan_scale, truth.tilt_scale) / 4
    for world in ((board.size[0] * 0.3, board.size[1] * 0.6, 0.0), (board.size[0] * 0.8, board.size[1] * 0.2, 0.0)):
        r = live.client.post("/heads/ptu1/point", json={"world": list(world)})
        assert r.status_code == 202, r.text
        live.wait_idle("ptu1")
        pan, tilt = sim.sim.head.angles(time.monotonic())
        seen = truth.project(np.array([world], float), pan, tilt)[0]
        miss = float(np.hypot(*(seen - truth.principal_point)))
        assert miss <= eighth_floor + 0.02, (world, miss, eighth_floor)
    # the unit counts eighth steps: the same angles are four times the half-step counts
    ps, _ = sim.sim.head.steps(time.monotonic())
    assert abs(ps * truth.pan_scale / 4 - pan) < 1e-9
