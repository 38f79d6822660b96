"""Run a third-party ONVIF camera validator against the device: ``python bench/onvif_validator.py [--tool PATH]``.

The validator is brainframe-onvif-tools (PyPI, BSD): ``scan`` logs in over ONVIF and inventories the
device (device information, profiles, encoder configurations, stream and snapshot URIs), ``validate``
opens every RTSP stream with ffprobe using the ONVIF account and takes a snapshot from the main
profile. It depends on the old synchronous ``onvif-zeep``, whose ``onvif`` package collides with
``onvif-zeep-async`` (the project's), so it lives in a venv of its own::

    python3 -m venv /tmp/onvif-validator && /tmp/onvif-validator/bin/pip install brainframe-onvif-tools
    python bench/onvif_validator.py --tool /tmp/onvif-validator/bin/brainframe-onvif-tools

A simulated FLIR head (a small camera), the service with ``[[onvif.users]]``, ``[[tokens]]`` and
``[rtsp]``, on loopback; the tool's output is printed, and the exit status is 0 when the scan found the
head's H.264 stream and ``validate`` opened it and saved a snapshot.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

USER, PASSWORD, TOKEN = "nvr", "nvr-operator-pw", "validator-token-0123456789"


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=cwd, env={**os.environ, "APP_HOME": str(cwd)})
    print(f"$ {' '.join(Path(c).name if i == 0 else c for i, c in enumerate(cmd))}  -> exit {r.returncode}")
    print(r.stdout.rstrip())
    if r.stderr.strip():
        print(r.stderr.rstrip()[-2000:])
    return r


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", default="brainframe-onvif-tools", help="the validator's command")
    args = ap.parse_args()

    from pantilt_service.app import create_app
    from pantilt_service.config import OnvifConfig, OnvifUserConfig, RtspConfig
    from pantilt_service.onvif.server import OnvifServer
    from pantilt_service.rtsp.door import RtspDoor
    from tests.rtsp.conftest import small_sim
    from tests.service.conftest import Live, make_config

    sim = small_sim()
    config = make_config([sim], tokens={TOKEN: "admin"})
    config.onvif = OnvifConfig(port=0, discovery=False, users=[OnvifUserConfig(USER, PASSWORD, "operator")])
    config.rtsp = RtspConfig(port=0)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        live = Live(create_app(config, store_path=tmp / "pantilt.db"), token=TOKEN)
        head = config.heads[0].id
        live.wait_connected(head)
        door = RtspDoor(live.app.state.control, live.app.state.feeds, config).start()
        onvif = OnvifServer(live.app.state.control, config, rest_port=live.port, host="127.0.0.1", port=0,
                            rtsp=door).start()
        try:
            (tmp / "config.csv").write_text(f"127.0.0.1:{onvif.port},{USER},{PASSWORD}\n")
            inventory = tmp / "camera_onvif_info.json"
            run([args.tool, "scan", "--input", str(tmp / "config.csv"), "--output", str(inventory),
                 "--user", USER, "--password", PASSWORD, "--debug"], tmp)
            streams = json.loads(inventory.read_text())["devices"][0]["rtsp_streams"] if inventory.exists() else []
            run([args.tool, "validate", "--json_file", str(inventory), "--input", str(tmp / "config.csv"),
                 "--snapshot-dir", str(tmp / "snapshots"), "--user", USER, "--password", PASSWORD], tmp)
            checked = json.loads(inventory.read_text())["devices"][0]["rtsp_streams"] if inventory.exists() else []
            snapshots = list((tmp / "snapshots").glob("*.jpg")) if (tmp / "snapshots").exists() else []
        finally:
            onvif.stop()
            door.stop()
            live.stop()
            sim.sim.close()
    ok = (any(s.get("video_encoder", {}).get("encoding") == "H264" for s in streams)
          and checked and all(s.get("validated") is True for s in checked) and bool(snapshots))
    print(f"\nscan found {len(streams)} stream(s); validate: "
          f"{[s.get('validated') for s in checked]}; snapshots: {len(snapshots)} -> {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
