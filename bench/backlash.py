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

Then the service path (``--service``, on by default): the same three rigs served by the service
(``compose.build_core`` over the simulator's TCP port and its HTTP camera), calibrated by the
service's own calibration run (``StartRun``) and pointed by its ``Point`` command, with the
head's ``approach_steps`` unset (straight, as before issue 22's rule) and set; the error is
measured the same way, in images rendered at the head's true pose.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import sys
import tempfile
import time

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


def service_variant(rig, name, approach, targets, stations, seed, tmp):
    """Calibrate and point through the service (core + worker + runs), the head's approach_steps = ``approach``."""
    from pantilt_service.auth import Principal
    from pantilt_service.compose import build_core
    from pantilt_service.core.commands import Meta, Point, StartRun
    from tests.harness import Sim, make_config, wait_for
    admin = Principal("admin", "bench")
    with Simulator(rig, seed=seed) as sim:
        host, port = sim.start_tcp()
        ch, cp = sim.start_camera()
        config = make_config([Sim(sim, f"socket://{host}:{port}", f"http://{ch}:{cp}/snapshot.png", rig)])
        config.heads[0] = dataclasses.replace(config.heads[0], approach_steps=approach)
        head = config.heads[0].id
        core = build_core(config, store_path=pathlib.Path(tmp) / f"{name.replace(' ', '_')}.db")
        core.start()
        try:
            w = core.service.worker(head)
            wait_for(lambda: w.state().connected and w.state().position_known, 20, what="the head connected")
            out = core.control.execute_sync(head, StartRun(kind="calibrate", stations=stations, settle_s=0.0,
                                                           pan_range_deg=(-40.0, 40.0), tilt_range_deg=(-30.0, 30.0),
                                                           activate=True), admin, Meta())
            run = wait_for(lambda: (lambda r: r if r["state"] not in ("queued", "running") else None)(
                core.control.run_view(out.run_id)), 900, 0.2, "the calibration run's end")
            if run["state"] != "succeeded":
                raise SystemExit(f"{name}: the service's calibration run {run['state']}: {run['error']}")
            camera = RenderedCamera(sim, seed)
            errs = []
            for i, P, px in targets:
                core.control.execute_sync(head, Point(tuple(float(v) for v in P), (float(px[0]), float(px[1]))),
                                          admin, Meta())
                w.wait_idle(30)
                det = detect(camera.snapshot(), sim.rig.board)
                hit = np.flatnonzero(det.ids == i)
                if hit.size:
                    errs.append(float(np.linalg.norm(det.pixels[hit[0]] - px)))
        finally:
            core.stop()
    e = np.array(errs)
    return (f"{name:<34} {run['result']['rms_px']:>7.3f} {len(e):>3} {np.median(e):>7.3f} "
            f"{math.sqrt(np.mean(e ** 2)):>7.3f} {np.percentile(e, 95):>7.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16, help="pointing targets per variant (default 16)")
    ap.add_argument("--stations", type=int, default=25)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--no-service", dest="service", action="store_false",
                    help="skip the service path (calibration run and Point through the core)")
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
    if args.service:
        print(f"\nthe service: its calibration run, then Point, heads.approach_steps unset / {list(approach)}")
        print(f"{'variant':<34} {'rms px':>7} {'n':>3} {'median':>7} {'rms':>7} {'p95':>7}  (pointing, px)")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.monotonic()
            print(service_variant(rig, "no backlash", None, targets, args.stations, args.seed, tmp))
            print(service_variant(geared, "0.1 deg backlash, straight", None, targets, args.stations, args.seed, tmp))
            print(service_variant(geared, "0.1 deg backlash, approach rule", approach, targets, args.stations,
                                  args.seed, tmp))
            print(f"(service path: {time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
