"""Benchmark of target repositioning (paper section 4): ``python bench/reposition.py``.

On the same problems (the example FLIR rig with a 10 mm tilt-axis offset and
a skew, world points at 0.5-30 m, target pixels all over the image):

- per-solve time of ``calibration.reposition.solve`` against plain
  ``scipy.optimize.least_squares`` on eq. 23 (the model's own projection,
  2-point numeric Jacobian), started from the current position and, for a
  fairer race, from our closed-form start; both then rounded to whole steps;
- accuracy: the continuous optimum's miss and the rounded error, against the
  quantisation limit (half a step seen through the lens, 0.5 * scale * f px);
- batch throughput of ``solve_batch`` for 10 000 targets.

Prints a table with ratios. Target: 10x faster than least_squares at equal accuracy.
"""

from __future__ import annotations

import math
import pathlib
import sys
import time

import numpy as np
from scipy.optimize import least_squares

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from calibration import reposition as rp  # noqa: E402
from calibration.chain import SCALAR, Chain  # noqa: E402
from calibration import transforms as tf  # noqa: E402
from drivers.sim.rig import load_rig  # noqa: E402


def problems(model, n, rng):
    az = rng.uniform(-2.6, 2.6, n)
    el = rng.uniform(-0.7, 0.45, n)
    dist = np.exp(rng.uniform(np.log(0.5), np.log(30.0), n))
    # directions in the base frame as the camera sees them at pan 0 (looking along base +y)
    d = np.stack([-np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)], axis=1)
    pts = tf.apply(tf.invert(model.T_base_world), d * dist[:, None])
    pix = rng.uniform([20, 20], [model.image_size[0] - 20, model.image_size[1] - 20], (n, 2))
    return pts, pix


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def scipy_solve(model, P, px, x0, limits):
    """Plain least_squares on eq. 23 with the model's projection, then nearest-step rounding."""
    def fun(x):
        r = model.project(P[None], x[0], x[1])[0] - px
        return np.where(np.isfinite(r), r, 1e6)

    sol = least_squares(fun, x0, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    sp, st = model.steps_from_angles(sol.x[0], sol.x[1])
    miss = float(np.linalg.norm(fun(sol.x)))
    ps, ts = round(float(sp)), round(float(st))
    err = float(np.linalg.norm(model.project_steps(P[None], ps, ts)[0] - px))
    ok = (limits[0][0] <= ps <= limits[0][1] and limits[1][0] <= ts <= limits[1][1]
          and model.points_cam(P[None], *model.angles_from_steps(ps, ts))[0, 2] > 0)
    return miss, err, ok


def main() -> int:
    rig = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    model = rig.model().copy(tilt_axis_offset=0.01, tilt_axis_skew=0.003)
    limits = (rig.head.pan_limits, rig.head.tilt_limits)
    rng = np.random.default_rng(7)
    pts, pix = problems(model, 400, rng)
    pre = rp.solve_batch(model, pts, pix, limits=limits, errors="mask")
    pts, pix = pts[pre.ok][:200], pix[pre.ok][:200]
    n = len(pts)
    f = float(model.K[0, 0])
    quant = 0.5 * model.pan_scale * f

    # ours, one call per target
    for P, px in zip(pts[:20], pix[:20]):          # warm up
        rp.solve(model, P, px, limits=limits)
    # best of three runs: the machine is shared, the minimum is the solver's own cost
    t_ours = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        ours = [rp.solve(model, P, px, limits=limits) for P, px in zip(pts, pix)]
        t_ours = min(t_ours, (time.perf_counter() - t0) / n)
    miss_ours = []
    for s, P, px in zip(ours, pts, pix):
        a, b = model.angles_from_steps(*s.exact_steps)
        miss_ours.append(np.linalg.norm(model.project(P[None], a, b)[0] - px))
    err_ours = np.array([s.error_px for s in ours])

    rows = []
    for label, start in (("least_squares from current (0, 0)", "zero"),
                         ("least_squares from our closed-form start", "ours")):
        c = Chain(model)
        x0s = []
        for P, px in zip(pts, pix):
            if start == "zero":
                x0s.append(np.array(model.angles_from_steps(0, 0), dtype=float))
            else:
                X, Y, Z = c.base_from_world(*P)
                ray = model.ray_cam(px[None])[0]
                # of the two branches' starts, the one within the limits nearest (0, 0), as solve() picks
                best = None
                for pa, ta in c.starts(X, Y, Z, *ray, SCALAR):
                    pa, ta = wrap(pa), wrap(ta)
                    sp, st = model.steps_from_angles(pa, ta)
                    inside = limits[0][0] <= sp <= limits[0][1] and limits[1][0] <= st <= limits[1][1]
                    cost = (not inside, max(abs(pa), abs(ta)))
                    if best is None or cost < best[0]:
                        best = (cost, np.array([pa, ta]))
                x0s.append(best[1])
        t = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            res = [scipy_solve(model, P, px, x0, limits) for P, px, x0 in zip(pts, pix, x0s)]
            t = min(t, (time.perf_counter() - t0) / n)
        miss = np.array([r[0] for r in res])
        err = np.array([r[1] for r in res])
        good = np.array([r[2] for r in res]) & (miss < 1e-3)
        rows.append((label, t, miss, err, good))

    # batch throughput
    big_pts, big_pix = problems(model, 10_000, np.random.default_rng(11))
    rp.solve_batch(model, big_pts[:100], big_pix[:100], limits=limits, errors="mask")
    t_batch = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        big = rp.solve_batch(model, big_pts, big_pix, limits=limits, errors="mask")
        t_batch = min(t_batch, time.perf_counter() - t0)

    print(f"reposition benchmark: {n} targets on {rig.source.split('/')[-1]} + 10 mm axis offset, "
          f"f = {f:.0f} px, step = {math.degrees(model.pan_scale) * 3600:.1f} arcsec")
    print(f"quantisation limit (half a step through the lens): 0.5 * scale * f = {quant:.3f} px per axis, "
          f"{quant * math.sqrt(2):.3f} px on the diagonal")
    print()
    hdr = f"{'solver':44s} {'per solve':>10s} {'ratio':>7s} {'solved':>7s} {'miss max px':>12s} " \
          f"{'err med px':>11s} {'err max px':>11s}"
    print(hdr)
    print("-" * len(hdr))
    print(f"{'reposition.solve (GN, analytic J, best nbr)':44s} {t_ours * 1e3:8.3f}ms {1.0:7.1f} "
          f"{n:4d}/{n:<3d}{max(miss_ours):12.2e} {np.median(err_ours):11.3f} {err_ours.max():11.3f}")
    for label, t, miss, err, good in rows:
        mm = f"{miss[good].max():12.2e}" if good.any() else f"{'-':>12s}"
        em = f"{np.median(err[good]):11.3f} {err[good].max():11.3f}" if good.any() else f"{'-':>11s} {'-':>11s}"
        print(f"{label:44s} {t * 1e3:8.3f}ms {t / t_ours:7.1f} {good.sum():4d}/{n:<3d}{mm} {em}")
    print()
    print(f"batch: {len(big)} targets in {t_batch * 1e3:.0f} ms = {len(big) / t_batch:,.0f} solves/s "
          f"({big.ok.sum()} within the limits; {t_batch / len(big) * 1e6:.1f} us per target, "
          f"{t_ours / (t_batch / len(big)):.0f}x a single call)")
    ok = np.nonzero(big.ok)[0][:2000]
    # the local limit: half a step on each axis through the lens at that pixel (distortion and the
    # image edge make a step look longer than scale * f), from the analytic Jacobian
    bound = np.array([0.5 * (np.linalg.norm(J[:, 0]) * model.pan_scale + np.linalg.norm(J[:, 1]) * model.tilt_scale)
                      for J in (rp.pixel_jacobian(model, big_pts[i], big.pan[i], big.tilt[i])[1] for i in ok)])
    ratio = big.error_px[ok] / bound
    print(f"batch rounded error: median {np.median(big.error_px[ok]):.3f} px, max {big.error_px[ok].max():.3f} px; "
          f"error / local half-step limit: median {np.median(ratio):.2f}, max {ratio.max():.2f} (<= 1 is the limit)")
    best_scipy = min(r[1] for r in rows)
    print(f"\nspeed-up over least_squares: {best_scipy / t_ours:.1f}x (fastest start), "
          f"{rows[0][1] / t_ours:.1f}x (plain); target 10x: {'met' if best_scipy / t_ours >= 10 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
