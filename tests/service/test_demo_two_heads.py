"""``make run`` (``pantilt demo``) shows two heads in one world: the FLIR PTU and the Pelco-D dome look at
one board, calibrated from their simulators' truth, so a point both centre is triangulated back."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time

import httpx
import numpy as np

from tests.conftest import ROOT

X = [0.6, 0.45, -0.6]        # metres, world (board) frame: off the board, between it and the heads


def test_the_demo_runs_two_calibrated_heads_that_find_one_point_together(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "demo", "--port", "0", "--onvif-port", "-1",
                             "--no-mqtt", "--database", str(tmp_path / "demo.db")], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            cwd=tmp_path)
    lines, url = [], None
    try:
        end = time.monotonic() + 90      # a loaded machine imports OpenCV and FastAPI slowly
        while time.monotonic() < end and url is None:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"(http://127\.0\.0\.1:\d+)/ ", line)
            url = m.group(1) if m else None
        threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
        out = "".join(lines)
        assert url, out
        assert "demo-truth" in out and "--uncalibrated" in out
        c = httpx.Client(base_url=url + "/api/v1", timeout=20)
        heads = c.get("/heads").json()
        assert [(h["id"], h["protocol"]) for h in heads] == [("ptu1", "flir-ptu"), ("pelco1", "pelco-d")]
        end = time.monotonic() + 30
        while not all(h["connected"] and h["calibration"] for h in c.get("/heads").json()):
            assert time.monotonic() < end, c.get("/heads").json()
            time.sleep(0.2)
        # uploaded through the core like any calibration from outside: checked and in the audit log
        seeded = [a for a in c.get("/audit").json() if a["who"] == "demo" and a["action"] == "activate"]
        assert sorted(a["head"] for a in seeded) == ["pelco1", "ptu1"], c.get("/audit").json()[:4]
        r = c.post("/targets/look", json={"world": X, "heads": ["ptu1", "pelco1"]})
        assert r.status_code == 202, r.text
        assert all(h["accepted"] for h in r.json()["heads"]), r.json()
        end = time.monotonic() + 30
        time.sleep(0.5)
        while any(h["moving"] for h in c.get("/heads").json()):
            assert time.monotonic() < end
            time.sleep(0.2)
        # each head now has the point at its principal point (within its step floor): triangulated back
        cals = {h: c.get(f"/heads/{h}/calibration").json() for h in ("ptu1", "pelco1")}
        obs = [{"head": h, "pixel": [cals[h]["K"][0][2], cals[h]["K"][1][2]], "sigma_px": 2.0}
               for h in ("ptu1", "pelco1")]
        t = c.post("/targets/triangulate", json={"observations": obs})
        assert t.status_code == 200, t.text
        assert np.linalg.norm(np.array(t.json()["world"]) - X) < 0.01, t.json()["world"]
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
