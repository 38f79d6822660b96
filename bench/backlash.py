"""Calibration and pointing on a head with 0.1 degree of backlash (issue 22): ``python bench/backlash.py``.

The example FLIR rig (PTU-D46) with ``head.backlash`` of 0.1 degree on both
axes, on the simulator over a real TCP socket, its camera rendered in process.
A 25-station calibration run (``run_calibration``, the service's own) is made
twice: straight to each station, and with the approach rule (every station
reached from below, ``approach_steps``). Each result then points a board corner
at drawn pixels; pointing finishes its moves from below too when the rule is
on (as the calibration saw the stations). The error is the corner's distance
from its target in the image rendered at the head's true pose.

Prints, per variant: the calibration's RMS, its pan/tilt scale error against the
truth, and the pointing error (median / RMS / p95, px). A rig without backlash
is the reference row.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from calibration import reposition as rp  # noqa: E402
from calibration.board import detect  # noqa: E402
from calibration.result import model_from_result  # noqa: E402
from drivers.flir_ptu.unit import FlirPtuUnit  # noqa: E402
from drivers.sim.rig import load_rig  # noqa: E402
from drivers.sim.simulator import Simulator  # noqa: E402
from drivers.transport import Transport  # noqa: E402
from pantilt_service.core.runs.calibration_procedure import plan_from_ranges, run_calibration  # noqa: E402

BACKLASH_DEG = 0.1


class RenderedCamera:
    """The simulator's camera at the head's true pose (after the gears), in process."""

    def __init__(self, sim, seed: int):
        self.sim, self.rng = sim, np.random.default_rng(seed)

    def snapshot(self):
        return self.sim.renderer.render(*self.sim.head.angles(), self.rng)


def go(unit, pan, tilt, approach):
    if approach is not None:
        here = unit.position()
        before = [t - a if h >= t else None for h, t, a in zip(here, (pan, tilt), approach)]
        if before != [None, None]:
            unit.move_to(*before)
            unit.wait(20)
    unit.move_to(pan, tilt)
    unit.wait(20)


def pointing(sim, unit, model, camera, targets, approach):
    errs = []
    for i, P, px in targets:
        sol = rp.solve(model, P, px, current_steps=unit.position(), limits=unit.limits())
        go(unit, sol.pan_steps, sol.tilt_steps, approach)
        det = detect(camera.snapshot(), sim.rig.board)
        hit = np.flatnonzero(det.ids == i)
        if hit.size:
            errs.append(float(np.linalg.norm(det.pixels[hit[0]] - px)))
    return np.array(errs)


def variant(rig, name, approach, targets, stations, seed):
    with Simulator(rig, seed=seed) as sim:
        host, port = sim.start_tcp()
        unit = FlirPtuUnit(Transport(f"socket://{host}:{port}", baudrate=rig.head.baudrate, timeout=1.0))
        unit.open()
        try:
            camera = RenderedCamera(sim, seed)
            plan = plan_from_ranges((-40.0, 40.0), (-30.0, 30.0), stations=stations, resolution=unit.resolution())
            result = run_calibration(unit, camera, rig.board, plan, head_id="bench", settle_s=0.0,
                                     approach_steps=approach)
            model = model_from_result(result)
            e = pointing(sim, unit, model, camera, targets, approach)
        finally:
            unit.close()
    ps = (model.pan_scale / rig.head.pan_scale - 1) * 1e6
    ts = (model.tilt_scale / rig.head.tilt_scale - 1) * 1e6
    return (f"{name:<34} {result['rms_px']:>7.3f} {ps:>+9.0f} {ts:>+9.0f} {len(e):>3} {np.median(e):>7.3f} "
            f"{math.sqrt(np.mean(e ** 2)):>7.3f} {np.percentile(e, 95):>7.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16, help="pointing targets per variant (default 16)")
    ap.add_argument("--stations", type=int, default=25)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()

    rig = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    play = BACKLASH_DEG * 3600 / rig.head.nominal_resolution_arcsec          # steps
    approach = (int(math.ceil(2 * play)) + 1,) * 2
    truth = rig.model()
    rng = np.random.default_rng(args.seed)
    corners = rig.board.corners_world()
    w, h = truth.image_size
    targets = []
    while len(targets) < args.n:
        i = int(rng.integers(len(corners)))
        px = rng.uniform([0.3 * w, 0.3 * h], [0.7 * w, 0.7 * h])
        try:
            rp.solve(truth, corners[i], px)
        except Exception:       # noqa: BLE001 (no pose reaches it: draw another)
            continue
        targets.append((i, corners[i], px))

    geared = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    geared.head.backlash = (play, play)
    print(f"backlash {BACKLASH_DEG} deg = {play:.2f} steps per axis; approach rule: from {approach[0]} steps below")
    print(f"{'variant':<34} {'rms px':>7} {'pan ppm':>9} {'tilt ppm':>9} {'n':>3} {'median':>7} {'rms':>7} "
          f"{'p95':>7}  (pointing, px)")
    print(variant(rig, "no backlash", None, targets, args.stations, args.seed))
    print(variant(geared, "0.1 deg backlash, straight", None, targets, args.stations, args.seed))
    print(variant(geared, "0.1 deg backlash, from below", approach, targets, args.stations, args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
