"""The CLI brings calibration files in through the core's one upload (``Control.upload_calibration``),
so a file REST would refuse is refused by ``pantilt calibrate --intrinsics`` and ``pantilt point`` too.
Subprocesses against the simulator over TCP.
"""

from __future__ import annotations

import json

import pytest

from tests.service.conftest import truth_result
from tests.service.test_cli_point import config_file, pantilt


def test_calibrate_refuses_another_heads_intrinsics_before_moving(sim_factory, tmp_path):
    sim = sim_factory("pelco-d")
    cfg = config_file(tmp_path, sim)
    other = tmp_path / "other.json"
    other.write_text(json.dumps(truth_result(sim, "ptu9")))     # another head's camera
    out = tmp_path / "cal.json"
    r = pantilt("calibrate", "--config", cfg, "--head", "h1", "--out", out, "--intrinsics", other, "--stations", 9,
                "--no-progress", timeout=60)
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    assert "is for head 'ptu9', not 'h1'" in r.stderr, r.stderr
    assert not out.exists()
    assert sim.true_steps() == pytest.approx((0, 0))


def test_point_refuses_another_heads_calibration_as_rest_does(sim_factory, tmp_path):
    sim = sim_factory("pelco-d", camera=False)
    cfg = config_file(tmp_path, sim)
    other = tmp_path / "other.json"
    other.write_text(json.dumps(truth_result(sim, "ptu9")))
    r = pantilt("point", "--config", cfg, "--head", "h1", "--calibration", other, "--world", 0.1, 0.1, 0, timeout=60)
    assert r.returncode == 1 and "is for head 'ptu9', not 'h1'" in r.stderr, r.stderr
    assert sim.true_steps() == pytest.approx((0, 0))
