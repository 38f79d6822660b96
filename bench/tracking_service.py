"""Tracking through the real service and simulator (``bench/tracking.py --service``): wall clock, real sockets.

The half-size FLIR rig (640x480, f = 550 px, the example rig's head and mounts) with an ArUco marker
crossing the view 1.5 m away at a constant speed; the service (in this process, under uvicorn, on a
real serial-over-TCP link at 9600 baud and the simulator's HTTP camera) calibrated with the rig's true
model. Three controllers, on the same paths:

- ours: ``POST /heads/{id}/track {"target": {"marker": 7}}``: the service finds the marker in its own
  frames, pursues in velocity (``pantilt_service/core/tracking.py``);
- region (at 10 deg/s): ``{"target": {"pixel": [u, v], "size_px": 48}}``, the marker's pixel in the
  current frame clicked: the service follows what is there by its appearance
  (``calibration/appearance.py``), the head's own turn between frames taken out;
- stop-and-go (as Frigate's autotracker does): take a snapshot, find the marker, ``POST .../center``
  its pixel (one position move, with the calibrated geometry Frigate lacks: its best case), wait
  until the head reports idle, repeat.

Figures per case, from the truth (the simulator's target and head, sampled at 25 Hz in-process, not
from images): RMS and max distance from the hold pixel as a fraction of the image width (samples with
the target in view), samples with it out of view, mean lag in degrees (the target's bearing minus the
head's, both at the sample), and for ours the p99 from a frame's exposure to the command it caused
on the wire (the tracker's own record; p50 beside it). The camera's frame rate is what the renderer manages on this
machine (a few frames a second on a busy 2-core host), so these figures are far from the axis-model
run's 25 fps: they measure this machine as much as the controller.
"""

from __future__ import annotations

import copy
import math
import os
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HEAD = "ptu1"
DISTANCE = 1.5
SAMPLE_S = 0.04
REGION_PX = 48          # the clicked region's side: inside the marker (~73 px across at 1.5 m)
DETECTOR = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                   cv2.aruco.DetectorParameters())


def half_size_rig(name: str = "ptu-d46.toml", options: dict | None = None):
    """The rig ``name`` with the half-size camera; ``options``: its ``[head.options]`` (a Pelco-D's replies)."""
    from drivers.sim.rig import rig_from_mapping
    data = copy.deepcopy(tomllib.loads((ROOT / "drivers" / "sim" / "rigs" / name).read_text()))
    data["camera"].update(width=640, height=480, K=[[550.0, 0.0, 322.0], [0.0, 550.0, 239.0], [0.0, 0.0, 1.0]])
    if options:
        data["head"].setdefault("options", {}).update(options)
    return rig_from_mapping(data)


class Service:
    """The app under uvicorn in this process, one simulated FLIR head, calibrated with the truth."""

    def __init__(self, sim, rig, tmp: Path, options: dict | None = None):
        import uvicorn

        from calibration.result import result_from_model
        from pantilt_service.app import create_app
        from pantilt_service.commands.serve import bind
        from pantilt_service.config import Config, HeadConfig, ServerConfig
        h, p = sim.start_tcp()
        ch, cp = sim.start_camera()
        config = Config(server=ServerConfig(database=str(tmp / "track.db")),
                        heads=[HeadConfig(HEAD, rig.head.protocol, f"socket://{h}:{p}", timeout=0.5, board=rig.board,
                                          camera=f"http://{ch}:{cp}/snapshot.png", baudrate=rig.head.baudrate,
                                          options=dict(options or {}))])
        self.app = create_app(config)
        sock = bind("127.0.0.1", 0)
        self.server = uvicorn.Server(uvicorn.Config(self.app, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, daemon=True)
        self.thread.start()
        while not self.server.started:
            time.sleep(0.02)
        self.rest = httpx.Client(base_url=f"http://127.0.0.1:{sock.getsockname()[1]}/api/v1", timeout=20)
        while not self.rest.get(f"/heads/{HEAD}").json()["connected"]:
            time.sleep(0.05)
        self.home()        # a silent unit's position is known from its first absolute move on
        import json
        result = json.loads(json.dumps(result_from_model(rig.model(), head=HEAD, rms_px=0.1, stations=20),
                                       default=lambda o: o.tolist() if hasattr(o, "tolist") else float(o)))
        assert self.rest.put(f"/heads/{HEAD}/calibration", json=result).status_code == 200

    def home(self):
        self.rest.post(f"/heads/{HEAD}/move", json={"pan_steps": 0, "tilt_steps": 0})
        self.idle()

    def idle(self, timeout=10.0):
        end = time.monotonic() + timeout
        time.sleep(0.15)
        while time.monotonic() < end and self.rest.get(f"/heads/{HEAD}").json()["move_status"] != "IDLE":
            time.sleep(0.03)

    def stop(self):
        self.rest.close()
        self.server.should_exit = True
        self.thread.join(10)


def crossing(model, rate_deg_s: float, seconds: float) -> dict:
    T = np.linalg.inv(model.T_cam_world(0.0, 0.0))
    c = T[:3, 3]
    span = rate_deg_s * seconds
    a, b = (math.radians(d) for d in (-span / 3, 2 * span / 3))
    return {"id": 7, "speed_m_s": DISTANCE * math.radians(rate_deg_s), "loop": False, "start_s": 1.0,
            "path": [[c[0] + DISTANCE * math.tan(a), c[1], c[2] + DISTANCE],
                     [c[0] + DISTANCE * math.tan(b), c[1], c[2] + DISTANCE]]}


def _sampler(sim, model, hold, w, h, stop, out):
    from calibration.pursuit import required_steps
    deg = math.degrees(model.pan_scale)
    while not stop.is_set():
        t = time.monotonic()
        world = np.array(sim.targets.positions(t)[0]["world"])
        steps = sim.head.steps(t)
        px = model.project_steps(world[None], *steps)[0]
        inside = bool(np.all(np.isfinite(px)) and 0 <= px[0] < w and 0 <= px[1] < h)
        lag = float("nan")
        if np.all(np.isfinite(px)):     # the lag: the pan that would hold the target, less the head's
            lag = (required_steps(model, px, steps, hold, depth_m=DISTANCE)[0] - steps[0]) * deg
        out.append((t, float(np.linalg.norm(px - hold)) if inside else float("nan"), lag))
        stop.wait(SAMPLE_S)


def _stop_and_go(svc, model, hold, stop):
    while not stop.is_set():
        img = cv2.imdecode(np.frombuffer(svc.rest.get(f"/heads/{HEAD}/snapshot").content, np.uint8),
                           cv2.IMREAD_GRAYSCALE)
        corners, ids, _ = DETECTOR.detectMarkers(img)
        if ids is None or 7 not in ids.ravel():
            continue
        c = corners[list(ids.ravel()).index(7)].reshape(4, 2).mean(axis=0)
        if np.linalg.norm(c - hold) < 2.0:
            continue
        svc.rest.post(f"/heads/{HEAD}/center", json={"pixel": [float(c[0]), float(c[1])]})
        svc.idle()


def run_case(svc, sim, rig, rate: float, kind: str, seconds: float) -> dict:
    model = rig.model()
    hold = model.principal_point
    w, h = rig.camera.width, rig.camera.height
    svc.home()
    sim.set_targets([crossing(model, rate, seconds)])
    samples: list = []
    stop = threading.Event()
    sampler = threading.Thread(target=_sampler, args=(sim, model, hold, w, h, stop, samples), daemon=True)
    t_start = time.monotonic()
    sampler.start()
    tracker = None
    if kind in ("ours", "region"):
        target = {"marker": 7}
        if kind == "region":     # clicked where the marker waits to set off, by its pixel, not its id
            world = np.array(sim.targets.positions()[0]["world"])
            target = {"pixel": [float(x) for x in model.project_steps(world[None], *sim.head.steps())[0]],
                      "size_px": REGION_PX}
        r = svc.rest.post(f"/heads/{HEAD}/track", json={"target": target})
        assert r.status_code == 202, r.text
        tracker = svc.app.state.control.trackers.get(HEAD)
        time.sleep(1.0 + seconds)
    else:
        worker = threading.Thread(target=_stop_and_go, args=(svc, model, hold, stop), daemon=True)
        worker.start()
        time.sleep(1.0 + seconds)
    stop.set()
    sampler.join(2)
    if tracker is not None:
        svc.rest.delete(f"/heads/{HEAD}/track")
    else:
        worker.join(10)
    # settled: from a second after the target set off (the acquisition and the rate's learning left out)
    e = np.array([s[1] for s in samples if s[0] - t_start > 2.0])
    lag = np.array([abs(s[2]) for s in samples if s[0] - t_start > 2.0 and math.isfinite(s[2])])
    seen = e[np.isfinite(e)]
    to_cmd = list(tracker.exposure_to_command) if tracker is not None else []
    return {"rms": float(np.sqrt(np.mean(seen ** 2))) / w if len(seen) else float("nan"),
            "max": float(np.max(seen)) / w if len(seen) else float("nan"), "out": int(np.sum(~np.isfinite(e))),
            "samples": len(e), "lag": float(np.mean(lag)) if len(lag) else float("nan"),
            "to_command_ms": 1000 * float(np.percentile(to_cmd, 99)) if to_cmd else float("nan"),
            "to_command_p50_ms": 1000 * float(np.percentile(to_cmd, 50)) if to_cmd else float("nan"),
            "fps": (tracker.view()["detections"] / (1.0 + seconds)) if tracker is not None else float("nan")}


def pelco_main(rates=(10.0, 20.0), seconds: float = 3.0) -> list[tuple]:
    """Ours on a Pelco-D head with position replies and on the same head without (the service tracks with
    its estimate of where its commands took the head): what the replies are worth."""
    from drivers.sim.simulator import Simulator
    rows = []
    print(f"Pelco-D through the service (pelco-d.toml's head, 640x480, 9600 baud), {seconds:g} s crossings, "
          "figures from 1 s after it set off; load average %.1f (2 cores)" % os.getloadavg()[0])
    print(f"  {'target':<10} {'positions':<22} {'RMS %w':>7} {'max %w':>7} {'out':>9} {'lag deg':>8} {'frames/s':>9}")
    for replies in (True, False):
        rig = half_size_rig("pelco-d.toml", {"replies": replies})
        options = {"replies": replies, "max_speed": rig.head.max_speed, "acceleration": rig.head.acceleration}
        with Simulator(rig) as sim, tempfile.TemporaryDirectory() as tmp:
            svc = Service(sim, rig, Path(tmp), options)
            try:
                for rate in rates:
                    r = run_case(svc, sim, rig, rate, "ours", seconds)
                    kind = "replies" if replies else "no replies (estimated)"
                    rows.append((rate, kind, r))
                    print(f"  {f'{rate:g} deg/s':<10} {kind:<22} {100 * r['rms']:7.3f} {100 * r['max']:7.3f} "
                          f"{r['out']:>4}/{r['samples']:<4} {r['lag']:8.3f} {r['fps']:9.1f}   "
                          f"load {os.getloadavg()[0]:.0f}")
            finally:
                svc.stop()
    return rows


def main(rates=(5.0, 10.0, 20.0), seconds: float = 3.0, region_rates=(10.0,)) -> list[tuple]:
    from drivers.sim.simulator import Simulator
    rig = half_size_rig()
    rows = []
    with Simulator(rig) as sim, tempfile.TemporaryDirectory() as tmp:
        svc = Service(sim, rig, Path(tmp))
        try:
            print(f"through the service: {rig.head.protocol} rig {rig.camera.width}x{rig.camera.height} at 9600 baud, "
                  f"the simulator's HTTP camera, a marker {DISTANCE} m away, {seconds:g} s crossings, "
                  "figures from 1 s after it set off; load average %.1f (2 cores)" % os.getloadavg()[0])
            print(f"  {'target':<10} {'controller':<12} {'RMS %w':>7} {'max %w':>7} {'out':>9} {'lag deg':>8} "
                  f"{'exp->cmd p50/p99 ms':>20} {'frames/s':>9}")
            cases = [(rate, ("ours", "stop-and-go")) for rate in rates] + [(rate, ("region",)) for rate in region_rates]
            for rate, kinds in cases:
                res = {k: run_case(svc, sim, rig, rate, k, seconds) for k in kinds}
                for kind, r in res.items():
                    rows.append((rate, kind, r))
                    print(f"  {f'{rate:g} deg/s':<10} {kind:<12} {100 * r['rms']:7.3f} {100 * r['max']:7.3f} "
                          f"{r['out']:>4}/{r['samples']:<4} {r['lag']:8.3f} {r['to_command_p50_ms']:9.0f}/{r['to_command_ms']:<10.0f} {r['fps']:9.1f}"
                          f"   load {os.getloadavg()[0]:.0f}")
        finally:
            svc.stop()
    return rows
