"""A simulated VISCA camera calibrated end to end over VISCA over IP: the run above the driver, unchanged.

Real UDP to the simulated camera, real HTTP snapshots rendered at its true pose, the service's
calibration run with a short plan. The camera counts 0.075 degree (the EVI-D70's scale), so the
recovered scales are held to what the rendered corners can say about them, through the run's own
uncertainty, not to the count's size.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibration import transforms as tf
from drivers.camera import open_camera
from drivers.registry import open_unit
from drivers.sim.simulator import Simulator
from pantilt_service.core.runs.calibration_procedure import plan_from_ranges, run_calibration
from tests.drivers.conftest import build_rig


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_visca_camera_is_calibrated_over_ip():
    rig = build_rig("visca")
    with Simulator(rig) as sim:
        host, port = sim.start_udp()
        cam_host, cam_port = sim.start_camera()
        h = rig.head
        unit = open_unit({"protocol": "visca", "port": f"visca-udp://{host}:{port}", "address": 1, "timeout": 1.0},
                         limits={"pan": h.pan_limits, "tilt": h.tilt_limits})
        unit.open()
        events = []
        try:
            plan = plan_from_ranges((-35, 35), (-22, 22), 9, unit.resolution())
            result = run_calibration(unit, open_camera(f"http://{cam_host}:{cam_port}/snapshot.png"), rig.board,
                                     plan, head_id="cam1", on_event=events.append, settle_s=0.1)
        finally:
            unit.close()
    assert events[-1]["type"] == "done"
    assert result["model_check"]["ok"], result["model_check"]["message"]
    true, unc = rig.model(), result["uncertainty"]
    for axis in ("pan", "tilt"):
        err = abs(result[axis]["scale"] - getattr(true, f"{axis}_scale"))
        assert err <= 5 * unc[f"{axis}_scale"] + 1e-12, (axis, err, unc[f"{axis}_scale"])
        assert unc[f"{axis}_scale"] / getattr(true, f"{axis}_scale") < 1e-3
    T8 = np.array(result["T_tilt_cam"])
    assert np.degrees(tf.rotation_error_rad(T8[:3, :3], true.T_tilt_cam[:3, :3])) < 0.1
