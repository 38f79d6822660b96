"""How far ONVIF FOV-space RelativeMoves land from the image centre: ``python bench/onvif_fov.py``.

On the example FLIR rig (1280x960, f = 1100 px, k1 = -0.08, the board 2 m away), from several
head poses, board corners all over the view are sent as ``TranslationSpaceFov`` RelativeMoves
through the ONVIF device (the service on its own uvicorn servers in this process, the simulator
over TCP). Where each corner really lands is projected with the rig's TRUE model at the head's
true final steps, and its distance to the principal point reported:

- calibrated: the rig's truth uploaded as the active calibration (the core's ``center``); the
  baseline, limited by whole steps;
- uncalibrated, no ``fov_deg``: the default nominal lens (60 deg across, the image's aspect);
- uncalibrated, ``fov_deg`` from the lens's pinhole (2 atan(w / 2f)): the best a nominal field of view
  can do; what is left is distortion, the camera's offset from the axes and its mounting.

Prints median / 90th percentile / max in pixels and as a fraction of the corner's starting offset.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.sim.rig import load_rig  # noqa: E402
from drivers.sim.simulator import Simulator  # noqa: E402

HEAD = "ptu1"
FOV = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/TranslationSpaceFov"
POSES = [(0, 0), (500, -150), (-600, 100), (300, 250), (-200, -300)]


class Running:
    def __init__(self, rig, sim_url: str, tmp: Path, fov_deg=None):
        import uvicorn

        from pantilt_service.app import create_app
        from pantilt_service.edge.http import bind
        from pantilt_service.config import Config, HeadConfig, OnvifConfig, ServerConfig
        from pantilt_service.onvif.server import OnvifServer
        config = Config(server=ServerConfig(database=str(tmp / "fov.db")), onvif=OnvifConfig(port=0, discovery=False),
                        heads=[HeadConfig(HEAD, "flir-ptu", sim_url, timeout=0.5, board=rig.board, fov_deg=fov_deg)])
        self.app = create_app(config)
        sock = bind("127.0.0.1", 0)
        self.url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        self.server = uvicorn.Server(uvicorn.Config(self.app, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, daemon=True)
        self.thread.start()
        while not self.server.started:
            time.sleep(0.02)
        self.rest = httpx.Client(base_url=self.url + "/api/v1", timeout=20)
        while not self.rest.get(f"/heads/{HEAD}").json()["connected"]:
            time.sleep(0.05)
        self.onvif = OnvifServer(self.app.state.control, config, rest_port=sock.getsockname()[1], host="127.0.0.1",
                                 port=0).start()

    def idle(self):
        w = self.app.state.service.worker(HEAD)
        time.sleep(0.3)
        while w.state().moving or w._move is not None:
            time.sleep(0.05)
        time.sleep(0.1)

    def fov(self, x: float, y: float) -> str:
        body = (f'<tptz:RelativeMove xmlns:tptz="http://www.onvif.org/ver20/ptz/wsdl" '
                f'xmlns:tt="http://www.onvif.org/ver10/schema"><tptz:ProfileToken>{HEAD}</tptz:ProfileToken>'
                f'<tptz:Translation><tt:PanTilt x="{x!r}" y="{y!r}" space="{FOV}"/></tptz:Translation>'
                '</tptz:RelativeMove>')
        r = httpx.post(f"http://127.0.0.1:{self.onvif.port}/onvif/ptz_service", timeout=20,
                       content=f'<s:Envelope xmlns:s="http://www.w3.org/2003/05/soap-envelope"><s:Body>{body}'
                               '</s:Body></s:Envelope>')
        assert r.status_code == 200, r.text
        return r.text

    def close(self):
        self.onvif.stop()
        self.rest.close()
        self.server.should_exit = True
        self.thread.join(10)


def upload_truth(run: Running, rig) -> None:
    from calibration.result import result_from_model

    def plain(x):
        return x.tolist() if isinstance(x, np.ndarray) else x.item()
    result = json.loads(json.dumps(result_from_model(rig.model(), head=HEAD, rms_px=0.1, stations=20), default=plain))
    r = run.rest.put(f"/heads/{HEAD}/calibration", json=result)
    assert r.status_code == 200, r.text


def measure(run: Running, sim, rig, per_pose: int, rng) -> list[tuple[float, float]]:
    truth = rig.model()
    c = np.array([truth.K[0, 2], truth.K[1, 2]])
    W, H = rig.camera.width, rig.camera.height
    nx, ny = rig.board.squares
    s = rig.board.square_length
    P = np.array([(i * s, j * s, 0.0) for i in range(1, nx) for j in range(1, ny)])
    out = []
    for pose in POSES:
        for _ in range(per_pose):
            run.rest.post(f"/heads/{HEAD}/move", json={"pan_steps": pose[0], "tilt_steps": pose[1]})
            run.idle()
            steps = sim.head.steps(time.monotonic())
            uv = np.asarray(truth.project_steps(P, *steps), float).reshape(-1, 2)
            ok = np.flatnonzero((uv[:, 0] > 40) & (uv[:, 0] < W - 40) & (uv[:, 1] > 40) & (uv[:, 1] < H - 40)
                                & (np.linalg.norm(uv - c, axis=1) > 60))
            if not len(ok):
                continue
            i = int(rng.choice(ok))
            before = float(np.linalg.norm(uv[i] - c))
            run.fov(float(2 * uv[i, 0] / W - 1), float(1 - 2 * uv[i, 1] / H))
            run.idle()
            after_uv = np.asarray(truth.project_steps(P[i][None], *sim.head.steps(time.monotonic())), float).reshape(2)
            out.append((float(np.linalg.norm(after_uv - c)), before))
    return out


def summary(name: str, rows) -> str:
    e = np.array([a for a, _ in rows])
    f = np.array([a / b for a, b in rows])
    return (f"  {name:44s} median {np.median(e):6.2f} px  p90 {np.percentile(e, 90):6.2f}  max {e.max():6.2f}   "
            f"(of the starting offset: median {100 * np.median(f):4.1f} %, max {100 * f.max():4.1f} %)  n={len(e)}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-pose", type=int, default=6)
    args = ap.parse_args(argv)
    rig = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    K = np.asarray(rig.camera.K, float)
    pinhole = (math.degrees(2 * math.atan(rig.camera.width / 2 / K[0, 0])),
               math.degrees(2 * math.atan(rig.camera.height / 2 / K[1, 1])))
    results = {}
    with Simulator(rig) as sim, tempfile.TemporaryDirectory() as tmp:
        h, p = sim.start_tcp("127.0.0.1", 0)
        for name, fov, calibrate in (("calibrated (baseline)", None, True),
                                     ("uncalibrated, default lens (60 deg, aspect)", None, False),
                                     (f"uncalibrated, fov_deg {pinhole[0]:.1f} x {pinhole[1]:.1f}", pinhole, False)):
            d = Path(tmp) / str(len(results))
            d.mkdir()
            run = Running(rig, f"socket://{h}:{p}", d, fov_deg=fov)
            try:
                if calibrate:
                    upload_truth(run, rig)
                results[name] = measure(run, sim, rig, args.per_pose, np.random.default_rng(7))
            finally:
                run.close()
    print("onvif_fov: TranslationSpaceFov RelativeMove of a board corner -> its distance from the principal point "
          f"after the move (rig truth), {len(POSES)} poses")
    for name, rows in results.items():
        print(summary(name, rows))
    base = np.median([a for a, _ in results["calibrated (baseline)"]])
    for name, rows in list(results.items())[1:]:
        print(f"  ratio {name}: {np.median([a for a, _ in rows]) / base:.1f}x the calibrated median")
    return 0


if __name__ == "__main__":
    sys.exit(main())
