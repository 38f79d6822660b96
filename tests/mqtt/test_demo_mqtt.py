"""``pantilt demo`` (make run) starts a Mosquitto of its own when there is one, and says how when there isn't."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time

import httpx

from tests.conftest import ROOT


def run_demo(tmp_path, **env):
    proc = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "demo", "--port", "0", "--database",
                             str(tmp_path / "demo.db")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT), **env), cwd=tmp_path)
    lines, url = [], None
    end = time.monotonic() + 90   # a loaded CI machine imports OpenCV and FastAPI slowly
    while time.monotonic() < end and url is None:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"(http://127\.0\.0\.1:\d+)/ ", line)
        if m:
            url = m.group(1)
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    assert url, "".join(lines)
    return proc, url, "".join(lines)


def stop(proc):
    proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_the_demo_puts_its_head_on_a_broker_of_its_own(tmp_path):
    proc, url, out = run_demo(tmp_path)
    try:
        m = re.search(r"MQTT broker \(Mosquitto\) on mqtt://127\.0\.0\.1:(\d+), accounts operator / (\S+) "
                      r"and viewer / (\S+)", out)
        assert m, out
        port, viewer_pw = m.group(1), m.group(3)
        assert "mosquitto_sub" in out and "pantilt fleet --mqtt" in out
        state = None
        end = time.monotonic() + 15
        while time.monotonic() < end and not (state and state["connected"]):
            r = subprocess.run(["mosquitto_sub", "-h", "127.0.0.1", "-p", port, "-u", "viewer", "-P", viewer_pw,
                                "-t", "pantilt/demo/ptu1/state", "-C", "1", "-W", "3"],
                               capture_output=True, text=True, timeout=10)
            state = json.loads(r.stdout) if r.stdout.strip() else None
        assert state and state["id"] == "ptu1" and state["connected"], state
    finally:
        stop(proc)


def test_without_mosquitto_the_demo_runs_and_says_how_to_enable_it(tmp_path):
    proc, url, out = run_demo(tmp_path, PANTILT_MOSQUITTO="")
    try:
        assert "apt-get install mosquitto mosquitto-clients" in out, out
        assert httpx.get(f"{url}/api/v1/heads", timeout=10).status_code == 200
    finally:
        stop(proc)
