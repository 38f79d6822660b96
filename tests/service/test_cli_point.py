"""``pantilt calibrate`` then ``pantilt point`` as subprocesses against the simulator (spec section 5).

The head is calibrated from rendered images; then world points at several
depths, on and off the board, are brought to target pixels. Where each point
really lands is checked with the rig's TRUE model at the head's true final
pose, and for board corners also in the rendered image itself (detected).

Tolerance: the solver's own reported error (the step quantisation, at most
about half a step on each axis through the lens) plus the calibration's
prediction error at that point, which is bounded from the result's reported
1-sigma uncertainties: 3 x the root sum of squares of what each parameter's
sigma moves the pixel by (rotations and step scales times f, translations
times f / depth, the principal point directly), plus 0.05 px.
"""

from __future__ import annotations

import json
import re
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from calibration import transforms as tf

ROOT = Path(__file__).resolve().parents[2]


def pantilt(*args, timeout=80):
    return subprocess.run([sys.executable, "-m", "pantilt_service.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def config_file(tmp_path, sim):
    b = sim.rig.board
    p = tmp_path / "c.toml"
    p.write_text(f'''
[server]
database = "x.db"

[[heads]]
id = "h1"
protocol = "{sim.protocol}"
port = "{sim.url}"
baudrate = {sim.rig.head.baudrate}
address = {sim.rig.head.address}
timeout = 0.5
camera = "{sim.camera_url}"

[heads.limits]                     # a Pelco-D unit can't report its limits: the installation's
pan_steps = [{sim.rig.head.pan_limits[0]}, {sim.rig.head.pan_limits[1]}]
tilt_steps = [{sim.rig.head.tilt_limits[0]}, {sim.rig.head.tilt_limits[1]}]

[heads.board]
type = "{b.type}"
squares = [{b.squares[0]}, {b.squares[1]}]
square_length = {b.square_length}
marker_length = {b.marker_length}
dictionary = "{b.dictionary}"
''')
    return p


def calibration_bound_px(result, model_true, point_world, steps):
    """3-sigma pixel error of the calibrated model's prediction at this point and pose (see module doc)."""
    u = result["uncertainty"]
    f = float(result["K"][0][0])
    T_cam_world = model_true.T_cam_world(*model_true.angles_from_steps(*steps))
    depth = float(np.linalg.norm(tf.apply(T_cam_world, point_world)))
    terms = [f * np.linalg.norm(u["T_tilt_cam_rotvec"]), f * np.linalg.norm(u["T_base_world_rotvec"]),
             f * u["pan_scale"] * abs(steps[0]), f * u["tilt_scale"] * abs(steps[1]),
             f * np.linalg.norm(u["T_tilt_cam_t"]) / depth, f * np.linalg.norm(u["T_base_world_t"]) / depth,
             u.get("cx", 0.0), u.get("cy", 0.0)]
    return 3.0 * float(np.sqrt(np.sum(np.square(terms)))) + 0.05


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_calibrate_then_point_at_world_points(sim_factory, tmp_path):
    from calibration.board import detect
    from calibration.result import read_result
    from drivers.camera import open_camera

    sim = sim_factory("pelco-d", camera=True, tilt_axis_offset=0.005)
    cfg = config_file(tmp_path, sim)
    cal = tmp_path / "cal.json"
    r = pantilt("calibrate", "--config", cfg, "--head", "h1", "--out", cal, "--stations", 16, "--settle", 0.1)
    assert r.returncode == 0, r.stderr
    line = r.stdout.strip()
    assert len(line.splitlines()) == 1 and str(cal) in line
    used = int(re.search(r"(\d+) stations", line).group(1))
    assert 12 <= used <= 16          # the default plan's widest stations may see too little of the board
    assert "calibrating h1" in r.stderr and "100/100" in r.stderr        # the progress bar
    result = read_result(cal)
    assert result["head"] == "h1" and result["stations"] == used

    true = sim.rig.model()
    T_world_base = tf.invert(true.T_base_world)

    def base_point(pan_deg, tilt_deg, depth):
        # the camera at pan 0, tilt 0 looks along base +y (rig T8 = Rx(-90 deg))
        a, e = math.radians(pan_deg), math.radians(tilt_deg)
        return tf.apply(T_world_base, depth * np.array([-math.sin(a) * math.cos(e), math.cos(a) * math.cos(e),
                                                        math.sin(e)]))

    corners = sim.rig.board.corners_world()
    targets = [
        ("near (0.6 m), off the board", base_point(12, -6, 0.6), None, None),
        ("mid (1.5 m), off the board", base_point(-20, 8, 1.5), (400.0, 300.0), None),
        ("far (6 m), off the board", base_point(25, -12, 6.0), (900.0, 700.0), None),
        ("board corner 40", corners[40], None, 40),
        ("board corner 90, off-centre pixel", corners[90], (250.0, 650.0), 90),
    ]
    camera = open_camera(sim.camera_url)
    for name, P, pixel, cid in targets:
        args = ["point", "--config", cfg, "--head", "h1", "--calibration", cal, "--world", *P]
        if pixel is not None:
            args += ["--pixel", *pixel]
        r = pantilt(*args, timeout=40)
        assert r.returncode == 0, (name, r.stderr)
        out = json.loads(r.stdout)
        steps = (out["pan"]["steps"], out["tilt"]["steps"])
        assert (out["final"]["pan"]["steps"], out["final"]["tilt"]["steps"]) == steps
        time.sleep(0.1)
        assert sim.true_steps() == pytest.approx(steps, abs=1e-6), name
        target = np.array(pixel if pixel is not None else result["K"][0][2:3] + result["K"][1][2:3])
        assert np.allclose(out["target_pixel"], target)
        assert out["outside_coverage"] is False, name     # every target pixel lies where the views reached
        # where the point really is, with the true model at the true pose
        seen = true.project(np.asarray(P)[None], *sim.sim.head.angles(time.monotonic()))[0]
        tol = out["error_px"] + calibration_bound_px(result, true, np.asarray(P), steps)
        miss = float(np.linalg.norm(seen - target))
        print(f"{name}: lands {miss:.3f} px from the target (solver {out['error_px']:.3f} px, tolerance {tol:.3f} px)")
        assert miss <= tol, f"{name}: lands {miss:.3f} px from the target, tolerance {tol:.3f} px"
        assert out["error_px"] <= 0.5 * 1100 * true.pan_scale * 1.6 + 1e-9    # about half a step per axis
        if cid is not None:
            # ...and in the rendered image: detect the board, find that corner
            det = detect(camera.snapshot(), sim.rig.board)
            hit = np.flatnonzero(det.ids == cid)
            assert hit.size == 1, f"{name}: corner {cid} not detected"
            found = det.pixels[hit[0]]
            assert np.linalg.norm(found - target) <= tol + 0.15, (name, found, target, tol)

    # a point the limits can't reach: refused with a one-line reason, nothing moves
    before = sim.true_steps()
    r = pantilt("point", "--config", cfg, "--head", "h1", "--calibration", cal,
                "--world", *base_point(179.5, 0, 3.0), timeout=40)
    assert r.returncode == 1
    assert "limits" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert sim.true_steps() == pytest.approx(before)
    r = pantilt("point", "--config", cfg, "--head", "h1", "--calibration", cal, "--world", 1, 1, 0,
                "--pixel", 5000, 10, timeout=40)
    assert r.returncode == 1 and "outside the 1280x960 image" in r.stderr


def test_calibrate_refuses_plans_that_cant_work_before_moving(sim_factory, tmp_path):
    sim = sim_factory("pelco-d", camera=False)
    sim.camera_url = "http://127.0.0.1:9/snapshot.png"       # never reached: the plan is refused first
    cfg = config_file(tmp_path, sim)
    cal = tmp_path / "cal.json"
    r = pantilt("calibrate", "--config", cfg, "--head", "h1", "--out", cal, "--pan-range", -1, 1, "--no-progress",
                timeout=40)
    assert r.returncode == 1 and "widen the pan range" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = pantilt("calibrate", "--config", cfg, "--head", "h1", "--out", cal, "--pan-range", -175, 175,
                "--no-progress", timeout=40)
    assert r.returncode == 1 and "pan limits" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not cal.exists()
    assert sim.true_steps() == pytest.approx((0, 0))


def test_calibrate_says_on_stderr_what_the_fit_warns_of(sim_factory, tmp_path):
    # a narrow plan keeps the board near the image centre: the corners of the image are extrapolated
    sim = sim_factory("flir-ptu", camera=True)
    cfg = config_file(tmp_path, sim)
    cal = tmp_path / "cal.json"
    r = pantilt("calibrate", "--config", cfg, "--head", "h1", "--out", cal, "--pan-range", -10, 10,
                "--tilt-range", -7, 7, "--stations", 12, "--settle", 0.05, "--no-progress", timeout=120)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == 1                     # the one line scripts read
    result = json.loads(cal.read_text())
    assert result["model_check"]["coverage_ok"] is False
    assert f"warning: {result['model_check']['coverage_message']}" in r.stderr.splitlines(), r.stderr
