"""Verification and the board-free check: the smallest drift each detects at a 1 % false-alarm rate, and their cost.

Over seeded random rigs (bench/calibration_accuracy.py's variations of the example FLIR rig) each
head is first CALIBRATED (calibration/solve.py on 25 synthetic stations, 0.1 px corner noise): the
active calibration has its own small errors, as a real one does. Then, over seeded runs:

- verification (calibration/verify.py): a 7-station plan from the calibration, SYNTHETIC detections
  (the truth's projection of the board corners, cut to the image, ``--noise`` px Gaussian noise);
- board-free check (calibration/rotation_check.py, from the matched features on): five views about a
  pose facing away from the board (centre, pan -+, tilt -+ 30 % of the field of view). A baseline
  check right after the calibration (its centre view, kept, paired with the others), then the same
  reference view paired with five views now; the score is the change between the two
  (``change_from_checks``), since a check against the calibration alone also sees the
  calibration's own scale and focal length errors and the scene's parallax. SYNTHETIC matches: 400
  points of a scene 50 m away seen in both views, ``--feature-noise`` px per coordinate, 10 %
  outliers; the same RANSAC, rotation and axis fits as on images.

A run's score is how far off (px) the drift it measured would point somewhere in the head's range
(``implied_px``; for the verification its median pointing error when larger). The threshold is the
99th percentile of the undisturbed runs' scores (1 % false alarms); a disturbance counts as detected
at a magnitude when at least 90 % of its runs score above it. Disturbances: a step scale off on a
random axis with a random sign, and the camera turned in its mount about a random axis. The verdict
at drift_px = 1 (what a schedule acts on) is shown beside.

Then both checks on full-size RENDERED images of the example rig (board and textured scene, the
simulator disturbing the pan scale by 0.3 %), the board-free one beside the synthetic feature model
and beside the board-based verification on the same rig; and the time of one 7-station verification
against one 25-station calibration solve.

    .venv/bin/python bench/verification.py [--rigs 4] [--runs 30] [--noise 0.1] [--feature-noise 0.3] [--no-render]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from calibration_accuracy import random_rig_model  # noqa: E402

from calibration.board import detect  # noqa: E402
from calibration.errors import CalibrationError  # noqa: E402
from calibration.model import HeadModel, project_cam  # noqa: E402
from calibration.plan import plan_steps  # noqa: E402
from calibration.result import model_from_result  # noqa: E402
from calibration.rotation_check import (View, change_from_checks, check_steps, drift_from_rotations,  # noqa: E402
                                        rotation_check, rotation_from_matches)
from calibration.solve import Station, calibrate  # noqa: E402
from calibration.synthetic import simulate_stations  # noqa: E402
from calibration.transforms import T_from_R_t, invert, matrix_from_rotvec  # noqa: E402
from calibration.verify import implied_pointing_px, plan_verification, verify  # noqa: E402
from drivers.sim.rig import SceneRig, load_rig  # noqa: E402
from drivers.sim.simulator import Simulator  # noqa: E402

SCALE_LADDER = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 3e-3)            # relative
TURN_LADDER = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2)              # degrees
SCENE_M = 50.0
DETECT_P = 0.9


# -- disturbances -------------------------------------------------------------------------

def scale_disturbed(truth: HeadModel, m: float, rng) -> HeadModel:
    sign = rng.choice([-1.0, 1.0])
    if rng.random() < 0.5:
        return truth.copy(pan_scale=truth.pan_scale * (1 + sign * m))
    return truth.copy(tilt_scale=truth.tilt_scale * (1 + sign * m))


def turn_disturbed(truth: HeadModel, deg: float, rng) -> HeadModel:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return truth.copy(T_tilt_cam=truth.T_tilt_cam @ T_from_R_t(matrix_from_rotvec(np.radians(deg) * axis)))


# -- one run of each check ----------------------------------------------------------------

def verify_score(cal: dict, model: HeadModel, truth: HeadModel, board, plan, limits, noise, rng):
    st = simulate_stations(truth, board, plan, noise_px=noise, rng=rng, min_corners=8)
    r = verify(cal, st, range_steps=limits)
    return max(r["pointing_error_px"]["median"], r["drift_test"]["implied_px"]), r["verdict"] == "drifted"


def synthetic_matches(truth_a: HeadModel, steps_a, truth_b: HeadModel, steps_b, n, noise, rng, outliers=0.1):
    """Pixels (M, 2) in views a and b of ``n`` points of a sphere SCENE_M about the base seen in view a."""
    w, h = truth_a.image_size
    px_a = rng.uniform([0, 0], [w - 1, h - 1], (n, 2))
    o, d = truth_a.ray_base(px_a, *truth_a.angles_from_steps(*steps_a))
    b = d @ o
    s = -b + np.sqrt(b * b - o @ o + SCENE_M ** 2)
    P_base = o + s[:, None] * d
    T = invert(truth_b.T_base_cam(*truth_b.angles_from_steps(*steps_b)))
    P_cam = P_base @ T[:3, :3].T + T[:3, 3]
    px_b = project_cam(P_cam, truth_b.K, truth_b.dist)
    ok = (P_cam[:, 2] > 0) & np.all((px_b >= 0) & (px_b <= [w - 1, h - 1]), axis=1)
    pa, pb = px_a[ok] + rng.normal(0, noise, (ok.sum(), 2)), px_b[ok] + rng.normal(0, noise, (ok.sum(), 2))
    k = int(outliers * len(pa))
    pb[:k] = rng.uniform([0, 0], [w - 1, h - 1], (k, 2))
    return pa, pb


def _check(model, truth_ref, truth_now, steps, limits, fnoise, rng, pairs_to, uncertainty=None):
    pairs, rots = [], []
    for s in pairs_to:
        pa, pb = synthetic_matches(truth_ref, steps[0], truth_now, s, 400, fnoise, rng)
        rots.append(rotation_from_matches(pa, pb, model.K, model.dist))
        pairs.append((steps[0], s))
    return drift_from_rotations(model, pairs, rots, range_steps=limits, uncertainty=uncertainty)


def boardfree_score(cal: dict, model: HeadModel, truth: HeadModel, now: HeadModel, steps, limits, fnoise, rng):
    """(score, change verdict drifted, absolute verdict drifted, change result): a baseline check right after
    the calibration (the reference view with the others, truth throughout), then the reference view with
    views now (truth ``now``)."""
    baseline = _check(model, truth, truth, steps, limits, fnoise, rng, steps[1:])
    check = _check(model, truth, now, steps, limits, fnoise, rng, steps, cal.get("uncertainty"))
    change = change_from_checks(model, check, baseline, range_steps=limits)
    c = change["change"]
    vec = np.array([c["pan_scale_rel"], c["tilt_scale_rel"], -model.pan_scale * c["pan_lost_steps"],
                    -model.tilt_scale * c["tilt_lost_steps"]])
    score = implied_pointing_px(model, vec, limits)
    return score, change["verdict"] == "drifted", check["verdict"] == "drifted", change


# -- the study ----------------------------------------------------------------------------

def smallest(ladder, rates):
    for m, r in zip(ladder, rates):
        if r >= DETECT_P:
            return m
    return None


def study(args):
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    limits = {"pan": base.head.pan_limits, "tilt": base.head.tilt_limits}
    rng = np.random.default_rng(20261217)
    heads, solve_s = [], []
    for k in range(args.rigs):
        truth = random_rig_model(base.model(), rng, extended=bool(k % 2))
        steps = plan_steps(np.radians([-40, 40]), np.radians([-30, 30]), 25, truth.pan_scale, truth.tilt_scale)
        st = simulate_stations(truth, base.board, steps, noise_px=args.noise, rng=rng, min_corners=8)
        t0 = time.perf_counter()
        cal = calibrate(st, truth.image_size, base.board)
        solve_s.append(time.perf_counter() - t0)
        model = model_from_result(cal)
        plan = plan_verification(model, base.board, 7, pan_limits=limits["pan"], tilt_limits=limits["tilt"])
        away = check_steps(model, (int(round(1.6 / model.pan_scale)), 0), fraction=0.3,
                           pan_limits=limits["pan"], tilt_limits=limits["tilt"])
        heads.append((truth, cal, model, plan, away))
        print(f"  rig {k}: f={truth.K[0, 0]:.0f} px, calibrated in {solve_s[-1]:.2f} s, rms {cal['rms_px']:.3f} px, "
              f"pan scale error {cal['pan']['scale'] / truth.pan_scale - 1:+.1e}", flush=True)

    out = {}
    for name in ("verification", "board-free"):
        t0 = time.perf_counter()
        null, null_verdicts, null_abs = [], [], []
        for truth, cal, model, plan, away in heads:
            for _ in range(args.runs):
                if name == "verification":
                    s, v = verify_score(cal, model, truth, base.board, plan, limits, args.noise, rng)
                    a = v
                else:
                    s, v, a, _ = boardfree_score(cal, model, truth, truth, away, limits, args.feature_noise, rng)
                null.append(s)
                null_verdicts.append(v)
                null_abs.append(a)
        thr = float(np.percentile(null, 99))
        rows = {}
        for kind, ladder, disturb in (("scale", SCALE_LADDER, scale_disturbed), ("turn", TURN_LADDER, turn_disturbed)):
            rates, vrates = [], []
            for m in ladder:
                hits, verdicts, n = 0, 0, 0
                for truth, cal, model, plan, away in heads:
                    for _ in range(max(args.runs // 6, 3)):
                        now = disturb(truth, m, rng)
                        if name == "verification":
                            s, v = verify_score(cal, model, now, base.board, plan, limits, args.noise, rng)
                        else:
                            s, v, _, _ = boardfree_score(cal, model, truth, now, away, limits, args.feature_noise, rng)
                        hits += s > thr
                        verdicts += v
                        n += 1
                rates.append(hits / n)
                vrates.append(verdicts / n)
            rows[kind] = (ladder, rates, vrates)
        out[name] = (thr, float(np.mean(null_verdicts)), rows, time.perf_counter() - t0, len(null),
                     float(np.mean(null_abs)))
    return heads, solve_s, out


def print_study(out, args):
    print(f"\nsmallest drift detected with >= {DETECT_P:.0%} probability at a 1 % false-alarm rate "
          f"(threshold: the 99th percentile of the undisturbed runs' implied pointing error over the head's range)")
    for name, (thr, fa_verdict, rows, dt, n_null, fa_abs) in out.items():
        print(f"\n{name}: threshold {thr:.3f} px from {n_null} undisturbed runs; verdict 'drifted' at drift_px = 1 on "
              f"{100 * fa_verdict:.1f} % of them ({dt:.0f} s)")
        if name == "board-free":
            print(f"  (score and verdicts: the change since a baseline check; the check against the calibration alone, "
                  f"its uncertainty included, says 'drifted' on {100 * fa_abs:.1f} % of the undisturbed runs)")
        for kind, (ladder, rates, vrates) in rows.items():
            unit = "rel" if kind == "scale" else "deg"
            print(f"  {'step scale off' if kind == 'scale' else 'camera turned':15s} "
                  + " ".join(f"{m:>7g}" for m in ladder) + f"  ({unit})")
            print(f"  {'detected':15s} " + " ".join(f"{r:7.0%}" for r in rates))
            print(f"  {'verdict drifted':15s} " + " ".join(f"{r:7.0%}" for r in vrates))
            s = smallest(ladder, rates)
            print(f"  -> smallest detected: {s if s is not None else 'none on the ladder'} {unit}")
    v, b = out["verification"][2], out["board-free"][2]
    sv, sb = smallest(*v["scale"][:2]), smallest(*b["scale"][:2])
    if sv and sb:
        print(f"\nstep scale: the board-free check detects {sb:g}, the board-based verification {sv:g} "
              f"(ratio board-free / board {sb / sv:.2f})")
    tv, tb = smallest(*v["turn"][:2]), smallest(*b["turn"][:2])
    if tv and tb:
        print(f"camera turn: the board-free check detects {tb:g} deg, the verification {tv:g} deg "
              f"(ratio {tb / tv:.2f})")


def rendered_sanity(args):
    """On full-size renders of the example rig with its textured scene: a 0.3 % pan scale error measured by the
    board-free check (SIFT) and by the board-based verification on the same rig, and the check's spread
    against the synthetic feature model's."""
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    rig = dataclasses.replace(base, scene=SceneRig(True, 11, SCENE_M))
    sim = Simulator(rig)
    truth = rig.model()
    limits = {"pan": rig.head.pan_limits, "tilt": rig.head.tilt_limits}
    steps = check_steps(truth, (int(round(1.6 / truth.pan_scale)), 0), fraction=0.3)
    plan = plan_verification(truth, rig.board, 7, pan_limits=limits["pan"], tilt_limits=limits["tilt"])
    rng = np.random.default_rng(3)
    print("\nrendered (1280x960, board and textured scene at 50 m; calibration = the rig's truth), pan scale "
          "disturbed by the simulator:")
    print(f"{'injected':>9s} {'board-free':>11s} {'+-':>8s} {'synthetic':>10s} {'+-':>8s} {'inliers':>7s} "
          f"{'board':>10s} {'+-':>8s} {'median px':>9s} {'verdicts':>17s} {'detect+verify':>13s}")
    for rel in (0.0, 0.003):
        sim.restore()
        ref = View(sim.render(*steps[0], rng), *steps[0])
        if rel:
            sim.disturb(pan_scale_rel=rel)
        now = [View(sim.render(p, t, rng), p, t) for p, t in steps]
        r = rotation_check(truth, [(ref, v) for v in now], range_steps=limits)
        syn = _check(truth, truth, truth.copy(pan_scale=truth.pan_scale * (1 + rel)), steps, limits,
                     args.feature_noise, rng, steps)
        images = [sim.render(p, t, rng) for p, t in plan]
        t0 = time.perf_counter()
        st = [Station(p, t, detect(img, rig.board)) for (p, t), img in zip(plan, images)]
        v = verify(truth, st, range_steps=limits)
        dt = time.perf_counter() - t0
        inl = np.mean([p["inliers"] for p in r["pairs"]])
        print(f"{rel:9.4f} {r['drift']['pan_scale_rel']:+11.5f} {r['drift_std']['pan_scale_rel']:8.1e} "
              f"{syn['drift']['pan_scale_rel']:+10.5f} {syn['drift_std']['pan_scale_rel']:8.1e} {inl:7.0f} "
              f"{v['drift']['pan_scale_rel']:+10.5f} {v['drift_std']['pan_scale_rel']:8.1e} "
              f"{v['pointing_error_px']['median']:9.3f} {r['verdict'] + ' / ' + v['verdict']:>17s} {dt:11.2f} s",
              flush=True)
    sim.close()


def timing(args, heads, solve_s):
    truth, cal, model, plan, _ = heads[0]
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    limits = {"pan": base.head.pan_limits, "tilt": base.head.tilt_limits}
    rng = np.random.default_rng(9)
    st = simulate_stations(truth, base.board, plan, noise_px=args.noise, rng=rng, min_corners=8)
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        verify(cal, st, range_steps=limits)
        times.append(time.perf_counter() - t0)
    t_plan = time.perf_counter()
    plan_verification(model, base.board, 7, pan_limits=limits["pan"], tilt_limits=limits["tilt"])
    t_plan = time.perf_counter() - t_plan
    tv, ts = float(np.median(times)), float(np.median(solve_s))
    n = sum(len(s.detection.pixels) for s in st)
    print(f"\ntime: one 7-station verification ({n} corners) {1000 * tv:.1f} ms (median of 20; its plan "
          f"{1000 * t_plan:.0f} ms) against one 25-station calibration solve {ts:.2f} s (median of {len(solve_s)} "
          f"rigs): ratio {tv / ts:.3f} ({ts / tv:.0f}x faster)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=4)
    ap.add_argument("--runs", type=int, default=30, help="undisturbed runs per rig (a sixth of that per disturbance)")
    ap.add_argument("--noise", type=float, default=0.1, help="corner noise std (px) of the synthetic detections")
    ap.add_argument("--feature-noise", type=float, default=0.3, help="feature noise std (px) of the synthetic matches")
    ap.add_argument("--no-render", action="store_true", help="leave out the rendered sanity check")
    args = ap.parse_args(argv)
    print("verification and board-free check on SYNTHETIC detections / matches (rendered sanity check at the end)")
    t0 = time.perf_counter()
    try:
        heads, solve_s, out = study(args)
    except CalibrationError as e:
        raise SystemExit(f"a seeded rig failed: {e}")
    print_study(out, args)
    if not args.no_render:
        rendered_sanity(args)
    timing(args, heads, solve_s)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
