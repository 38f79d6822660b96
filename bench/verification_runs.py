"""A verification run beside a calibration run, end to end through the service on the simulator.

Both are started with POST /heads/{id}/calibrations on the example FLIR rig (drivers/sim/rigs/ptu-d46.toml,
1280x960, the unit at its own speed and baud rate, the HTTP camera) under the real app: a calibration run
of ``--stations`` (default 25, the service's default plan) and a verification of ``--verify-stations``
(default 7) of the calibration it produced. Wall time from the POST to the finished run, the moves,
settling, snapshots and detection included; printed with their ratio (the baseline is the calibration
run, measured in the same process).

    .venv/bin/python bench/verification_runs.py [--stations 25] [--verify-stations 7] [--repeat 1]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def timed_run(c, head: str, body: dict, timeout: float = 900.0) -> tuple[float, dict]:
    t0 = time.perf_counter()
    r = c.post(f"/heads/{head}/calibrations", json=body)
    r.raise_for_status()
    rid = r.json()["id"]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        j = c.get(f"/calibrations/{rid}").json()
        if j["state"] not in ("queued", "running"):
            return time.perf_counter() - t0, j
        time.sleep(0.05)
    raise RuntimeError(f"run {rid} did not finish within {timeout:.0f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stations", type=int, default=25)
    ap.add_argument("--verify-stations", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=1, help="verification runs to time (their median is shown)")
    args = ap.parse_args(argv)

    from drivers.sim.rig import load_rig
    from drivers.sim.simulator import Simulator
    from tests.service.conftest import Live, Sim, make_config
    from pantilt_service.app import create_app

    rig = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    with Simulator(rig) as sim, tempfile.TemporaryDirectory() as tmp:
        h, p = sim.start_tcp("127.0.0.1", 0)
        ch, cp = sim.start_camera("127.0.0.1", 0)
        s = Sim(sim, f"socket://{h}:{p}", f"http://{ch}:{cp}/snapshot.png", rig)
        live = Live(create_app(make_config([s]), store_path=Path(tmp) / "bench.db"))
        try:
            live.wait_connected("ptu1")
            c = live.client
            cal_s, cal = timed_run(c, "ptu1", {"stations": args.stations, "activate": True})
            if cal["state"] != "succeeded":
                print("calibration run failed:", cal["error"])
                return 1
            times, last = [], None
            for _ in range(args.repeat):
                dt, last = timed_run(c, "ptu1", {"kind": "verify", "stations": args.verify_stations})
                if last["state"] != "succeeded":
                    print("verification run failed:", last["error"])
                    return 1
                times.append(dt)
        finally:
            live.stop()
    times.sort()
    v_s = times[len(times) // 2]
    res = last["result"]
    print(f"example rig (1280x960, FLIR PTU-D46 at {rig.head.baudrate} baud, {rig.head.max_speed:g} steps/s)")
    print(f"  calibration run, {args.stations} stations ({cal['result']['stations']} used): {cal_s:7.1f} s   "
          f"(rms {cal['result']['rms_px']:.3f} px)")
    print(f"  verification run, {args.verify_stations} stations:             {v_s:7.1f} s   "
          f"(median of {len(times)}; {res['verdict']}, median pointing error "
          f"{res['pointing_error_px']['median']:.3f} px)")
    print(f"  verification / calibration: {v_s / cal_s:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
