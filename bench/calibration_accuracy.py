"""Calibration accuracy: the paper's decoupled method, OpenCV's hand-eye methods, the joint refinement.

Over a fixed set of seeded random rigs (variations of drivers/sim/rigs/ptu-d46.toml:
focal length, distortion, board distance and attitude, camera mount, step scales,
tilt axis offset and skew), SYNTHETIC detections: the board's corners projected
through the true model at the default plan's stations, cut to the image (partial
views) and with Gaussian pixel noise (default 0.2 px, about what ChArUco corners
with sub-pixel refinement give). Every method sees the same stations and the same
camera poses (IPPE + LM with the run's own intrinsics); OpenCV's methods get
B from the paper's step-angle scales.

Prints a table of errors against the truth (mean over rigs) and ratios to the best
OpenCV method, once with the intrinsics from the run's own views and once with
intrinsics known beforehand; "point px" is what matters for pointing: the RMS pixel
error of the whole model predicting points around the board at 30 new poses (for
OpenCV's methods: their T8 with the decoupled rest and T6 re-averaged), over the points
the true camera sees (the truth's projection refuses points past its distortion
polynomial's turning radius, which it would otherwise fold back into the image). Then the
time of one 30-station solve and (--plan-study) how the T8-translation /
step-scale trade-off depends on the plan for the example rig.

    .venv/bin/python bench/calibration_accuracy.py [--rigs 6] [--noise 0.2] [--stations 25] [--plan-study]
        [--stations-study] [--ranges-study] [--coverage-study [--coverage-rigs 12]] [--only coverage]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from calibration import pose  # noqa: E402
from calibration.handeye import T_base_world_from_stations  # noqa: E402
from calibration.result import model_from_result  # noqa: E402
from calibration.model import T_base_tilt  # noqa: E402
from calibration import coverage as coverage_mod  # noqa: E402
from calibration import plan as plan_mod  # noqa: E402
from calibration.errors import CalibrationError  # noqa: E402
from calibration.plan import plan_steps  # noqa: E402
from calibration.solve import calibrate, decoupled_model  # noqa: E402
from calibration.synthetic import simulate_stations  # noqa: E402
from calibration.transforms import T_from_R_t, Rx, matrix_from_rotvec, rotation_error_rad  # noqa: E402
from drivers.sim.rig import load_rig  # noqa: E402

OPENCV_METHODS = {"TSAI": cv2.CALIB_HAND_EYE_TSAI, "PARK": cv2.CALIB_HAND_EYE_PARK,
                  "HORAUD": cv2.CALIB_HAND_EYE_HORAUD, "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
                  "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS}
PAN_RANGE_DEG = (-40.0, 40.0)
TILT_RANGE_DEG = (-30.0, 30.0)


def random_rig_model(base, rng, extended: bool):
    """A plausible head: the example rig with every parameter perturbed; board in view at (0, 0)."""
    m = base.copy()
    f = rng.uniform(900, 1400)
    K = np.array([[f * rng.uniform(0.995, 1.005), 0, 640 + rng.uniform(-20, 20)],
                  [0, f, 480 + rng.uniform(-20, 20)], [0, 0, 1]])
    dist = np.array([rng.uniform(-0.15, 0.0), rng.uniform(0.0, 0.08), rng.normal(0, 5e-4), rng.normal(0, 5e-4), 0.0])
    # Camera bolted roughly forward (cam z along tilt y) with a few degrees of error and cm offsets.
    R8 = Rx(-np.pi / 2) @ matrix_from_rotvec(rng.normal(0, 0.03, 3))
    T8 = T_from_R_t(R8, rng.uniform(-0.04, 0.04, 3))
    # Board facing the camera at 1.8-2.6 m, tilted by up to ~10 deg, centre near the line of sight.
    Z = rng.uniform(1.8, 2.6)
    R6 = Rx(-np.pi / 2) @ matrix_from_rotvec(rng.normal(0, 0.08, 3))
    c_world = np.array([0.7, 0.5, 0.0])
    c_base = np.array([rng.uniform(-0.1, 0.1), Z, rng.uniform(-0.1, 0.1)]) + T8[:3, 3]
    T6 = T_from_R_t(R6, c_base - R6 @ c_world)
    scale = 8.976e-4 * rng.uniform(0.98, 1.02)
    return m.copy(K=K, dist=dist, T_tilt_cam=T8, T_base_world=T6, pan_scale=scale,
                  tilt_scale=scale * rng.uniform(0.99, 1.01),
                  tilt_axis_offset=rng.choice([-1, 1]) * rng.uniform(0.005, 0.012) if extended else 0.0,
                  tilt_axis_skew=rng.normal(0, 0.003) if extended else 0.0)


def errors(T8, pan_scale, tilt_scale, truth, model=None):
    """(T8 rotation deg, T8 translation mm, worst relative scale error, pointing px): the last is the RMS
    pixel error of ``model`` predicting where points around the board appear at 30 new poses."""
    T8 = np.asarray(T8, float)
    return (float(np.degrees(rotation_error_rad(T8[:3, :3], truth.T_tilt_cam[:3, :3]))),
            float(1000 * np.linalg.norm(T8[:3, 3] - truth.T_tilt_cam[:3, 3])),
            float(max(abs(pan_scale / truth.pan_scale - 1), abs(tilt_scale / truth.tilt_scale - 1))),
            prediction_rms_px(model, truth) if model is not None else float("nan"))


def prediction_rms_px(model, truth, n_poses: int = 30) -> float:
    rng = np.random.default_rng(7)
    pts = rng.uniform([-1.0, -1.0, -0.5], [2.4, 2.0, 0.5], (300, 3))
    err = []
    for ps, ts in zip(rng.uniform(-0.6, 0.6, n_poses) / truth.pan_scale, rng.uniform(-0.45, 0.45, n_poses) / truth.tilt_scale):
        p_true = truth.project_steps(pts, ps, ts)
        ok = np.all(np.isfinite(p_true), axis=1) & np.all((p_true > 0) & (p_true < truth.image_size), axis=1)
        err.append(model.project_steps(pts[ok], ps, ts) - p_true[ok])
    e = np.concatenate(err)
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def run_rig(truth, board, st, known_intrinsics: bool):
    res = calibrate(st, truth.image_size, board, **({"K": truth.K, "dist": truth.dist} if known_intrinsics else {}))
    dec = res["decoupled"]
    dec_model = model_from_result({**res, **dec, "tilt_axis_offset": 0.0, "tilt_axis_skew": 0.0})
    out = {"paper (decoupled)": errors(dec["T_tilt_cam"], dec["pan"]["scale"], dec["tilt"]["scale"], truth, dec_model),
           "joint": errors(res["T_tilt_cam"], res["pan"]["scale"], res["tilt"]["scale"], truth,
                           model_from_result(res))}
    # Same poses as the decoupled method: its intrinsics, IPPE + LM per station.
    K, dist = np.array(dec["K"]), np.array(dec["dist"])
    used = [s for s, d in zip(st, res["stations_detail"]) if d["used"]]
    T1 = np.array([pose.estimate_pose(s.detection, K, dist).T_cam_world for s in used])
    ps, ts = dec["pan"]["scale"], dec["tilt"]["scale"]
    T9 = T_base_tilt(ps * np.array([s.pan_steps for s in used], float), ts * np.array([s.tilt_steps for s in used], float))
    for name, method in OPENCV_METHODS.items():
        try:
            R, t = cv2.calibrateHandEye(list(T9[:, :3, :3]), list(T9[:, :3, 3].reshape(-1, 3, 1)),
                                        list(T1[:, :3, :3]), list(T1[:, :3, 3].reshape(-1, 3, 1)), method=method)
            T = T_from_R_t(R, np.asarray(t).ravel())
            ok = np.all(np.isfinite(T)) and abs(np.linalg.det(T[:3, :3]) - 1) < 1e-3
        except cv2.error:
            ok = False
        if ok:   # a whole model around OpenCV's T8: the decoupled rest, T6 re-averaged with this T8
            T6, _, _ = T_base_world_from_stations(T9, T, T1)
            out[f"opencv {name}"] = errors(T, ps, ts, truth, dec_model.copy(T_tilt_cam=T, T_base_world=T6))
        else:
            out[f"opencv {name}"] = None
    return out, res


def accuracy_table(args):
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    rng = np.random.default_rng(20261213)
    tables: dict[bool, dict[str, list]] = {False: {}, True: {}}
    evidence: dict[bool, list] = {False: [], True: []}
    for k in range(args.rigs):
        truth = random_rig_model(base.model(), rng, extended=bool(k % 2))
        steps = plan_steps(np.radians(PAN_RANGE_DEG), np.radians(TILT_RANGE_DEG), args.stations,
                           truth.pan_scale, truth.tilt_scale)
        st = simulate_stations(truth, base.board, steps, noise_px=args.noise, rng=rng, min_corners=8)
        for known in (False, True):
            out, r = run_rig(truth, base.board, st, known)
            for name, e in out.items():
                tables[known].setdefault(name, []).append(e)
            evidence[known].append(joint_evidence(r, out["joint"]))
            if not known:
                res = r
        print(f"  rig {k}: f={truth.K[0, 0]:.0f} d={1000 * truth.tilt_axis_offset:+.1f} mm "
              f"s={np.degrees(truth.tilt_axis_skew):+.2f} deg -> axis model {res['axis_model']}, "
              f"d={1000 * res['tilt_axis_offset']:+.1f} mm, rms {res['rms_px']:.3f} px, "
              f"check {'ok' if res['model_check']['ok'] else 'FAILED'}", flush=True)
    for known in (False, True):
        best_rot = print_table(tables[known], args, "intrinsics known beforehand (an earlier intrinsics calibration; "
                               "here the truth), same for every method" if known else "intrinsics from the run's own "
                               "views (calibrateCamera; the joint fit refines them)")
        print_evidence(evidence[known], best_rot)


def joint_evidence(res, err):
    """What the joint fit says of its own T8 rotation: 1-sigma about the camera's x, y, z (deg), the
    largest |correlation| of cx, cy with it (nan when the intrinsics were not refined), and |error| / sigma."""
    u = res["uncertainty"]
    sig = np.degrees(np.array(u["T_tilt_cam_rotation_cam"]))
    given = u.get("T_tilt_cam_rotation_cam_given", {})
    rss = {k: float(np.degrees(np.linalg.norm(given[k]))) if k in given else float("nan")
           for k in ("tangential", "intrinsics")}
    return (*sig, float(np.linalg.norm(sig)), u.get("correlation_pp_t8_rotation", float("nan")),
            err[0] / float(np.linalg.norm(sig)), rss["tangential"], rss["intrinsics"])


def print_evidence(ev, best_rot):
    """The joint's own uncertainty next to the rotation target: when its 1-sigma is above the target, the
    data (not the solver) is the limit."""
    m = np.mean(ev, axis=0)
    target = best_rot / 5
    print(f"joint's own 1-sigma T8 rotation (its covariance; about camera x {m[0]:.4f}, y {m[1]:.4f}, optical axis "
          f"{m[2]:.4f} deg): {m[3]:.4f} deg rss = {m[3] / best_rot:.2f} of best OpenCV's error, against the target's "
          f"{target:.4f} deg; its actual error is {m[5]:.2f} sigma (mean over rigs)"
          + (f"; max |corr(cx or cy, T8 rotation)| {m[4]:.2f}" if np.isfinite(m[4]) else ""))
    if np.isfinite(m[7]):
        print(f"  the same data with p1, p2 known would give {m[6]:.4f} deg ({m[6] / best_rot:.2f} of best OpenCV's), "
              f"with all intrinsics known {m[7]:.4f} deg ({m[7] / best_rot:.2f}): the principal point and tangential "
              "distortion's near-degeneracy with the camera's turn about x, y is the limit, not the plan")


def print_table(rows, args, title):
    means = {}
    for name, es in rows.items():
        good = [e for e in es if e is not None]
        means[name] = (np.mean(good, axis=0) if good else None, len(good), len(es))
    cv_ok = {n: v for n, v in means.items() if n.startswith("opencv") and v[0] is not None and v[1] == v[2]}
    best_rot = min(cv_ok, key=lambda n: cv_ok[n][0][0])
    best_t = min(cv_ok, key=lambda n: cv_ok[n][0][1])
    print(f"\nT8 and step-scale errors against the truth, mean over {args.rigs} rigs "
          f"(synthetic detections, {args.noise} px noise, {args.stations} stations, pan {PAN_RANGE_DEG} deg, "
          f"tilt {TILT_RANGE_DEG} deg)\n{title}")
    print(f"{'method':20s} {'rot deg':>9s} {'t mm':>8s} {'scale rel':>10s} {'point px':>9s} {'rot/best':>9s} "
          f"{'t/best':>8s}  runs")
    for name, (m, ok, n) in means.items():
        if m is None:
            print(f"{name:20s} {'failed':>9s}{'':>47s}  0/{n}")
            continue
        print(f"{name:20s} {m[0]:9.4f} {m[1]:8.3f} {m[2]:10.2e} {m[3]:9.3f} {m[0] / cv_ok[best_rot][0][0]:9.2f} "
              f"{m[1] / cv_ok[best_t][0][1]:8.2f}  {ok}/{n}")
    j = means["joint"][0]
    print(f"best OpenCV: rotation {best_rot}, translation {best_t}")
    print(f"targets: joint rotation <= 1/5 of best OpenCV: {j[0] / cv_ok[best_rot][0][0]:.2f} "
          f"({'met' if j[0] <= cv_ok[best_rot][0][0] / 5 else 'NOT met'}); translation <= 1/2: "
          f"{j[1] / cv_ok[best_t][0][1]:.2f} ({'met' if j[1] <= cv_ok[best_t][0][1] / 2 else 'NOT met'})")
    return float(cv_ok[best_rot][0][0])


def timing(args):
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    truth = base.model()
    steps = plan_steps(np.radians(PAN_RANGE_DEG), np.radians(TILT_RANGE_DEG), 30, truth.pan_scale, truth.tilt_scale)
    st = simulate_stations(truth, base.board, steps, noise_px=args.noise, rng=np.random.default_rng(5), min_corners=8)
    t0 = time.perf_counter()
    res = calibrate(st, truth.image_size, base.board)
    dt = time.perf_counter() - t0
    n = sum(len(s.detection.pixels) for s in st)
    print(f"\nsolve time, 30 stations ({len(st)} seeing the board, {n} corners, intrinsics + poses + step fits + "
          f"hand-eye + joint refinement with the axis-model test): {dt:.2f} s ({res['refine']['nfev']} evaluations "
          "in the final fit)")


def plan_study(args):
    """The weak spot: T8's translation vs the step scales, for narrow and wide plans; and T8's rotation, whose
    4-seed error is noisy: its 1-sigma (the joint's covariance) barely moves with the plan."""
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    truth = base.model()
    print("\nplan study, example rig (board 1.4 x 1.0 m at 2 m, f = 1100 px), mean over 4 seeds:")
    print(f"{'pan deg':>8s} {'tilt deg':>8s} {'stations':>8s} {'corr(t8,scale)':>15s} {'t8 err mm':>10s} "
          f"{'t8 sigma mm':>11s} {'scale err':>10s} {'rot err deg':>11s} {'rot sigma deg':>13s}")
    for pan, tilt, n in ((10, 7, 25), (20, 14, 25), (35, 22, 25), (40, 30, 25), (45, 30, 25), (40, 30, 40)):
        acc = []
        for seed in range(4):
            steps = plan_steps(np.radians([-pan, pan]), np.radians([-tilt, tilt]), n, truth.pan_scale, truth.tilt_scale)
            st = simulate_stations(truth, base.board, steps, noise_px=args.noise, rng=np.random.default_rng(100 + seed),
                                   min_corners=8)
            try:
                res = calibrate(st, truth.image_size, base.board)
            except Exception as e:  # noqa: BLE001 - a plan that fails is a finding here
                print(f"{pan:8.0f} {tilt:8.0f} {n:8d}  failed: {e}")
                break
            e = errors(res["T_tilt_cam"], res["pan"]["scale"], res["tilt"]["scale"], truth)
            u = res["uncertainty"]
            acc.append((u["correlation_t8_scale"], e[1], 1000 * np.linalg.norm(u["T_tilt_cam_t"]), e[2], e[0],
                        float(np.degrees(np.linalg.norm(u["T_tilt_cam_rotation_cam"])))))
        else:
            a = np.mean(acc, axis=0)
            print(f"{pan:8.0f} {tilt:8.0f} {n:8d} {a[0]:15.2f} {a[1]:10.2f} {a[2]:11.2f} {a[3]:10.1e} {a[4]:11.4f} "
                  f"{a[5]:13.4f}",
                  flush=True)


def stations_study(args):
    """Joint vs best OpenCV T8 rotation as the plan gets more stations (same ranges), with intrinsics from
    the views: both get better with more corners, so the ratio tells whether the rotation target is a
    matter of data or of method."""
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    print(f"\nstations study, intrinsics from the views, mean over the first {args.rigs} rigs "
          "(T8 rotation, deg):")
    print(f"{'stations':>8s} {'joint err':>10s} {'joint sigma':>11s} {'best OpenCV':>11s} {'ratio':>6s} "
          f"{'sigma/OpenCV':>12s}")
    for n in (25, 50, 100):
        rng = np.random.default_rng(20261213)
        rows = []
        for k in range(args.rigs):
            truth = random_rig_model(base.model(), rng, extended=bool(k % 2))
            steps = plan_steps(np.radians(PAN_RANGE_DEG), np.radians(TILT_RANGE_DEG), n, truth.pan_scale,
                               truth.tilt_scale)
            st = simulate_stations(truth, base.board, steps, noise_px=args.noise, rng=rng, min_corners=8)
            out, res = run_rig(truth, base.board, st, False)
            best = min(e[0] for name, e in out.items() if name.startswith("opencv") and e is not None)
            rows.append((out["joint"][0], joint_evidence(res, out["joint"])[3], best))
        j, sg, b = np.mean(rows, axis=0)
        print(f"{n:8d} {j:10.4f} {sg:11.4f} {b:11.4f} {j / b:6.2f} {sg / b:12.2f}", flush=True)


def ranges_study(args):
    """Joint vs best OpenCV T8 rotation (and the joint's translation, scale, pointing) for other default ranges,
    intrinsics from the views, on the same rigs for every plan (rigs and noise drawn from separate streams)."""
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    rng = np.random.default_rng(20261213)
    truths = [random_rig_model(base.model(), rng, extended=bool(k % 2)) for k in range(args.rigs)]
    print(f"\nranges study, intrinsics from the views, mean over {args.rigs} rigs (same rigs for every plan):")
    print(f"{'pan deg':>8s} {'tilt deg':>8s} {'stations':>8s} {'seen':>5s} {'rot err':>8s} {'rot sigma':>9s} "
          f"{'best OpenCV':>11s} {'ratio':>6s} {'t mm':>6s} {'t/best':>6s} {'scale rel':>9s} {'point px':>8s} {'(max)':>7s} "
          f"{'cover':>5s}")
    for pan, tilt, n in ((30, 20, 25), (35, 25, 25), (40, 30, 25), (45, 35, 25), (40, 30, 30)):
        rows = []
        for k, truth in enumerate(truths):
            steps = plan_steps(np.radians([-pan, pan]), np.radians([-tilt, tilt]), n, truth.pan_scale, truth.tilt_scale)
            st = simulate_stations(truth, base.board, steps, noise_px=args.noise, rng=np.random.default_rng(1000 + k),
                                   min_corners=8)
            out, res = run_rig(truth, base.board, st, False)
            cv = [e for name, e in out.items() if name.startswith("opencv") and e is not None]
            rows.append((len(st), *out["joint"], joint_evidence(res, out["joint"])[3], min(e[0] for e in cv),
                         min(e[1] for e in cv), res["coverage"]["radius_fraction"]))
        # (The point px mean used to be a median: the truth's own distortion polynomial folded points
        # 65-80 deg off axis back into the image, 200-1200 px "errors" on 2 of 12 rigs; HeadModel.project
        # now refuses points past the polynomial's turning radius.)
        m = np.mean(rows, axis=0)
        worst = max(r[4] for r in rows)
        print(f"{pan:8.0f} {tilt:8.0f} {n:8d} {m[0]:5.1f} {m[1]:8.4f} {m[5]:9.4f} {m[6]:11.4f} {m[1] / m[6]:6.2f} "
              f"{m[2]:6.2f} {m[2] / m[7]:6.2f} {m[3]:9.2e} {m[4]:8.3f} {worst:7.3f} {m[8]:5.2f}", flush=True)


def corner_pixels(image_size, per_cell: int = 4, rng=None):
    """Target pixels (M, 2) spread over the four corner cells of the coverage grid."""
    rng = np.random.default_rng(3) if rng is None else rng
    w, h = image_size
    gx, gy = coverage_mod.GRID
    cw, ch = w / gx, h / gy
    out = []
    for x0, y0 in ((0, 0), (w - cw, 0), (0, h - ch), (w - cw, h - ch)):
        out.append(rng.uniform([x0, y0], [x0 + cw, y0 + ch], (per_cell, 2)) - 0.5)
    return np.concatenate(out)


def corner_error_px(model, truth, n_poses: int = 20) -> float:
    """RMS px between where ``model`` and the truth see world points that the truth sees in the image's corner
    cells (at 1-10 m, 20 poses): the pointing error where the distortion is least supported."""
    rng = np.random.default_rng(11)
    err = []
    for ps, ts in zip(rng.uniform(-0.6, 0.6, n_poses) / truth.pan_scale, rng.uniform(-0.45, 0.45, n_poses) / truth.tilt_scale):
        pan, tilt = truth.angles_from_steps(ps, ts)
        px = corner_pixels(truth.image_size, rng=rng)
        origin, d = truth.ray_world(px, pan, tilt)
        P = origin + d * rng.uniform(1.0, 10.0, (len(px), 1))
        e = model.project(P, *model.angles_from_steps(ps, ts)) - truth.project(P, pan, tilt)
        err.append(e[np.all(np.isfinite(e), axis=1)])
    e = np.concatenate(err)
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def coverage_study(args):
    """The default plan's coverage of the image before (Halton spread of the stations that move both axes) and
    after (those planned from the decoupled model of the single-axis sweeps, calibration.plan.coverage_plan), on
    the same seeded rigs and noise. Detections are where the ChArUco detector finds corners: those whose markers
    are whole in the image (what rendered images give: the prediction matches the detector's corner counts)."""
    base = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    nominal = base.model()                         # the unit's nominal scales turn the plan's angles into steps
    scales = (nominal.pan_scale, nominal.tilt_scale)
    ranges = (plan_mod.DEFAULT_PAN_RANGE, plan_mod.DEFAULT_TILT_RANGE)
    rng = np.random.default_rng(20261213)
    truths = [random_rig_model(base.model(), rng, extended=bool(k % 2)) for k in range(args.coverage_rigs)]
    print(f"\ncoverage study: default plan ({args.stations} stations, pan {np.degrees(ranges[0])} deg, tilt "
          f"{np.degrees(ranges[1])} deg), {len(truths)} seeded rigs, {args.noise} px noise, detections where the "
          "ChArUco detector finds corners (markers whole in the image)")
    print("warns: the coverage warning (each image corner reached >= "
          f"{coverage_mod.MIN_CORNER_REACH:.0%}); old rule: the one before it (farthest detection >= 90%)")
    print(f"{'rig':>3s} {'plan':>6s} {'used':>4s} {'cells':>5s} {'reach min':>9s} {'reach max':>9s} "
          f"{'warns':>5s} {'old rule':>8s} {'corner px':>9s} {'point px':>8s}  plan's own warning")
    rows = {"before": [], "after": []}
    failed = {"before": 0, "after": 0}
    for k, truth in enumerate(truths):
        ref, pan_only, tilt_only, mixed = plan_mod.layout(*ranges, args.stations)
        to_steps = [(int(round(a / scales[0])), int(round(b / scales[1]))) for a, b in [ref, *pan_only, *tilt_only]]
        halton = [(int(round(a / scales[0])), int(round(b / scales[1]))) for a, b in mixed]

        def look(steps, seed):
            return simulate_stations(truth, base.board, steps, noise_px=args.noise, rng=np.random.default_rng(seed),
                                     min_corners=12, whole_markers=True)
        sweeps = look(to_steps, 500 + k)
        plans = {"before": (halton, "")}
        try:
            nominal_k = decoupled_model(sweeps, truth.image_size)
            cp = plan_mod.coverage_plan(nominal_k, base.board, *ranges, len(halton), scales,
                                        seen=np.concatenate([s.detection.pixels for s in sweeps]))
            plans["after"] = (cp.stations, cp.message)
        except Exception as e:  # noqa: BLE001 - a plan that fails is a finding here
            plans["after"] = (halton, f"planning failed: {e}")
        for name, (steps, warning) in plans.items():
            st = sweeps + look(steps, 900 + k)
            try:
                res = calibrate(st, truth.image_size, base.board)
            except CalibrationError as e:
                failed[name] += 1
                print(f"{k:3d} {name:>6s} {len(st):4d}  calibration failed: {e}"[:150], flush=True)
                continue
            px = np.concatenate([s.detection.pixels for s in st])
            reach = coverage_mod.corner_reach(truth, px)
            cov = res["coverage"]
            model = model_from_result(res)
            row = (len(st), int(np.sum(cov["grid"])), reach.min(), reach.max(), not cov["ok"],
                   corner_error_px(model, truth), prediction_rms_px(model, truth), cov["radius_fraction"] < 0.9)
            rows[name].append(row)
            print(f"{k:3d} {name:>6s} {row[0]:4d} {row[1]:5d} {row[2]:9.3f} {row[3]:9.3f} {'yes' if row[4] else 'no':>5s} "
                  f"{'yes' if row[7] else 'no':>8s} {row[5]:9.3f} {row[6]:8.3f}  {warning[:90]}", flush=True)
    print(f"\n{'plan':>6s} {'cells (of 48)':>13s} {'all cells':>9s} {'reach min':>9s} {'warning rate':>12s} "
          f"{'old rule':>8s} {'corner px':>9s} {'point px':>8s}   (mean over the rigs that calibrated)")
    means = {}
    for name, r in rows.items():
        if not r:
            print(f"{name:>6s} no rig calibrated")
            return
        a = np.array(r, dtype=float)
        means[name] = a.mean(axis=0)
        print(f"{name:>6s} {means[name][1]:13.1f} {np.mean(a[:, 1] == 48):9.0%} {means[name][2]:9.3f} "
              f"{means[name][4]:12.0%} {means[name][7]:8.0%} {means[name][5]:9.3f} {means[name][6]:8.3f}"
              f"   {len(r)} of {len(truths)} rigs" + (f" ({failed[name]} failed to calibrate)" if failed[name] else ""))
    b, a = means["before"], means["after"]
    print(f"after / before: corner px {a[5] / b[5]:.2f}, point px {a[6] / b[6]:.2f}, warning rate "
          f"{a[4]:.0%} vs {b[4]:.0%}, all cells {np.mean(np.array(rows['after'])[:, 1] == 48):.0%} vs "
          f"{np.mean(np.array(rows['before'])[:, 1] == 48):.0%}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=6)
    ap.add_argument("--noise", type=float, default=0.2, help="pixel noise std (px)")
    ap.add_argument("--stations", type=int, default=25)
    ap.add_argument("--plan-study", action="store_true", help="also tabulate the T8/scale trade-off per plan")
    ap.add_argument("--stations-study", action="store_true",
                    help="also tabulate joint vs OpenCV T8 rotation for 25, 50, 100 stations")
    ap.add_argument("--ranges-study", action="store_true",
                    help="also tabulate joint vs OpenCV T8 rotation for other default pan/tilt ranges")
    ap.add_argument("--coverage-study", action="store_true",
                    help="also compare the image coverage of the default plan's Halton stations with the "
                         "coverage-planned ones (calibration.plan.coverage_plan)")
    ap.add_argument("--coverage-rigs", type=int, default=12, help="rigs in the coverage study (default 12)")
    ap.add_argument("--only", choices=("coverage",), help="run only that study (skip the accuracy table)")
    args = ap.parse_args(argv)
    print("calibration accuracy on SYNTHETIC detections (projected corners + Gaussian noise), not rendered images")
    t0 = time.perf_counter()
    if args.only == "coverage":
        coverage_study(args)
        print(f"\ntotal {time.perf_counter() - t0:.0f} s")
        return
    accuracy_table(args)
    timing(args)
    if args.plan_study:
        plan_study(args)
    if args.stations_study:
        stations_study(args)
    if args.ranges_study:
        ranges_study(args)
    if args.coverage_study:
        coverage_study(args)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
