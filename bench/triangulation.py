"""Benchmark of triangulation: ``python bench/triangulation.py [--quick]``.

Over seeded head layouts (two and three heads round the board, one of them with the heads at very
different distances from the target), target distances and pixel noise, with exact calibrations:

- the RMS 3D error of ``calibration.triangulation`` (the optimal method: LM on the reprojection
  error through the distortion) beside OpenCV's ``cv2.triangulatePoints`` (linear DLT on undistorted
  normalised points, the same poses; for three heads the same DLT on all rows, checked against
  OpenCV's for two) and the midpoint of the rays;
- beside the Cramer-Rao bound of the same geometry, sqrt(mean trace((J^T Sigma^-1 J)^-1)) with J the
  pixels' Jacobian in the point (finite differences of the model's projection, at the truth);
- the reported covariance's calibration: how often the truth falls inside its 1 and 2 sigma ellipsoid
  (chi-square 3 dof: nominal 68.3 % and 95.4 %), with pixel noise alone and with each calibration's
  error drawn from its covariance as well.

Targets: ours within 1.05x the bound; better than linear wherever the two differ by more than the noise
of the comparison (2 standard errors of the paired difference of squared errors).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

import cv2
import numpy as np
from scipy.stats import chi2

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from calibration import synthetic_heads as sh  # noqa: E402
from calibration import head_views as hv  # noqa: E402
from calibration import triangulation as tr  # noqa: E402
from calibration.reposition import solve  # noqa: E402
from drivers.sim.rig import load_rig  # noqa: E402

BOARD_CENTRE = np.array([0.7, 0.5, 0.0])
Q68, Q95 = chi2.ppf(0.6827, 3), chi2.ppf(0.9545, 3)


def lens(rng, base):
    f = rng.uniform(900, 1600)
    K = np.array([[f, 0, rng.uniform(600, 680)], [0, f * rng.uniform(0.998, 1.002), rng.uniform(450, 510)], [0, 0, 1]])
    return base.copy(K=K, dist=np.array([rng.uniform(-0.3, -0.05), rng.uniform(0.0, 0.12), 0, 0, 0]))


def layouts(base, rng):
    """(name, [models]) seeded layouts, all in base's world."""
    out = []
    for k in range(2):
        ang = rng.uniform(20, 60)
        out.append((f"2 heads {ang:.0f} deg apart", [lens(rng, base), sh.moved_about(lens(rng, base), math.radians(ang),
                                                                                     BOARD_CENTRE)]))
    # one head near the targets, one 4 m behind it and off to the side
    far = sh.moved_about(lens(rng, base), math.radians(35), BOARD_CENTRE)
    c = sh.camera_centre_world(far)
    back = c - BOARD_CENTRE
    back[1] = 0.0
    farther = sh.moved_about(far, 0.0, BOARD_CENTRE, shift_world=4.0 * back / np.linalg.norm(back))
    out.append(("2 heads, one 4 m farther", [lens(rng, base), farther]))
    for k in range(2):
        a1, a2 = rng.uniform(20, 50), -rng.uniform(20, 50)
        heads = [lens(rng, base)] + [sh.moved_about(lens(rng, base), math.radians(a), BOARD_CENTRE) for a in (a1, a2)]
        out.append((f"3 heads {a1:.0f}/{a2:.0f} deg", heads))
    return out


def targets(models, dist, n, rng):
    """n points about ``dist`` metres from the heads' centroid (towards the board), the steps that centre their
    centroid in every head, or None when a head can't see them."""
    centres = np.array([sh.camera_centre_world(m) for m in models])
    mid = centres.mean(axis=0)
    d = BOARD_CENTRE - mid
    d /= np.linalg.norm(d)
    C = mid + dist * d
    try:
        steps = np.array([[s.pan_steps, s.tilt_steps] for s in (solve(m, C) for m in models)], float)
    except Exception:
        return None
    P = C + rng.uniform(-1, 1, (4 * n, 3)) * 0.12 * dist
    ok = np.ones(len(P), bool)
    for m, st in zip(models, steps):
        px = tr.pixels_at_steps(m, P, st)
        w, h = m.image_size
        with np.errstate(invalid="ignore"):
            ok &= np.isfinite(px).all(axis=1) & (px[:, 0] > 20) & (px[:, 0] < w - 20)
            ok &= (px[:, 1] > 20) & (px[:, 1] < h - 20)
    P = P[ok][:n]
    return (P, steps) if len(P) == n else None


def crb_trace(models, P, steps, sigma):
    """trace((J^T J / sigma^2)^-1) (N,) at the true points: finite differences of the projection."""
    N = len(P)
    J = np.zeros((N, 2 * len(models), 3))
    h = 1e-6 * np.maximum(1.0, np.abs(P).max())
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        for k, (m, st) in enumerate(zip(models, steps)):
            J[:, 2 * k:2 * k + 2, i] = (tr.pixels_at_steps(m, P + e, st) - tr.pixels_at_steps(m, P - e, st)) / (2 * h)
    F = np.einsum("nki,nkj->nij", J, J) / sigma ** 2
    return np.trace(np.linalg.inv(F), axis1=1, axis2=2)


def linear_dlt(models, steps, pixels):
    """DLT on undistorted normalised points, all views' rows (OpenCV's triangulatePoints for two)."""
    N, H = pixels.shape[:2]
    A = np.zeros((N, 2 * H, 4))
    for k, (m, st) in enumerate(zip(models, steps)):
        T = tr.T_cam_world_at(m, st[None])[0][:3]
        xy = cv2.undistortPoints(pixels[:, k].reshape(-1, 1, 2), m.K, m.dist).reshape(-1, 2)
        A[:, 2 * k] = xy[:, :1] * T[2] - T[0]
        A[:, 2 * k + 1] = xy[:, 1:] * T[2] - T[1]
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1]
    return Xh[:, :3] / Xh[:, 3:]


def opencv_two(models, steps, pixels):
    P = [tr.T_cam_world_at(m, st[None])[0][:3] for m, st in zip(models[:2], steps[:2])]
    xy = [cv2.undistortPoints(pixels[:, k].reshape(-1, 1, 2), m.K, m.dist).reshape(-1, 2).T
          for k, m in enumerate(models[:2])]
    Xh = cv2.triangulatePoints(P[0], P[1], xy[0], xy[1])
    return (Xh[:3] / Xh[3]).T


def run(quick: bool) -> int:
    t0 = time.perf_counter()
    base = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml").model()
    rng = np.random.default_rng(2024)
    lays = layouts(base, rng)
    dists = (1.0, 3.0, 10.0)
    sigmas = (0.1, 0.5, 2.0)
    n_pts, trials = (100, 10) if quick else (150, 15)
    print(f"triangulation benchmark: {len(lays)} layouts x {len(dists)} distances x {len(sigmas)} pixel noises, "
          f"{n_pts} points x {trials} noise draws each (seed 2024)\n")
    hdr = (f"{'layout':28s} {'dist':>5s} {'sigma':>5s} {'angle':>6s} {'CRB mm':>9s} {'ours/CRB':>8s} "
           f"{'+-':>5s} {'cv2/CRB':>8s} {'mid/CRB':>8s} {'ours vs linear':>16s} {'in 1s':>6s} {'in 2s':>6s}")
    print(hdr)
    print("-" * len(hdr))
    worst_ratio, worse_than_linear, cover1, cover2, checked = 0.0, 0, [], [], 0
    over_target, ratios, lin_ratios = 0, [], []
    opencv_checked = False
    for name, models in lays:
        H = len(models)
        views = [hv.View(f"h{k}", m, 1.0) for k, m in enumerate(models)]
        for dist in dists:
            sc = targets(models, dist, n_pts, rng)
            if sc is None:
                print(f"{name:28s} {dist:5.1f}  (a head can't see the targets: skipped)")
                continue
            P, steps = sc
            truth_px = np.stack([tr.pixels_at_steps(m, P, st) for m, st in zip(models, steps)], axis=1)
            for sigma in sigmas:
                vs = [hv.View(v.head, v.model, sigma) for v in views]
                crb = crb_trace(models, P, steps, sigma)
                e_ours, e_lin, e_mid, m2 = [], [], [], []
                angle = None
                for _ in range(trials):
                    pix = truth_px + rng.normal(0.0, sigma, truth_px.shape)
                    pts = tr.triangulate_points(vs, pix, steps)
                    lin = linear_dlt(models, steps, pix)
                    if H == 2 and not opencv_checked:
                        assert np.allclose(opencv_two(models, steps, pix), lin, atol=1e-6 * dist), "DLT != OpenCV"
                        opencv_checked = True
                    if H == 2:
                        lin = opencv_two(models, steps, pix)
                    e_ours.append(np.sum((pts.world - P) ** 2, axis=1))
                    e_lin.append(np.sum((lin - P) ** 2, axis=1))
                    e_mid.append(np.sum((pts.linear - P) ** 2, axis=1))
                    m2.append(pts.mahalanobis2(P))
                    angle = float(np.median(pts.angle_deg))
                e_ours, e_lin, e_mid, m2 = (np.concatenate(x) for x in (e_ours, e_lin, e_mid, m2))
                bound = math.sqrt(np.mean(crb))
                r_ours = math.sqrt(np.mean(e_ours)) / bound
                # the ratio's own sampling error (half the relative error of the mean squared error)
                se_r = 0.5 * r_ours * e_ours.std(ddof=1) / (e_ours.mean() * math.sqrt(len(e_ours)))
                if r_ours - 2 * se_r > 1.05:
                    over_target += 1
                ratios.append(r_ours)
                r_lin = math.sqrt(np.mean(e_lin)) / bound
                lin_ratios.append(r_lin)
                r_mid = math.sqrt(np.mean(e_mid)) / bound
                diff = e_lin - e_ours
                se = diff.std(ddof=1) / math.sqrt(len(diff))
                if abs(diff.mean()) <= 2 * se:
                    verdict = "same (in noise)"
                elif diff.mean() > 0:
                    verdict = f"better {math.sqrt(np.mean(e_lin) / np.mean(e_ours)):.3f}x"
                else:
                    verdict = "WORSE"
                    worse_than_linear += 1
                c1, c2 = float(np.mean(m2 < Q68)), float(np.mean(m2 < Q95))
                cover1.append(c1)
                cover2.append(c2)
                worst_ratio = max(worst_ratio, r_ours)
                checked += 1
                print(f"{name:28s} {dist:5.1f} {sigma:5.1f} {angle:6.1f} {1e3 * bound:9.3f} {r_ours:8.3f} "
                      f"{se_r:5.3f} {r_lin:8.3f} {r_mid:8.3f} {verdict:>16s} {100 * c1:5.1f}% {100 * c2:5.1f}%")

    t1 = time.perf_counter()
    # with the calibrations' own errors as well: every calibration drawn from its covariance
    print("\nwith calibration errors (each head's calibration drawn from the covariance its calibration reports, "
          "0.3 px pixel noise, 2 m):")
    rig = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    cal_cover = []
    for name, models in lays:
        covs = [sh.calibration_covariance(m, rig.board, seed=k) for k, m in enumerate(models)]
        m2_all, m2_pix = [], []
        # few points a draw: the points of one draw share its calibration error, so the draws are the samples
        for draw in range(50 if quick else 150):
            sc = targets(models, 2.0, 6, rng)
            if sc is None:
                break
            P, steps = sc
            ests = [sh.draw_calibration(m, c, rng) for m, c in zip(models, covs)]
            pix = np.stack([tr.pixels_at_steps(m, P, st) for m, st in zip(models, steps)], axis=1)
            pix = pix + rng.normal(0.0, 0.3, pix.shape)
            full = tr.triangulate_points([hv.View(f"h{k}", e, 0.3, c) for k, (e, c) in enumerate(zip(ests, covs))],
                                         pix, steps)
            only = tr.triangulate_points([hv.View(f"h{k}", e, 0.3) for k, e in enumerate(ests)], pix, steps)
            m2_all.append(full.mahalanobis2(P))
            m2_pix.append(only.mahalanobis2(P))
        if not m2_all:
            continue
        a, p = np.concatenate(m2_all), np.concatenate(m2_pix)
        cal_cover.append((np.mean(a < Q68), np.mean(a < Q95)))
        print(f"  {name:28s} {draw + 1:3d} draws x 6  propagated: in 1s {100 * np.mean(a < Q68):5.1f}%  in 2s "
              f"{100 * np.mean(a < Q95):5.1f}%   pixel noise only: in 1s {100 * np.mean(p < Q68):5.1f}%  "
              f"in 2s {100 * np.mean(p < Q95):5.1f}%")

    print(f"\nsummary over {checked} configurations:")
    print(f"  ours / Cramer-Rao bound: mean {np.mean(ratios):.4f}, worst configuration {worst_ratio:.3f}; "
          f"configurations above 1.05 by more than 2 standard errors: {over_target} (target 0)")
    print(f"  linear (cv2.triangulatePoints / DLT) / Cramer-Rao bound: mean {np.mean(lin_ratios):.4f}, worst "
          f"{max(lin_ratios):.3f}; ours / linear: best {min(r / q for r, q in zip(ratios, lin_ratios)):.3f}")
    print(f"  configurations where the linear method beat ours by more than the noise: {worse_than_linear} (target 0)")
    print(f"  coverage, pixel noise: 1 sigma {100 * np.mean(cover1):.1f}% (range {100 * min(cover1):.1f}-"
          f"{100 * max(cover1):.1f}), 2 sigma {100 * np.mean(cover2):.1f}% (range {100 * min(cover2):.1f}-"
          f"{100 * max(cover2):.1f}); nominal 68.3 / 95.4")
    if cal_cover:
        c = np.array(cal_cover)
        print(f"  coverage, pixel noise + calibration errors: 1 sigma {100 * c[:, 0].mean():.1f}%, 2 sigma "
              f"{100 * c[:, 1].mean():.1f}%")
    t2 = time.perf_counter()
    print(f"  time {t2 - t0:.1f} s (accuracy {t1 - t0:.1f} s, calibration errors {t2 - t1:.1f} s)")
    return 0 if over_target == 0 and worse_than_linear == 0 else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer points and draws")
    return run(ap.parse_args().quick)


if __name__ == "__main__":
    sys.exit(main())
