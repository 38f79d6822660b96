"""Pointing below the half-step floor (issue 22): ``python bench/step_modes.py [--n 24]``.

The example FLIR rig (PTU-D46, 1280x960 camera with noise and blur, a ChArUco
board 2 m away) on the simulator over a real TCP socket. For each trial a board
corner and a target pixel are drawn; the head is brought there through the
driver at half step (the unit's power-up mode, today's floor) and again at
eighth step (``step_mode = "eighth"``, set on the unit at bring-up), each time
with the rig's true model rescaled to the unit's resolution, exactly as the
service rescales a calibration. Then the camera's image at the head's true pose
is rendered, the board is detected, and the corner's distance from its target
pixel is the pointing error. A third row renders at the unrounded optimum: the
detector's own floor, which no step mode goes below.

Prints median / RMS / 95th percentile per mode, and the model's own rounding
error (what the step alone costs).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import random
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from calibration import reposition as rp  # noqa: E402
from calibration.board import detect  # noqa: E402
from calibration.result import at_resolution, model_from_result, result_from_model  # noqa: E402
from drivers.flir_ptu.unit import FlirPtuUnit  # noqa: E402
from drivers.sim.rig import load_rig  # noqa: E402
from drivers.sim.simulator import Simulator  # noqa: E402
from drivers.transport import Transport  # noqa: E402


def trials(model, spec, n, rng):
    """(corner id, its world point, target pixel) that the head can reach, ``n`` of them."""
    corners = spec.corners_world()
    w, h = model.image_size
    out = []
    while len(out) < n:
        i = int(rng.integers(len(corners)))
        px = rng.uniform([0.3 * w, 0.3 * h], [0.7 * w, 0.7 * h])
        try:
            rp.solve(model, corners[i], px)
        except Exception:       # noqa: BLE001 (a target no pose reaches: draw another)
            continue
        out.append((i, corners[i], px))
    return out


def measure(sim, unit, model, problems, exact: bool, seed: int):
    """Per problem: (measured error px in the rendered image, the model's rounding error px)."""
    rng = random.Random(seed)
    out = []
    for i, P, px in problems:
        sol = rp.solve(model, P, px, current_steps=unit.position(), limits=unit.limits())
        if exact:
            steps = sol.exact_steps
            model_err = 0.0
        else:
            unit.move_to(sol.pan_steps, sol.tilt_steps)
            unit.wait(20)
            steps = sim.head.steps()
            model_err = float(sol.error_px)
        image = sim.render(*steps, rng=np.random.default_rng(rng.getrandbits(32)))
        det = detect(image, sim.rig.board)
        hit = np.flatnonzero(det.ids == i)
        if hit.size:
            out.append((float(np.linalg.norm(det.pixels[hit[0]] - px)), model_err))
    return np.array(out)


def row(name, errs):
    e = errs[:, 0]
    return (f"{name:<22} {len(e):>3} {np.median(e):>8.3f} {math.sqrt(np.mean(e ** 2)):>8.3f} "
            f"{np.percentile(e, 95):>8.3f} {np.mean(errs[:, 1]):>10.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=24, help="targets per mode (default 24)")
    ap.add_argument("--seed", type=int, default=22)
    args = ap.parse_args()

    rig = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    truth = rig.model()
    half_res = math.radians(rig.head.nominal_resolution_arcsec / 3600.0)
    # the calibration as the service stores it: made at half step, the resolution it was made at beside it
    result = result_from_model(truth, rms_px=0.0, stations=0,
                               unit_resolution={"pan": half_res, "tilt": half_res})
    problems = trials(truth, rig.board, args.n, np.random.default_rng(args.seed))
    rows = []
    with Simulator(rig, seed=args.seed) as sim:
        host, port = sim.start_tcp()
        for mode in ("half", "eighth"):
            unit = FlirPtuUnit(Transport(f"socket://{host}:{port}", baudrate=rig.head.baudrate, timeout=1.0),
                               step_mode=mode)
            unit.open()
            try:
                model = model_from_result(at_resolution(result, unit.resolution()))
                res = math.degrees(unit.resolution().pan) * 3600
                rows.append(row(f"{mode} ({res:.2f}\"/step)", measure(sim, unit, model, problems, False, args.seed)))
                if mode == "eighth":
                    rows.append(row("unrounded (detector)", measure(sim, unit, model, problems, True, args.seed)))
            finally:
                unit.close()
    f = float(truth.K[0, 0])
    print(f"pointing error in rendered images, px (f = {f:.0f} px; half a half step = "
          f"{0.5 * truth.pan_scale * f:.3f} px, of an eighth step {0.125 * truth.pan_scale * f:.3f} px)")
    print(f"{'mode':<22} {'n':>3} {'median':>8} {'rms':>8} {'p95':>8} {'model rnd':>10}")
    for r in rows:
        print(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
