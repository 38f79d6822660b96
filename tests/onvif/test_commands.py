"""``pantilt serve`` with ``[onvif]`` configured and ``pantilt demo`` start the ONVIF device and print where.

Both run as real subprocesses (started together: each pays its own imports) against the simulator.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

from tests.onvif.conftest import PASSWORD, USER, arun

ROOT = Path(__file__).resolve().parents[2]
ONVIF_LINE = re.compile(r"ONVIF device (http://127\.0\.0\.1:(\d+)/onvif/device_service)")


def start(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def onvif_port(proc: subprocess.Popen, timeout: float = 40.0) -> int:
    end, seen = time.monotonic() + timeout, []
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        seen.append(line)
        m = ONVIF_LINE.search(line)
        if m:
            return int(m.group(2))
    raise AssertionError("no ONVIF line printed:\n" + "".join(seen))


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


async def profiles(port: int, user, password):
    from onvif import ONVIFCamera
    end = time.monotonic() + 15
    while True:     # the head connects a moment after the servers start
        cam = ONVIFCamera("127.0.0.1", port, user, password)
        try:
            await cam.update_xaddrs()
            media = await cam.create_media_service()
            ptz = await cam.create_ptz_service()
            st = await ptz.GetStatus({"ProfileToken": "ptu1"})
            if st.MoveStatus.PanTilt != "UNKNOWN" or time.monotonic() > end:
                return [p.token for p in await media.GetProfiles()], st.MoveStatus.PanTilt
        finally:
            await cam.close()
        time.sleep(0.2)


def test_serve_with_onvif_and_demo_each_run_an_onvif_device(tmp_path):
    from tests.harness import SimPool
    pool = SimPool()
    procs = []
    try:
        sim = pool("flir-ptu", camera=False)
        cfg = tmp_path / "c.toml"
        cfg.write_text(f'''
[server]
port = 0
database = "{tmp_path / 'serve.db'}"

[[heads]]
id = "ptu1"
protocol = "flir-ptu"
port = "{sim.url}"
timeout = 0.5

[onvif]
port = 0
discovery = false

[[onvif.users]]
username = "{USER}"
password = "{PASSWORD}"
role = "operator"
''')
        procs.append(start("serve", "--config", cfg))
        procs.append(start("demo", "--port", 0, "--database", tmp_path / "demo.db"))
        serve_port, demo_port = onvif_port(procs[0]), onvif_port(procs[1])
        assert arun(profiles, serve_port, USER, PASSWORD) == (["ptu1"], "IDLE")
        # the demo has no users: this machine's clients are served whatever the token says
        # (onvif-zeep-async always sends one)
        # (two heads: make run's FLIR PTU and Pelco-D dome, a profile each)
        assert arun(profiles, demo_port, "anyone", "any password") == (["ptu1", "pelco1"], "IDLE")
    finally:
        for p in procs:
            stop(p)
        pool.close()
    for p in procs:
        # uvicorn re-raises SIGTERM after its graceful shutdown: a clean exit is that signal's, not a crash
        assert p.returncode == -15, p.stdout.read()
        assert "Traceback" not in p.stdout.read()
