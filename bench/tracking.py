"""Tracking a moving target: pursuit with the geometry (ours) beside stop-and-go and an oracle.

The plant is the simulator's own mechanics (``drivers.profile.Axis``: trapezoidal speed ramps at the
example FLIR rig's 3000 steps/s and 6000 steps/s^2, hard limits), run on a virtual clock so each case
takes milliseconds; the camera exposes at 25 fps and a detection (the target's true pixel at the
head's true pose at exposure, plus 0.3 px of noise) reaches the controller ``LATENCY_S`` later; the
head's position is polled every 50 ms (whole steps, as the unit reports it); a command acts
``COMMAND_S`` after it is decided (the wire).

- ours: every detection becomes the steps that put the target on the hold pixel at the frame's pose
  (``calibration.pursuit.required_steps``), filtered per axis (constant-velocity Kalman), predicted
  over the latency, and pursued in velocity mode: the filtered rate fed forward plus a bounded
  correction, re-commanded at every detection and every poll;
- stop-and-go (as Frigate's autotracker): one position move to the detection (with the calibrated
  geometry, which Frigate doesn't have: the baseline's best case), wait until the head is at rest,
  take the next frame exposed after that, repeat;
- oracle: knows the target's true required steps and rate at the moment a command acts (no
  latency, no noise); only the head's dynamics and whole-step velocity commands remain;
- late oracle (the fair limit of any controller that sees through this camera): knows the truth at
  each frame's exposure, without noise, but only once that frame's detection has come (``LATENCY_S``
  later, at 25 fps, as ours does), carried on at the true rate then. It has nothing to learn (ours
  needs a second frame for the rate, and filters the noise); the acquisition's latency it shares.

Targets: constant pan rates of 5, 10, 20 and 40 deg/s, and a manoeuvring one (pan and tilt sinusoids).
Figures per case: RMS and max pixel error from the hold pixel as a fraction of the image width, frames
with the target out of view, mean lag in degrees, and exposure -> command (p99: the latency plus our
computation, measured, plus the wire). Targets at 20 deg/s: RMS below 1 % of the width, no frame
lost, 5x below stop-and-go, within 1.5x of the late oracle (the oracle itself acts on a path no frame
has shown yet: beside it ours is 5x, nearly all of it the first 0.4 s, the latency's and the rate's).

    .venv/bin/python bench/tracking.py [--seconds 5] [--plot bench/tracking.png] [--service]

This runs the controller on the simulator's axis model on a virtual clock; ``--service`` also runs the
service's own track command through the real service and simulator, wall clock, rendered frames
(``bench/tracking_service.py``), beside a stop-and-go client of the same service.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from calibration.pursuit import AxisFilter, pursuit_rate, required_steps, steps_at  # noqa: E402
from calibration.sight import center_target  # noqa: E402
from drivers.profile import Axis  # noqa: E402
from drivers.sim.rig import load_rig  # noqa: E402

FPS, LATENCY_S, COMMAND_S, POLL_S = 25.0, 0.08, 0.01, 0.05
NOISE_PX, DEPTH_M = 0.3, 10.0
GAIN, CORRECTION_DEG_S = 8.0, 40.0
# the filter: constant acceleration driven by white jerk (deg/s^3); a constant-velocity model
# (ORDER 2, NOISE_DEG in deg/s^2) is 2x quieter on steady targets and lags 4x more in a manoeuvre
ORDER, NOISE_DEG = 3, 100.0
SETTLE_S = 1.0      # "settled" figures leave out the first second: the acquisition


class Plant:
    """The head's two axes on a virtual clock, and the target's required steps ``path(t)``."""

    def __init__(self, rig, path):
        self.t = 0.0
        h = rig.head
        clock = lambda: self.t  # noqa: E731
        self.axes = [Axis(h.max_speed, h.acceleration, tuple(h.pan_limits), clock),
                     Axis(h.max_speed, h.acceleration, tuple(h.tilt_limits), clock)]
        self.model, self.path = rig.model(), path
        p0 = path(0.0)
        for a, p in zip(self.axes, p0):
            a.set_position(p)

    def head(self, t=None) -> np.ndarray:
        return np.array([a.position(t) for a in self.axes])

    def target_world(self, t) -> np.ndarray:
        ps, ts = self.path(t)
        return center_target(self.model, self.model.principal_point, ps, ts, depth=DEPTH_M)

    def pixel(self, t) -> np.ndarray:
        ps, ts = self.head(t)
        return self.model.project_steps(self.target_world(t)[None], ps, ts)[0]


def run(rig, path, rate_of, kind: str, seconds: float, rng) -> dict:
    plant = Plant(rig, path)
    model = plant.model
    w, h = rig.camera.width, rig.camera.height
    hold = model.principal_point
    deg_per_step = np.degrees([rig.head.pan_scale, rig.head.tilt_scale])
    max_rate = float(rig.head.max_speed)
    corr = CORRECTION_DEG_S / deg_per_step
    meas_sigma = NOISE_PX / (model.K[0, 0] * rig.head.pan_scale)
    filters = [AxisFilter(noise_sigma=NOISE_DEG / d, meas_sigma=meas_sigma, order=ORDER) for d in deg_per_step]
    events = []   # (time, kind, data): an exposure, its detection reaching the controller, a poll
    for i in range(int(seconds * FPS)):
        events.append((i / FPS, "expose", i / FPS))
        events.append((i / FPS + LATENCY_S, "frame", i / FPS))
    for j in range(int(seconds / POLL_S)):
        events.append((j * POLL_S, "poll", None))
    order = {"expose": 0, "poll": 1, "frame": 2}
    events.sort(key=lambda e: (e[0], order[e[1]]))
    seen_px: dict[float, np.ndarray] = {}
    polls_t, polls_p, polls_t2 = [], [], []
    pending: list = []            # (time it acts, ("vel", rates) | ("pos", steps))
    errors, out, lags, compute = [], 0, [], []
    waiting_idle, idle_seen_at = False, None
    known = None                  # the late oracle: the exposure of the newest frame whose detection has come
    for t, what, data in events:
        # commands whose time has come act on the axes
        for act_t, cmd in sorted(pending, key=lambda c: c[0]):
            if act_t <= t:
                plant.t = act_t
                if cmd[0] == "vel":
                    for a, v in zip(plant.axes, cmd[1]):
                        a.set_velocity(float(v))
                else:
                    for a, p in zip(plant.axes, cmd[1]):
                        a.move_to(float(p))
        pending = [c for c in pending if c[0] > t]
        plant.t = t
        if what == "poll":
            pos = np.round(plant.head(t))
            polls_t.append(t)
            polls_p.append(pos[0])
            polls_t2.append(pos[1])
            if kind == "stop-and-go" and waiting_idle and not any(a.moving(t) for a in plant.axes):
                waiting_idle, idle_seen_at = False, t
            if kind == "ours" and filters[0].started:
                pending.append((t + COMMAND_S, ("vel", _ours(filters, plant, t, max_rate, corr))))
            if kind == "oracle" or kind == "late oracle" and known is not None:
                pending.append((t + COMMAND_S, ("vel", _oracle(plant, path, rate_of, t + COMMAND_S, known,
                                                                max_rate, corr))))
            continue
        t_exp = data
        if what == "expose":      # the ground truth, at the head's true pose now
            px_true = plant.pixel(t_exp)
            inside = bool(np.all(np.isfinite(px_true)) and 0 <= px_true[0] < w and 0 <= px_true[1] < h)
            errors.append(float(np.linalg.norm(px_true - hold)) if inside else float("nan"))
            out += not inside
            lags.append(float(abs(path(t_exp)[0] - plant.head(t_exp)[0]) * deg_per_step[0]))
            if inside:
                seen_px[t_exp] = px_true + rng.normal(0.0, NOISE_PX, 2)
            continue
        px = seen_px.pop(t_exp, None)
        if px is None:
            continue
        if kind == "late oracle":       # the truth, as of this frame's exposure, known from now on
            known = t_exp
            pending.append((t + COMMAND_S, ("vel", _oracle(plant, path, rate_of, t + COMMAND_S, known,
                                                            max_rate, corr))))
            continue
        s_e = steps_at(polls_t, polls_p, polls_t2, t_exp) if polls_t else tuple(plant.head(0.0))
        c0 = time.perf_counter()
        if kind == "ours":
            req = required_steps(model, px, s_e, hold, depth_m=DEPTH_M)
            for f, z in zip(filters, req):
                f.update(t_exp, z)
            pending.append((t + COMMAND_S, ("vel", _ours(filters, plant, t, max_rate, corr))))
        elif kind == "stop-and-go" and not waiting_idle and (idle_seen_at is None or t_exp >= idle_seen_at):
            req = required_steps(model, px, s_e, hold, depth_m=DEPTH_M)
            pending.append((t + COMMAND_S, ("pos", np.round(req))))
            waiting_idle = True
        compute.append(time.perf_counter() - c0)
    e = np.asarray(errors, float)
    seen = e[np.isfinite(e)]
    settled = e[int(SETTLE_S * FPS):]
    settled = settled[np.isfinite(settled)]
    return {"rms": float(np.sqrt(np.mean(seen ** 2))) / w if len(seen) else float("nan"),
            "settled": float(np.sqrt(np.mean(settled ** 2))) / w if len(settled) else float("nan"),
            "max": float(np.max(seen)) / w if len(seen) else float("nan"), "out": out, "frames": len(e),
            "lag": float(np.mean(lags)), "errors": e,
            "to_command_ms": 1000 * (LATENCY_S + float(np.percentile(compute, 99)) + COMMAND_S) if compute else
            1000 * (LATENCY_S + COMMAND_S) if kind == "late oracle" else 0.0}


def _oracle(plant, path, rate_of, t_act, known, max_rate, corr):
    """The oracle's command acting at ``t_act``: the true path then; the late oracle (``known`` set), the
    truth at the exposure ``known`` carried on at the true rate then (what a perfect detector and filter
    could know after the same latency), so only the latency, the head's dynamics and the steps remain."""
    if known is None:
        want, rate = np.asarray(path(t_act)), np.asarray(rate_of(t_act))
    else:
        rate = np.asarray(rate_of(known))
        want = np.asarray(path(known)) + rate * (t_act - known)
    head_now = plant.head(t_act)
    return [round(pursuit_rate(want[k], rate[k], head_now[k], gain=GAIN, max_rate=max_rate,
                               max_correction=corr[k])) for k in range(2)]


def _ours(filters, plant, t, max_rate, corr):
    t_act = t + COMMAND_S
    head = plant.head(t)          # (the poll's whole steps would do as well; the axis is continuous)
    v = []
    for k, f in enumerate(filters):
        x, r = f.state_at(t_act)
        head_act = head[k] + plant.axes[k].state(t)[1] * COMMAND_S
        v.append(round(pursuit_rate(x, r, head_act, gain=GAIN, max_rate=max_rate, max_correction=corr[k])))
    return v


def paths(rig):
    d = np.degrees([rig.head.pan_scale, rig.head.tilt_scale])
    start = (-100.0 / d[0], -5.0 / d[1])      # 5 s at 40 deg/s stays inside the pan limits
    cases = {}
    for rate in (5, 10, 20, 40):
        s = rate / d[0]
        cases[f"{rate} deg/s"] = (lambda t, s=s: (start[0] + s * t, start[1]),
                                  lambda t, s=s: (s, 0.0))
    a_p, a_t, wp, wt = 20.0 / d[0], 8.0 / d[1], 2 * math.pi / 4.0, 2 * math.pi / 3.0
    cases["manoeuvring"] = (lambda t: (a_p * math.sin(wp * t), a_t * math.sin(wt * t)),
                            lambda t: (a_p * wp * math.cos(wp * t), a_t * wt * math.cos(wt * t)))
    return cases


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--plot", type=Path, default=None, help="a PNG of pixel error over time for the 20 deg/s case")
    ap.add_argument("--service", action="store_true",
                    help="also through the real service and simulator (wall clock: about a minute)")
    ap.add_argument("--pelco", action="store_true",
                    help="ours through the service on a Pelco-D head with and without position replies")
    args = ap.parse_args(argv)
    rig = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    print(f"tracking: {rig.head.protocol} rig {rig.camera.width}x{rig.camera.height}, {FPS:g} fps, latency "
          f"{1000 * LATENCY_S:g} ms, poll {1000 * POLL_S:g} ms, wire {1000 * COMMAND_S:g} ms, {NOISE_PX} px noise, "
          f"{args.seconds:g} s per case (the simulator's axis model on a virtual clock)")
    print(f"  {'target':<12} {'controller':<12} {'RMS %w':>7} {'max %w':>7} {'out':>5} {'lag deg':>8} "
          f"{'exp->cmd p99 ms':>16} {'RMS x ours':>10} {'settled %w':>10} {'x ours':>7}")
    ok, curves = True, {}
    for name, (path, rate_of) in paths(rig).items():
        res = {kind: run(rig, path, rate_of, kind, args.seconds, np.random.default_rng(21))
               for kind in ("ours", "stop-and-go", "oracle", "late oracle")}
        for kind, r in res.items():
            ratio = r["rms"] / res["ours"]["rms"] if res["ours"]["rms"] > 0 else float("nan")
            sratio = r["settled"] / res["ours"]["settled"] if res["ours"]["settled"] > 0 else float("nan")
            print(f"  {name:<12} {kind:<12} {100 * r['rms']:7.3f} {100 * r['max']:7.3f} {r['out']:>5} "
                  f"{r['lag']:8.3f} {r['to_command_ms']:16.1f} {ratio:10.2f} {100 * r['settled']:10.3f} "
                  f"{sratio:7.2f}")
        if name == "20 deg/s":
            curves = {k: r["errors"] for k, r in res.items()}
            o, s, g, late = res["ours"], res["stop-and-go"], res["oracle"], res["late oracle"]
            met = o["rms"] < 0.01 and o["out"] == 0 and s["rms"] >= 5 * o["rms"] and o["rms"] <= 1.5 * late["rms"]
            ok = ok and met
            print(f"  20 deg/s targets (RMS < 1 % width, none lost, 5x below stop-and-go, within 1.5x of the "
                  f"late oracle): {'met' if met else 'NOT met'}: RMS {100 * o['rms']:.3f} %, stop-and-go "
                  f"{s['rms'] / o['rms']:.1f}x ours, ours {o['rms'] / late['rms']:.2f}x the late oracle "
                  f"({o['rms'] / g['rms']:.2f}x the oracle, which sees the path before any frame could show it)")
    if args.plot is not None and curves:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(8, 3.2))
        t = np.arange(len(curves["ours"])) / FPS
        for k, e in curves.items():
            ax.plot(t, 100 * e / rig.camera.width, label=k)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("error (% of image width)")
        ax.set_title("a target crossing at 20 deg/s: distance from the hold pixel")
        ax.set_yscale("log")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"  plot: {args.plot}")
    if args.service:
        sys.path.insert(0, str(ROOT / "bench"))
        import tracking_service
        tracking_service.main()
    if args.pelco:
        sys.path.insert(0, str(ROOT / "bench"))
        import tracking_service
        tracking_service.pelco_main()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
